"""DualValuePPO: SB3 equivalence at rho = 0, GAE per stream by hand, bootstraps, refusals, and
the SB3 behaviour its hooks rely on."""

from __future__ import annotations

from importlib.metadata import version
from pathlib import Path

import numpy as np
import pytest
import tomllib
import torch as th
from gymnasium import spaces
from packaging.requirements import Requirement
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor, VecNormalize
from test_policy import SMALL, FakeDictEnv

from evovla_sb3.algos import DualRolloutBuffer, DualValuePPO, gae
from evovla_sb3.algos.dual_ppo import NotDualPolicyError, RewardNormalizationError
from evovla_sb3.errors import InvalidConfigError
from evovla_sb3.policies import EvoVLAPolicy

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def venv_of(*envs):
    return DummyVecEnv([lambda e=e: e for e in envs])


def model_of(cls, venv, **kwargs):
    args = dict(n_steps=24, batch_size=8, n_epochs=1, gamma=0.995, gae_lambda=0.95, seed=0)
    args.update(kwargs)
    return cls(EvoVLAPolicy, venv, device="cpu", policy_kwargs=SMALL, **args)


def collect(model, seed: int = 7):
    _, callback = model._setup_learn(10_000, None)
    th.manual_seed(seed)  # same action noise for both algorithms
    assert model.collect_rollouts(model.env, callback, model.rollout_buffer, model.n_steps)
    return model.rollout_buffer


