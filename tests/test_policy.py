"""EvoVLAPolicy and its extractor: shapes, missing keys, masks, refusals, SB3 PPO, save/load."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv, VecTransposeImage

from evovla_sb3.errors import InvalidConfigError
from evovla_sb3.policies import (
    BACKBONES,
    EvoVLAExtractor,
    EvoVLAPolicy,
    PrivilegedObservationError,
    register_backbone,
)

SHAPING_KEYS = ("stage", "instruction", "memory", "memory_mask")
ALL_KEYS = ("image", "wrist_image", "proprio", *SHAPING_KEYS)
SMALL = dict(
    features_dim=32,
    net_arch=dict(pi=[32], vf=[32]),
    features_extractor_kwargs=dict(view_dim=16, vector_dim=16),
)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


class FakeDictEnv(gym.Env):
    """A tiny seeded Dict env shaped like a Discoverse-L task behind the shaping wrappers.

    Args:
        keys: observation keys to expose (from :data:`ALL_KEYS`, plus ``state``).
        image_size: side of the square uint8 views.
        max_steps: episodes are truncated after this many steps.
        terminate_at: step at which episodes terminate; ``"random"`` draws it in
            ``[2, 2 * max_steps]`` each reset (so some episodes terminate, some truncate);
            None: never.
        reward_e: constant extrinsic reward, or None for a seeded random one.
        reward_i: if not None, infos carry ``reward_extrinsic`` = r_e and ``reward_intrinsic``
            = this constant (and the env's reward is ``r_e + 0.6 r_i``, like the wrapper's).
        noise: fill the vector keys with seeded noise (else zeros); ``proprio[0]`` is always
            the episode's progress ``t / max_steps``.
    """

    def __init__(
        self,
        keys=ALL_KEYS,
        image_size: int = 16,
        max_steps: int = 8,
        terminate_at="random",
        reward_e: float | None = None,
        reward_i: float | None = None,
        noise: bool = True,
    ):
        box = spaces.Box
        all_spaces = {
            "image": box(0, 255, (image_size, image_size, 3), np.uint8),
            "wrist_image": box(0, 255, (image_size, image_size, 3), np.uint8),
            "proprio": box(-1, 1, (14,), np.float32),
            "state": box(-1, 1, (7,), np.float32),
            "stage": spaces.Discrete(5),
            "instruction": box(-1, 1, (8,), np.float32),
            "memory": box(-np.inf, np.inf, (4, 16), np.float32),
            "memory_mask": spaces.MultiBinary(4),
        }
        self.observation_space = spaces.Dict({k: all_spaces[k] for k in keys})
        self.action_space = box(-1, 1, (7,), np.float32)
        self.max_steps, self.terminate_at = max_steps, terminate_at
        self.reward_e, self.reward_i, self.noise = reward_e, reward_i, noise
        self.n_truncated = self.n_terminated = 0

    def _obs(self):
        rng, obs = self.np_random, {}
        for key, space in self.observation_space.spaces.items():
            if key in ("image", "wrist_image"):
                obs[key] = rng.integers(0, 256, space.shape, dtype=np.uint8)
            elif key == "stage":
                obs[key] = np.int64(min(self.t // 2, 4))
            elif key == "memory_mask":  # empty at the first step, filling up
                obs[key] = (np.arange(4) < self.t).astype(np.int8)
            else:
                obs[key] = rng.uniform(-1, 1, space.shape).astype(np.float32) * self.noise
        if "proprio" in obs:
            obs["proprio"][0] = self.t / self.max_steps  # makes the value learnable
        return obs

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        self.end = self.terminate_at
        if self.terminate_at == "random":
            self.end = int(self.np_random.integers(2, 2 * self.max_steps + 1))
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        r_e = self.reward_e if self.reward_e is not None else float(self.np_random.normal())
        terminated = self.end is not None and self.t >= self.end
        truncated = not terminated and self.t >= self.max_steps
        self.n_terminated += terminated
        self.n_truncated += truncated
        info, reward = {}, r_e
        if self.reward_i is not None:
            info = {"reward_extrinsic": r_e, "reward_intrinsic": self.reward_i}
            info.update(reward_stage=self.reward_i, reward_curiosity=0.0, reward_progress=0.0)
            reward = r_e + 0.6 * self.reward_i
        return self._obs(), reward, terminated, truncated, info


def make_policy(keys=ALL_KEYS, image_size=16, **kwargs):
    env = FakeDictEnv(keys=keys, image_size=image_size)
    args = {**SMALL, **kwargs}
    return EvoVLAPolicy(env.observation_space, env.action_space, lambda _: 3e-4, **args), env


def batch(env, n=3, seed=0):
    env.reset(seed=seed)
    obs = [env.step(env.action_space.sample())[0] for _ in range(n)]
    return {k: np.stack([o[k] for o in obs]) for k in obs[0]}


def test_shapes_and_dual_methods_agree_with_sb3_ones():
    policy, env = make_policy()
    obs, _ = policy.obs_to_tensor(batch(env))
    with th.no_grad():
        th.manual_seed(0)
        actions, values, log_prob = policy(obs)
        th.manual_seed(0)
        actions_d, v_e, v_i, log_prob_d = policy.forward_dual(obs)
        assert actions.shape == (3, 7) and values.shape == (3, 1) and log_prob.shape == (3,)
        assert th.equal(actions, actions_d) and th.equal(values, v_e)
        assert th.equal(log_prob, log_prob_d) and v_i.shape == (3, 1)
        values2, log_prob2, entropy = policy.evaluate_actions(obs, actions)
        e, i, lp, ent = policy.evaluate_actions_dual(obs, actions)
        assert th.allclose(values2, values) and th.allclose(log_prob2, log_prob)
        assert entropy.shape == (3,) and th.equal(e, values2) and th.equal(lp, log_prob2)
        assert th.equal(ent, entropy) and th.equal(i, v_i)
        pv_e, pv_i = policy.predict_values_dual(obs)
        assert th.equal(policy.predict_values(obs), pv_e) and th.equal(pv_i, v_i)
        # V_i is its own head, not a copy of V_e
        assert not th.allclose(pv_e, pv_i)
        chunk = policy.predict_action_chunk(obs)
        assert chunk.shape == (3, 8, 7)
        # row 0 is the Gaussian mean PPO samples around (the deterministic action)
        mean = policy.get_distribution(obs).get_actions(deterministic=True)
        assert th.allclose(chunk[:, 0], mean)
        assert not th.allclose(chunk[:, 1], chunk[:, 0])
    # numpy input (a VecEnv batch) works too, and the chunk carries gradients for BC
    chunk_np = policy.predict_action_chunk(batch(env))
    assert chunk_np.shape == (3, 8, 7) and chunk_np.requires_grad


def test_separate_actor_and_critic_extractors():
    policy, env = make_policy(share_features_extractor=False)
    assert policy.pi_features_extractor is not policy.vf_features_extractor
    obs, _ = policy.obs_to_tensor(batch(env))
    with th.no_grad():
        th.manual_seed(0)
        actions, values, log_prob = policy(obs)
        th.manual_seed(0)
        actions_d, v_e, _, log_prob_d = policy.forward_dual(obs)
        assert th.equal(actions, actions_d) and th.equal(values, v_e)
        assert th.equal(policy.predict_values_dual(obs)[0], policy.predict_values(obs))
        assert policy.predict_action_chunk(obs).shape == (3, 8, 7)


def test_optimizer_owns_every_parameter_and_film_starts_as_identity():
    policy, _ = make_policy(chunk_size=4)
    owned = {id(p) for group in policy.optimizer.param_groups for p in group["params"]}
    assert owned == {id(p) for p in policy.parameters()}
    assert len(policy.chunk_heads) == 3
    film = policy.features_extractor.film
    assert set(film) == {"image", "wrist_image"}
    assert all(th.count_nonzero(layer.weight) == 0 for layer in film.values())


@pytest.mark.parametrize(
    "keys",
    [
        ("proprio",),
        ("image",),
        ("image", "wrist_image", "proprio"),  # a bare task env: no shaping keys
        ("proprio", "stage", "instruction"),  # instruction without images: no FiLM
        ALL_KEYS,
    ],
)
def test_branches_follow_the_keys_present(keys):
    policy, env = make_policy(keys=keys)
    extractor = policy.features_extractor
    assert sorted(extractor.encoders) == sorted(k for k in keys if "image" in k)
    assert (extractor.memory is not None) == ("memory" in keys)
    assert (extractor.film is not None) == ("instruction" in keys and "image" in keys)
    assert (extractor.instruction is not None) == ("instruction" in keys)
    with th.no_grad():
        chunk = policy.predict_action_chunk(batch(env))
    assert chunk.shape == (3, 8, 7) and th.isfinite(chunk).all()


@pytest.mark.parametrize("pooling", ["attention", "mean"])
def test_memory_mask_all_false_is_finite_and_masked_tokens_are_ignored(pooling):
    policy, env = make_policy(memory_pooling=pooling)
    obs = batch(env)
    obs["memory_mask"][:] = 0
    obs["memory_mask"][1, :2] = 1  # row 1 has two valid tokens; rows 0 and 2 none
    tensors, _ = policy.obs_to_tensor(obs)
    with th.no_grad():
        features = policy.extract_features(tensors)
        assert th.isfinite(features).all()
        changed = {k: v.clone() for k, v in tensors.items()}
        changed["memory"][0] += 100.0  # every token of row 0 is masked
        changed["memory"][1, 2:] -= 50.0  # the masked tokens of row 1
        assert th.allclose(policy.extract_features(changed), features)
        changed["memory"][1, 0] += 1.0  # a valid token: the features must move
        assert not th.allclose(policy.extract_features(changed)[1], features[1])


def test_privileged_state_refused_unless_allowed():
    env = FakeDictEnv(keys=("image", "proprio", "state"))
    with pytest.raises(PrivilegedObservationError, match="obs_mode='pixels'.*allow_privileged"):
        EvoVLAPolicy(env.observation_space, env.action_space, lambda _: 3e-4, **SMALL)
    with pytest.raises(PrivilegedObservationError):  # the extractor refuses it on its own too
        EvoVLAExtractor(env.observation_space)
    policy = EvoVLAPolicy(
        env.observation_space, env.action_space, lambda _: 3e-4, allow_privileged=True, **SMALL
    )
    assert "state" in policy.features_extractor.vectors


def test_bad_arguments_are_typed_errors():
    env = FakeDictEnv()
    space, act = env.observation_space, env.action_space
    with pytest.raises(InvalidConfigError, match="chunk_size"):
        EvoVLAPolicy(space, act, lambda _: 3e-4, chunk_size=0)
    with pytest.raises(InvalidConfigError, match="not registered"):
        EvoVLAPolicy(space, act, lambda _: 3e-4, backbone="vit_huge")
    with pytest.raises(InvalidConfigError, match="policy kwargs"):
        EvoVLAPolicy(space, act, lambda _: 3e-4, features_extractor_kwargs=dict(backbone="cnn"))
    with pytest.raises(InvalidConfigError, match="Box action space"):
        EvoVLAPolicy(space, spaces.Discrete(3), lambda _: 3e-4)
    with pytest.raises(InvalidConfigError, match="at least 36x36"):
        EvoVLAPolicy(space, act, lambda _: 3e-4, backbone="nature_cnn")
    with pytest.raises(InvalidConfigError, match="Dict observation"):
        EvoVLAExtractor(spaces.Box(-1, 1, (3,)))


@pytest.mark.parametrize(("backbone", "size"), [("cnn", 16), ("nature_cnn", 36), ("resnet18", 16)])
def test_backbones(backbone, size):
    policy, env = make_policy(keys=("image", "proprio"), image_size=size, backbone=backbone)
    obs = batch(env, n=2)
    tensors, _ = policy.obs_to_tensor(obs)
    _, log_prob, _ = policy.evaluate_actions(tensors, th.zeros(2, 7))
    log_prob.mean().backward()  # gradients reach the backbone
    first_conv = next(
        m
        for m in policy.features_extractor.encoders["image"].modules()
        if isinstance(m, th.nn.Conv2d)
    )
    assert first_conv.weight.grad is not None and first_conv.weight.grad.abs().sum() > 0


def test_register_backbone():
    register_backbone(
        "tiny_test",
        lambda c, hw, d: th.nn.Sequential(th.nn.Flatten(), th.nn.Linear(c * hw[0] * hw[1], d)),
    )
    try:
        policy, env = make_policy(keys=("image",), backbone="tiny_test")
        assert policy.predict_action_chunk(batch(env)).shape == (3, 8, 7)
    finally:
        del BACKBONES["tiny_test"]


def test_channel_first_and_channel_last_spaces_give_the_same_outputs():
    """A policy on the env's HWC space (e.g. for BC) and one on SB3's transposed CHW space."""
    last, env = make_policy()
    first_space = spaces.Dict(
        {
            k: VecTransposeImage.transpose_space(s) if "image" in k else s
            for k, s in env.observation_space.spaces.items()
        }
    )
    first = EvoVLAPolicy(first_space, env.action_space, lambda _: 3e-4, **SMALL)
    first.load_state_dict(last.state_dict())
    obs = batch(env)
    obs_first = {k: v.transpose(0, 3, 1, 2) if "image" in k else v for k, v in obs.items()}
    with th.no_grad():
        a = last.predict_action_chunk(obs)
        b = first.predict_action_chunk(obs_first)
        # SB3's predict() also accepts HWC images for a CHW policy (it transposes them)
        c = first.predict_action_chunk(obs)
    assert th.allclose(a, b, atol=1e-6) and th.allclose(a, c, atol=1e-6)


def test_plain_sb3_ppo_learns_with_the_policy_on_the_stack_task():
    from evovla_sb3.envs import make_env

    venv = DummyVecEnv([lambda: make_env("stack", obs_mode="pixels", image_size=16)])
    model = PPO(
        EvoVLAPolicy,
        venv,
        n_steps=32,
        batch_size=32,
        n_epochs=1,
        seed=0,
        device="cpu",
        policy_kwargs=SMALL,
    )
    assert isinstance(model.env, VecTransposeImage)  # SB3 transposed the two views
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(64)
    assert model.num_timesteps == 64
    assert any(not th.equal(a, b) for a, b in zip(before, model.policy.parameters(), strict=True))
    venv.close()


def test_save_load_round_trip(tmp_path):
    venv = DummyVecEnv([lambda: FakeDictEnv()])
    kwargs = dict(SMALL, chunk_size=4, memory_pooling="mean", film=False, log_std_init=-1.0)
    model = PPO(
        EvoVLAPolicy,
        venv,
        n_steps=16,
        batch_size=16,
        n_epochs=1,
        seed=0,
        device="cpu",
        policy_kwargs=kwargs,
    )
    model.learn(16)
    obs = batch(FakeDictEnv(), n=4, seed=3)
    model.save(tmp_path / "model.zip")
    loaded = PPO.load(tmp_path / "model.zip", device="cpu")
    model.policy.save(tmp_path / "policy.pt")
    policy = EvoVLAPolicy.load(tmp_path / "policy.pt", device="cpu")
    for other in (loaded.policy, policy):
        assert (other.chunk_size, other.memory_pooling, other.film) == (4, "mean", False)
        assert other.features_extractor.film is None
        np.testing.assert_array_equal(
            model.predict(obs, deterministic=True)[0], other.predict(obs, deterministic=True)[0]
        )
        with th.no_grad():
            assert th.equal(model.policy.predict_action_chunk(obs), other.predict_action_chunk(obs))
            t_obs, _ = model.policy.obs_to_tensor(obs)
            for a, b in zip(
                model.policy.predict_values_dual(t_obs),
                other.predict_values_dual(t_obs),
                strict=True,
            ):
                assert th.equal(a, b)


def test_proprio_indices_read_only_the_picked_entries():
    policy, env = make_policy(
        keys=("image", "proprio"),
        features_extractor_kwargs=dict(view_dim=16, vector_dim=16, proprio_indices=(0, 1, 2)),
    )
    extractor = policy.features_extractor
    assert extractor.vectors["proprio"][1].in_features == 3
    obs = batch(env, n=4)
    changed = {k: v.copy() for k, v in obs.items()}
    changed["proprio"][:, 3:] += 0.5  # entries the policy does not read
    with th.no_grad():
        same = policy.predict_action_chunk(obs), policy.predict_action_chunk(changed)
        changed["proprio"][:, 1] += 0.5  # one it reads
        other = policy.predict_action_chunk(changed)
    assert th.equal(*same)
    assert not th.equal(same[0], other)


@pytest.mark.parametrize(
    ("indices", "match"), [((0, 14), r"\[0, 14\)"), ((1, 1), "repeated"), ((), "distinct")]
)
def test_bad_proprio_indices_are_typed_errors(indices, match):
    env = FakeDictEnv(keys=("image", "proprio"))
    with pytest.raises(InvalidConfigError, match=match):
        EvoVLAExtractor(env.observation_space, proprio_indices=indices)
    env = FakeDictEnv(keys=("image",))
    with pytest.raises(InvalidConfigError, match="needs a 1-D 'proprio'"):
        EvoVLAExtractor(env.observation_space, proprio_indices=(0,))