def test_rho_zero_without_intrinsic_reproduces_sb3_ppo_exactly():
    envs_ppo = [FakeDictEnv(max_steps=6) for _ in range(2)]
    envs_dual = [FakeDictEnv(max_steps=6) for _ in range(2)]
    ppo = model_of(PPO, venv_of(*envs_ppo), n_steps=40)
    dual = model_of(DualValuePPO, venv_of(*envs_dual), n_steps=40, rho=0.0)
    dual.policy.load_state_dict(ppo.policy.state_dict())
    a, b = collect(ppo), collect(dual)
    # the rollout held terminations and timeouts (whose reward SB3 bootstraps from V_e)
    assert sum(e.n_truncated for e in envs_ppo) >= 2 and sum(e.n_terminated for e in envs_ppo) >= 2
    assert a.episode_starts[1:].sum() >= 4
    for name in ("actions", "rewards", "episode_starts", "values", "log_probs"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    np.testing.assert_array_equal(a.advantages, b.advantages)
    np.testing.assert_array_equal(a.returns, b.returns)
    # r_i is 0; only the timeouts carry gamma * V_i(terminal observation)
    assert np.count_nonzero(b.rewards_intrinsic) == sum(e.n_truncated for e in envs_dual)
    # the same buffer contents give the same minibatches (same permutation seed)
    np.random.seed(3)  # noqa: NPY002  (SB3's buffers draw from the global generator)
    sample_a = next(a.get(32))
    np.random.seed(3)  # noqa: NPY002
    sample_b = next(b.get(32))
    for x, y in zip(sample_a[1:], sample_b[1:6], strict=True):
        assert th.equal(x, y)


def reference_gae(rewards, values, starts, last_value, last_done, gamma, lam):
    """Direct sum A_t = sum_k (gamma lam)^k delta_{t+k} up to the episode's end, one env."""
    n = len(rewards)
    next_values = np.append(values[1:], last_value)
    ends = np.append(starts[1:], last_done).astype(bool)  # step t ended its episode
    deltas = rewards + gamma * next_values * ~ends - values
    out = np.zeros(n)
    for t in range(n):
        for k in range(t, n):
            out[t] += (gamma * lam) ** (k - t) * deltas[k]
            if ends[k]:
                break
    return out


def test_gae_per_stream_and_combined_advantage_by_hand():
    space = spaces.Box(-1, 1, (2,), np.float32)
    buffer = DualRolloutBuffer(5, space, space, device="cpu", gamma=0.9, gae_lambda=0.8)
    r_e = np.array([0.0, 1.0, 0.0, 0.0, 2.0])
    r_i = np.array([0.5, 0.0, 0.25, 1.0, 0.0])
    v_e = np.array([0.1, 0.2, 0.3, 0.4, 0.5])
    v_i = np.array([1.0, -1.0, 0.5, 0.0, 2.0])
    starts = np.array([1, 0, 1, 0, 0])  # an episode ends after step 1
    for t in range(5):
        buffer.add(
            np.zeros((1, 2)),
            np.zeros((1, 2)),
            np.array([r_e[t]]),
            np.array([starts[t]]),
            th.tensor([v_e[t]]),
            th.tensor([0.0]),
            reward_intrinsic=np.array([r_i[t]]),
            value_intrinsic=th.tensor([v_i[t]]),
        )
    buffer.compute_returns_and_advantage(
        th.tensor([3.0]), np.array([False]), last_values_intrinsic=th.tensor([-2.0]), rho=0.6
    )
    a_e = reference_gae(r_e, v_e, starts, 3.0, False, 0.9, 0.8)
    a_i = reference_gae(r_i, v_i, starts, -2.0, False, 0.9, 0.8)
    np.testing.assert_allclose(buffer.advantages_extrinsic[:, 0], a_e, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(buffer.advantages_intrinsic[:, 0], a_i, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(buffer.advantages[:, 0], 0.4 * a_e + 0.6 * a_i, rtol=1e-5)
    # returns: each critic's own TD(lambda) target; r_i enters unweighted (no rho in it)
    np.testing.assert_allclose(buffer.returns[:, 0], a_e + v_e, rtol=1e-5)
    np.testing.assert_allclose(buffer.returns_intrinsic[:, 0], a_i + v_i, rtol=1e-5)
    # the second step's V_i return: r_i = 0 and the episode ended, so it is exactly 0
    assert buffer.returns_intrinsic[1, 0] == pytest.approx(0.0, abs=1e-6)
    # and the extrinsic stream equals SB3's own RolloutBuffer on the same data
    sb3 = RolloutBuffer(5, space, space, device="cpu", gamma=0.9, gae_lambda=0.8)
    for t in range(5):
        sb3.add(
            np.zeros((1, 2)),
            np.zeros((1, 2)),
            np.array([r_e[t]]),
            np.array([starts[t]]),
            th.tensor([v_e[t]]),
            th.tensor([0.0]),
        )
    sb3.compute_returns_and_advantage(th.tensor([3.0]), np.array([False]))
    np.testing.assert_array_equal(sb3.advantages, buffer.advantages_extrinsic)
    np.testing.assert_array_equal(sb3.returns, buffer.returns)


def test_timeouts_bootstrap_each_stream_from_its_own_critic():
    truncating = FakeDictEnv(max_steps=5, terminate_at=None, reward_e=1.0, reward_i=0.5)
    terminating = FakeDictEnv(max_steps=50, terminate_at=3, reward_e=1.0, reward_i=0.5)
    model = model_of(DualValuePPO, venv_of(truncating, terminating), n_steps=12, batch_size=8)
    with th.no_grad():  # constant critics: V_e = 2, V_i = -1 everywhere
        for head, bias in ((model.policy.value_net, 2.0), (model.policy.value_net_intrinsic, -1.0)):
            head.weight.zero_()
            head.bias.fill_(bias)
    buffer = collect(model)
    g = np.float32(0.995)
    expected_e, expected_i = np.ones((12, 2), np.float32), np.full((12, 2), 0.5, np.float32)
    for step in (4, 9):  # env 0 times out after 5 steps: both streams bootstrapped
        expected_e[step, 0] += g * 2.0
        expected_i[step, 0] += g * -1.0
    np.testing.assert_allclose(buffer.rewards, expected_e, rtol=1e-6)  # env 1: terminal, none
    np.testing.assert_allclose(buffer.rewards_intrinsic, expected_i, rtol=1e-6)


def test_each_critic_learns_its_own_return():
    steps, gamma, r_e, r_i = 8, 0.9, 1.0, 0.25
    envs = [
        FakeDictEnv(
            ("proprio",), max_steps=100, terminate_at=steps, reward_e=r_e, reward_i=r_i, noise=False
        )
        for _ in range(4)
    ]
    model = DualValuePPO(
        EvoVLAPolicy,
        venv_of(*envs),
        n_steps=32,
        batch_size=64,
        n_epochs=10,  # SB3's; the critics fit their returns within learn(4096)
        gamma=gamma,
        learning_rate=1e-3,
        seed=0,
        device="cpu",
        policy_kwargs=dict(features_dim=32, net_arch=dict(pi=[32], vf=[32])),
    )
    model.learn(4096)
    proprio = np.zeros((steps, 14), np.float32)
    proprio[:, 0] = np.arange(steps) / 100
    with th.no_grad():
        v_e, v_i = model.policy.predict_values_dual(
            model.policy.obs_to_tensor({"proprio": proprio})[0]
        )
    remaining = steps - np.arange(steps)
    ret = (1 - gamma**remaining) / (1 - gamma)  # discounted return of a unit reward
    v_e, v_i = v_e.numpy().ravel(), v_i.numpy().ravel()
    assert np.abs(v_e - r_e * ret).mean() < 0.3, (v_e, r_e * ret)
    assert np.abs(v_i - r_i * ret).mean() < 0.1, (v_i, r_i * ret)  # unweighted by rho
    assert np.abs(v_i - r_e * ret).mean() > 2.0 and np.abs(v_e - r_i * ret).mean() > 2.0


def test_learn_smoke_logs_both_value_losses_and_reward_terms():
    venv = VecMonitor(venv_of(*(FakeDictEnv(reward_i=0.5) for _ in range(2))))
    model = model_of(DualValuePPO, venv, n_steps=16)
    collect(model)
    logged = model.logger.name_to_value
    assert logged["rollout/reward_intrinsic"] == pytest.approx(0.5)
    assert logged["rollout/reward_stage"] == pytest.approx(0.5)
    assert {"rollout/reward_extrinsic", "rollout/reward_curiosity"} <= set(logged)
    model.train()
    assert {"train/value_loss", "train/value_loss_intrinsic"} <= set(logged)
    assert np.isfinite(logged["train/value_loss_intrinsic"])
    model.learn(128)
    assert model.num_timesteps >= 128


def test_save_load_keeps_rho(tmp_path):
    model = model_of(DualValuePPO, venv_of(FakeDictEnv()), n_steps=16, rho=0.3)
    model.save(tmp_path / "dual.zip")
    loaded = DualValuePPO.load(tmp_path / "dual.zip", env=venv_of(FakeDictEnv()), device="cpu")
    assert loaded.rho == 0.3
    loaded.learn(16)


def test_refuses_reward_normalization_anywhere_in_the_stack():
    with pytest.raises(RewardNormalizationError, match="norm_reward=False"):
        model_of(DualValuePPO, VecNormalize(venv_of(FakeDictEnv()), norm_obs=False))
    nested = VecMonitor(VecNormalize(venv_of(FakeDictEnv()), norm_obs=False))
    with pytest.raises(RewardNormalizationError):
        model_of(DualValuePPO, nested)
    ok = VecNormalize(venv_of(FakeDictEnv()), norm_obs=False, norm_reward=False)
    model = model_of(DualValuePPO, ok)
    with pytest.raises(RewardNormalizationError):
        model.set_env(VecNormalize(venv_of(FakeDictEnv()), norm_obs=False))


def test_refuses_a_policy_without_dual_critics_and_bad_rho():
    with pytest.raises(NotDualPolicyError, match="EvoVLAPolicy"):
        DualValuePPO("MultiInputPolicy", venv_of(FakeDictEnv()), n_steps=16, batch_size=16)
    with pytest.raises(InvalidConfigError, match="rho"):
        DualValuePPO(EvoVLAPolicy, venv_of(FakeDictEnv()), rho=1.5)
    with pytest.raises(InvalidConfigError, match="rollout_buffer_class"):
        DualValuePPO(EvoVLAPolicy, venv_of(FakeDictEnv()), rollout_buffer_class=RolloutBuffer)
    # the alias resolves to the dual policy
    model = DualValuePPO(
        "EvoVLAPolicy", venv_of(FakeDictEnv()), n_steps=16, batch_size=16, policy_kwargs=SMALL
    )
    assert isinstance(model.policy, EvoVLAPolicy)


class RecordInfos(BaseCallback):
    """Keeps every step's infos, to compare with what the buffer stored."""

    def __init__(self):
        super().__init__()
        self.steps = []

    def _on_step(self) -> bool:
        self.steps.append([dict(info) for info in self.locals["infos"]])
        return True


def test_trains_on_the_real_shaping_stack():

    from tiny_scorer import TinyScorer

    from evovla_sb3.envs import make_env
    from evovla_sb3.rewards.shaping import ShapingConfig
    from evovla_sb3.stages.pipeline import load_shipped_dictionary
    from evovla_sb3.wrappers import VecEvoVLAReward

    cfg = ShapingConfig()
    cfg.poe = cfg.poe.replace(width=32, batch_size=16, replay_size=256)
    cfg.memory = cfg.memory.replace(dim=16, length=8, top_k=2, gru_hidden=16)
    venv = VecEvoVLAReward(
        DummyVecEnv(
            [lambda: make_env("stack", obs_mode="pixels", image_size=16, max_episode_steps=5)] * 2
        ),
        TinyScorer(),
        load_shipped_dictionary("stack"),
        cfg,
    )
    model = model_of(DualValuePPO, venv, n_steps=8)
    record = RecordInfos()
    model.learn(16, callback=record)
    assert set(model.policy.observation_space.spaces) >= {"stage", "memory", "instruction"}
    buffer = model.rollout_buffer
    for t, infos in enumerate(record.steps):
        for i, info in enumerate(infos):
            if info.get("TimeLimit.truncated"):
                continue  # bootstrapped from the critics, checked with constant ones above
            assert buffer.rewards[t, i] == np.float32(info["reward_extrinsic"])
            assert buffer.rewards_intrinsic[t, i] == np.float32(info["reward_intrinsic"])
    assert any(info.get("TimeLimit.truncated") for infos in record.steps for info in infos)
    venv.close()


# ---------------------------------------------------------------------- fine-tuning levers
def params_of(module) -> list[th.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def same(a, b) -> bool:
    return all(th.equal(x, y) for x, y in zip(a, b, strict=True))


def test_the_clone_anchor_holds_the_chunk_near_the_cloned_policy():
    losses = {}
    for coef in (1e-9, 100.0):  # 1e-9: an anchor that measures, but does not pull
        model = model_of(DualValuePPO, venv_of(FakeDictEnv(reward_i=0.5)), n_steps=32,
                         n_epochs=20, learning_rate=1e-3, anchor_coef=coef)  # fmt: skip
        model.set_anchor()
        buffer = collect(model)
        dim = model.policy.chunk_size * model.action_space.shape[0]
        assert buffer.anchor.shape == (32, 1, dim)
        model.train()
        # the mean over the update of the chunk's distance from the anchor (in anchor stds)
        losses[coef] = model.logger.name_to_value["train/anchor_loss"]
    assert 0 < losses[100.0] < 0.3 * losses[1e-9]


def test_the_anchor_chunks_are_the_frozen_clones_at_each_stored_observation():
    model = model_of(DualValuePPO, venv_of(FakeDictEnv(), FakeDictEnv()), n_steps=24,
                     batch_size=16, anchor_coef=1.0)  # fmt: skip
    model.set_anchor()
    with th.no_grad():  # the policy moves after set_anchor; the anchor must not
        for param in model.policy.parameters():
            param.add_(0.1)
    buffer = collect(model)
    assert buffer.anchor.shape == (24, 2, model.policy.chunk_size * model.action_space.shape[0])
    for step, env in ((0, 0), (13, 1), (23, 0)):  # minibatches of 16 split the 48 rows
        obs = {k: th.as_tensor(v[step, env][None]) for k, v in buffer.observations.items()}
        with th.no_grad():
            expected = model.anchor_policy.predict_action_chunk(obs).reshape(-1).numpy()
            moved = model.policy.predict_action_chunk(obs).reshape(-1).numpy()
        np.testing.assert_allclose(buffer.anchor[step, env], expected, rtol=1e-5, atol=1e-6)
        assert not np.allclose(buffer.anchor[step, env], moved, atol=1e-3)


def test_set_anchor_is_a_no_op_without_the_loss_and_the_anchor_is_not_in_the_zip(tmp_path):
    model = model_of(DualValuePPO, venv_of(FakeDictEnv()), n_steps=16, anchor_coef=0.0)
    model.set_anchor()
    assert model.anchor_policy is None and collect(model).anchor.shape[-1] == 0
    model = model_of(DualValuePPO, venv_of(FakeDictEnv()), n_steps=16, anchor_coef=0.5)
    model.set_anchor()
    model.save(tmp_path / "m.zip")
    loaded = DualValuePPO.load(tmp_path / "m.zip", device="cpu")
    assert loaded.anchor_coef == 0.5 and loaded.anchor_policy is None  # bundles carry it


def test_trainable_heads_leaves_the_features_extractor_as_it_was():
    model = model_of(DualValuePPO, venv_of(FakeDictEnv(reward_i=0.5)), n_steps=16,
                     learning_rate=3e-3, trainable="heads")  # fmt: skip
    policy = model.policy
    extractor, heads = params_of(policy.features_extractor), params_of(policy.action_net)
    model.learn(32)
    assert same(extractor, params_of(model.policy.features_extractor))
    assert not same(heads, params_of(model.policy.action_net))
    assert all(p.requires_grad for p in model.policy.parameters())  # BC can train it all again


def test_during_the_critic_warm_up_only_the_critics_move():
    model = model_of(DualValuePPO, venv_of(FakeDictEnv(reward_i=0.5)), n_steps=16,
                     learning_rate=3e-3, critic_warmup_steps=32)  # fmt: skip
    policy = model.policy
    actor = params_of(policy.features_extractor) + params_of(policy.action_net)
    actor += [policy.log_std.detach().clone()]
    critic = params_of(policy.value_net) + params_of(policy.value_net_intrinsic)
    model.learn(32)  # two rollouts, both inside the warm-up
    assert same(actor, params_of(policy.features_extractor) + params_of(policy.action_net)
                + [policy.log_std.detach()])  # fmt: skip
    assert not same(critic, params_of(policy.value_net) + params_of(policy.value_net_intrinsic))
    assert model.logger.name_to_value["train/critic_warmup"] == 1.0
    model.learn(16, reset_num_timesteps=False)  # past it: the actor learns
    assert not same(actor[-1:], [policy.log_std.detach()])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(anchor_coef=-1.0), "anchor_coef"),
        (dict(critic_warmup_steps=-2), "critic_warmup_steps"),
        (dict(trainable="backbone"), "choose one of all, heads"),
    ],
)
def test_bad_fine_tuning_settings_are_refused(kwargs, match):
    with pytest.raises(InvalidConfigError, match=match):
        model_of(DualValuePPO, venv_of(FakeDictEnv()), **kwargs)


@pytest.mark.parametrize("normalize", [True, False])
def test_normalize_advantage_decides_the_policy_loss_scale(normalize):
    # one minibatch, one epoch: before the step the ratio is 1, so the policy loss is -mean(A)
    # of the advantages it used (normalized ones have mean 0; raw ones keep the reward's scale)
    model = model_of(DualValuePPO, venv_of(FakeDictEnv(reward_e=2.0, reward_i=0.5)), n_steps=16,
                     batch_size=16, normalize_advantage=normalize)  # fmt: skip
    buffer = collect(model)
    raw = float(buffer.advantages.mean())
    model.train()
    loss = model.logger.name_to_value["train/policy_gradient_loss"]
    if normalize:
        assert abs(loss) < 1e-6 and abs(raw) > 0.1
    else:
        assert loss == pytest.approx(-raw, rel=1e-5)


# ---------------------------------------------------------------------- what we rely on in SB3
# DualValuePPO runs SB3's collect_rollouts unchanged and copies only PPO.train's loop
# (evovla_sb3/algos/dual_ppo.py and rollout_hooks.py, module docs); these pin what that needs.
def test_sb3_is_within_the_pinned_minor_version():
    pyproject = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())
    pins = [Requirement(r) for r in pyproject["project"]["dependencies"]]
    (pin,) = [r for r in pins if r.name == "stable-baselines3"]
    assert str(pin.specifier) == "<2.10,>=2.9"  # one minor version: the hooks below hold in it
    assert pin.specifier.contains(version("stable-baselines3"))


def test_sb3_collect_rollouts_runs_unchanged():
    assert DualValuePPO.collect_rollouts is OnPolicyAlgorithm.collect_rollouts


class Spy:
    """Wraps ``owner.name`` so that each call appends ``label`` to ``events`` first."""

    def __init__(self, monkeypatch, events, owner, name, label):
        method = getattr(owner, name)
        monkeypatch.setattr(owner, name, lambda *a, **k: events.append(label) or method(*a, **k))


def test_sb3_rollout_loop_calls_the_hooks_once_per_step_in_the_order_relied_on(monkeypatch):
    # both envs time out after 5 steps: SB3 bootstraps them with predict_values at steps 4, 9
    envs = [FakeDictEnv(max_steps=5, terminate_at=None, reward_i=0.5) for _ in range(2)]
    model = model_of(DualValuePPO, venv_of(*envs), n_steps=12)
    events, buffer, policy = [], model.rollout_buffer, model.policy
    for owner, name, label in [
        (policy, "forward", "forward"),
        (policy, "predict_values", "values"),
        (buffer, "stage_step", "stage"),
        (buffer, "add", "add"),
        (buffer, "compute_returns_and_advantage", "compute"),
    ]:
        Spy(monkeypatch, events, owner, name, label)
    collect(model)
    expected = []
    for step in range(12):
        timeouts = 2 if step in (4, 9) else 0
        expected += ["forward", "stage", *["values"] * timeouts, "add"]
    assert events == [*expected, "values", "compute"]


def test_sb3_buffer_gets_each_steps_intrinsic_value_and_the_last_ones():
    model = model_of(DualValuePPO, venv_of(FakeDictEnv(reward_i=0.5), FakeDictEnv()), n_steps=16)
    buffer = collect(model)
    # V_i of each stored observation: what the step's forward kept, before the timeouts' calls
    obs = {k: th.as_tensor(v.reshape(-1, *v.shape[2:])) for k, v in buffer.observations.items()}
    with th.no_grad():
        v_e, v_i = model.policy.predict_values_dual(obs)
        last_e, last_i = model.policy.predict_values_dual(
            model.policy.obs_to_tensor(model._last_obs)[0]
        )
    np.testing.assert_allclose(buffer.values.reshape(-1), v_e.numpy().ravel(), atol=1e-6)
    np.testing.assert_allclose(buffer.values_intrinsic.reshape(-1), v_i.numpy().ravel(), atol=1e-6)
    # and the intrinsic GAE closed the rollout with V_i of the observation after it
    dones = model._last_episode_starts
    expected = gae(buffer.rewards_intrinsic, buffer.values_intrinsic, buffer.episode_starts,
                   last_i.numpy().ravel(), dones, model.gamma, model.gae_lambda)  # fmt: skip
    np.testing.assert_allclose(buffer.advantages_intrinsic, expected, rtol=1e-5, atol=1e-6)
    assert not np.allclose(last_i.numpy(), last_e.numpy())  # a V_e in its place would show


def test_kept_extra_outputs_leave_what_sb3_reads_unchanged():
    model = model_of(DualValuePPO, venv_of(FakeDictEnv(), FakeDictEnv()), n_steps=8)
    policy = model.policy
    obs = policy.obs_to_tensor(model.env.reset())[0]
    with th.no_grad():
        policy.keep_extra_outputs(False)
        th.manual_seed(0)
        sb3 = (*policy(obs), policy.predict_values(obs))
        policy.keep_extra_outputs()
        th.manual_seed(0)
        kept = policy(obs)
        chunk = policy.take_last_chunk()
        assert th.equal(policy.last_values_intrinsic, policy.predict_values_dual(obs)[1])
        kept = (*kept, policy.predict_values(obs))
        assert all(th.equal(a, b) for a, b in zip(sb3, kept, strict=True))
        np.testing.assert_allclose(chunk, policy.predict_action_chunk(obs), atol=1e-6)
    assert policy.take_last_chunk() is None  # each chunk serves one env step


def test_sb3_ppo_keeps_its_own_policy_calls():
    # the extra outputs are DualValuePPO's: under SB3's PPO the policy's calls are SB3's
    model = model_of(PPO, venv_of(FakeDictEnv()), n_steps=8)
    collect(model)
    assert model.policy.last_values_intrinsic is None and model.policy.take_last_chunk() is None


def test_sb3_callbacks_of_every_kind_still_run_after_dual_streams():
    seen = []
    record = RecordInfos()
    model = model_of(DualValuePPO, venv_of(FakeDictEnv(reward_i=0.5)), n_steps=8)
    model.learn(8, callback=[record])
    model.learn(8, callback=lambda local_vars, global_vars: seen.append(1) is None)
    assert len(record.steps) == 8 and all("reward_intrinsic" in i[0] for i in record.steps)
    assert len(seen) >= 8
    model.learn(8, callback=None)  # and none


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(),
        # value clipping, raw advantages, and an approx-KL early stop within the first epoch
        dict(clip_range_vf=0.1, normalize_advantage=False, target_kl=1e-3, learning_rate=3e-3),
    ],
)
def test_rho_zero_update_is_sb3_ppos_bit_for_bit(kwargs):
    # the copied loop of PPO.train: with rho = 0, no V_i loss and no lever, the same weights
    same = dict(gamma=0.99, learning_rate=3e-4, ent_coef=0.01, n_epochs=2) | kwargs
    ppo = model_of(PPO, venv_of(FakeDictEnv(max_steps=6), FakeDictEnv(max_steps=6)), **same)
    dual = model_of(DualValuePPO, venv_of(FakeDictEnv(max_steps=6), FakeDictEnv(max_steps=6)),
                    rho=0.0, vf_coef_intrinsic=0.0, **same)  # fmt: skip
    dual.policy.load_state_dict(ppo.policy.state_dict())
    for model in (ppo, dual):
        collect(model)
        np.random.seed(3)  # noqa: NPY002  (SB3's minibatch permutation)
        model.train()
    if "target_kl" in kwargs:  # it stopped early: fewer steps than 2 epochs of 6 minibatches
        assert ppo.policy.optimizer.state[ppo.policy.log_std]["step"] < 12
    after = dual.policy.state_dict()
    for name, value in ppo.policy.state_dict().items():
        assert th.equal(value, after[name]), name
    for key in ("train/loss", "train/value_loss", "train/approx_kl", "train/clip_fraction"):
        assert ppo.logger.name_to_value[key] == dual.logger.name_to_value[key], key
