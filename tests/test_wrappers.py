"""The shaping wrappers: keys, values, episode ends, batched == per-env, ablations, bad input."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv
from tiny_scorer import TinyScorer

from evovla_sb3.envs import make_env
from evovla_sb3.errors import InvalidConfigError
from evovla_sb3.rewards.memory import MemoryConfig
from evovla_sb3.rewards.poe import POEConfig
from evovla_sb3.rewards.sar import SARConfig, StageCountMismatchError, StageTracker
from evovla_sb3.rewards.shaping import (
    INTRINSIC_TERMS,
    STEP_INFO,
    TERM_KEYS,
    ShapingConfig,
    ShapingStackError,
)
from evovla_sb3.rewards.terms import StageTerm
from evovla_sb3.rewards.threads import intra_op_threads
from evovla_sb3.stages.dictionary import StageDictionary, Triplet
from evovla_sb3.stages.pipeline import load_shipped_dictionary
from evovla_sb3.wrappers import (
    IntrinsicReward,
    MemoryGatedProgress,
    MissingImageError,
    MissingPoseError,
    PoseCuriosity,
    StageAlignedReward,
    VecEvoVLAReward,
    shape_env,
)
from evovla_sb3.wrappers.providers import InfoPoseProvider, PosesInInfo

IMAGE = 32
SMALL_POE = {"width": 32, "batch_size": 16, "replay_size": 256}
SMALL_MEM = {"dim": 16, "length": 8, "top_k": 2, "gru_hidden": 16}


def small_config(*ablations, **overrides) -> ShapingConfig:
    cfg = ShapingConfig.ablation(*ablations, **overrides)
    if cfg.poe is not None:
        cfg.poe = cfg.poe.replace(**SMALL_POE)
    if cfg.memory is not None:
        cfg.memory = cfg.memory.replace(**SMALL_MEM)
    return cfg


@pytest.fixture(scope="module")
def dictionary():
    return load_shipped_dictionary("stack")


def stack_env(max_episode_steps=None):
    return make_env("stack", obs_mode="both", image_size=IMAGE, max_episode_steps=max_episode_steps)


def actions(n_steps, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-1, 1, size=(n_steps, 7)).astype(np.float32)


def test_full_stack_writes_every_key_and_combines_as_eq1(dictionary):
    scorer = TinyScorer()
    env = shape_env(stack_env(), scorer, dictionary, small_config(rho=0.6))
    obs, _ = env.reset(seed=0)
    assert {"stage", "instruction", "memory", "memory_mask"} <= set(obs)
    assert obs["stage"] == 0 and not obs["memory_mask"].any()  # empty store at the start
    assert env.observation_space.contains(obs)
    for a in actions(12):
        obs, reward, _, _, info = env.step(a)
        assert env.observation_space.contains(obs)
        for key in TERM_KEYS:
            assert np.isfinite(info[key]), key
        intrinsic = sum(info[k] for k in INTRINSIC_TERMS)  # the budget's share included
        assert info["reward_intrinsic"] == pytest.approx(intrinsic, abs=1e-12)
        assert reward == pytest.approx(info["reward_extrinsic"] + 0.6 * intrinsic, abs=1e-12)
        assert 0.0 <= info["progress_gate"] <= 1.0
        assert info["reward_progress"] == pytest.approx(
            info["progress_gate"] * info["reward_progress_base"], rel=1e-5, abs=1e-9
        )
    assert obs["memory_mask"].sum() == 2  # top_k items selected once the store fills
    # texts encoded once (dictionary + instruction), whatever the number of steps
    assert scorer.text_encoder_calls == 2


#: one non-default value per ShapingConfig field (None: the ablation / no-budget / torch's threads
#: variants too), each run through both entry points; every field must be here
FIELD_CASES = {
    "rho": {"rho": 0.25},
    "sar": {  # every SARConfig field off its default, with a gate that fires within a few steps
        "sar": SARConfig(
            tau=0.1,
            alpha=0.3,
            window=3,
            min_dwell=2,
            gate_threshold=0.01,
            theta=0.1,
            lookahead=2,
            smoothing=False,
            use_hard_negatives=False,
        )
    },
    "poe": {"poe": POEConfig(**SMALL_POE, lr=3e-3, eta=2.0, lambda_inverse=0.5, update_every=2)},
    "poe=None": {"poe": None},
    "memory": {
        "memory": MemoryConfig(
            **SMALL_MEM, lr=3e-3, write_rate=0.5, bptt_steps=4, progress_epsilon=0.01
        )
    },
    "memory=None": {"memory": None},
    "seed": {"seed": 7},
    "device": {"device": "cuda" if th.cuda.is_available() else "cpu:0"},
    "torch_threads": {"torch_threads": 2},
    "torch_threads=None": {"torch_threads": None},
    "exploration_budget": {"exploration_budget": 0.05},
    "exploration_budget=None": {"exploration_budget": None},
}
#: the fields that say where the numbers are computed, not what they are
PLACEMENT_FIELDS = ("device", "torch_threads")
FIELD_STEPS, FIELD_EPISODE = 14, 6  # two episode ends: the reset paths are compared too
POLICY_KEYS = ("stage", "memory", "memory_mask")


def posed_stack_env():
    # poses from info: the VecEnv sees the terminal states as the gymnasium stack does
    return PosesInInfo(stack_env(max_episode_steps=FIELD_EPISODE))


def field_config(case: str | None) -> ShapingConfig:
    cfg = small_config()
    for name, value in FIELD_CASES.get(case, {}).items():
        setattr(cfg, name, value)
    return cfg


def _record(info: dict, reward, obs: dict, next_obs: dict) -> dict:
    """One step as both entry points must report it: the info terms, the reward (as the VecEnv's
    float32), the policy keys of the step's observation and of the one acted on next."""
    terms = {key: info[key] for group in STEP_INFO.values() for key in group if key in info}
    return {
        **terms,
        "reward": np.float32(reward),
        **{f"obs.{k}": obs[k] for k in POLICY_KEYS if k in obs},
        **{f"next.{k}": next_obs[k] for k in POLICY_KEYS if k in next_obs},
    }


def _gym_trace(dictionary, cfg: ShapingConfig) -> list[dict]:
    env = posed_stack_env()
    poses = InfoPoseProvider.for_discoverse(env.unwrapped.object_names)
    env = shape_env(env, TinyScorer(), dictionary, cfg, pose_provider=poses)
    env.reset(seed=3)
    trace = []
    for a in actions(FIELD_STEPS, seed=1):
        obs, reward, terminated, truncated, info = env.step(a)
        next_obs = env.reset()[0] if terminated or truncated else obs
        trace.append(_record(info, reward, obs, next_obs))
    env.close()
    return trace


def _vec_trace(dictionary, cfg: ShapingConfig) -> list[dict]:
    venv = DummyVecEnv([posed_stack_env])
    poses = InfoPoseProvider.for_discoverse(venv.envs[0].unwrapped.object_names)
    venv = VecEvoVLAReward(venv, TinyScorer(), dictionary, cfg, pose_provider=poses)
    venv.seed(3)
    venv.reset()
    trace = []
    for a in actions(FIELD_STEPS, seed=1):
        vobs, rewards, dones, infos = venv.step(a[None])
        next_obs = {k: v[0] for k, v in vobs.items()}
        obs = infos[0]["terminal_observation"] if dones[0] else next_obs
        trace.append(_record(infos[0], rewards[0], obs, next_obs))
    venv.close()
    return trace


def _differs(trace: list[dict], other: list[dict]) -> bool:
    return any(
        not np.array_equal(a[k], b[k], equal_nan=True)
        for a, b in zip(trace, other, strict=True)
        for k in a.keys() & b.keys()
    )


def _callers_threads(cfg: ShapingConfig):
    """Run at the reward models' own torch thread count, so that nothing switches it mid-step.

    A caller at another count has the shaping switch torch's thread count around each
    reward-model call while a world-model gradient step may be running in its worker thread;
    measured on the 2-core machine, that flips the last bits (~1e-12) of ``r_cur`` in some runs,
    in each entry point alone: a race of the overlap, not a difference of order.
    """
    return intra_op_threads(cfg.torch_threads)


@pytest.fixture(scope="module")
def default_trace(dictionary):
    cfg = field_config(None)
    with _callers_threads(cfg):
        return _gym_trace(dictionary, cfg)


@pytest.mark.parametrize("case", list(FIELD_CASES))
def test_wrapper_stack_and_vec_wrapper_give_identical_rewards_for_each_config_field(
    dictionary, default_trace, case
):
    """The gymnasium stack and VecEvoVLAReward run one step order (ShapingStep): with any
    ShapingConfig field off its default, every reward, info term and policy key is bit-equal,
    step for step, over two episode ends."""
    cfg = field_config(case)
    with _callers_threads(cfg):
        ours, batched = _gym_trace(dictionary, cfg), _vec_trace(dictionary, cfg)
    for t, (a, b) in enumerate(zip(ours, batched, strict=True)):
        # the stack reports the keys of the wrappers it has (every term); the VecEnv all of them
        assert set(TERM_KEYS) <= a.keys() <= b.keys(), t
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=f"step {t}: {key}")
    if case.split("=")[0] not in PLACEMENT_FIELDS:  # (those may change the rounding only)
        # the field reached the numbers: a field that both entry points ignored would match too
        assert _differs(ours, default_trace), case
    if case == "sar":
        assert any(step["stage_advanced"] for step in ours)  # target switches are compared too


def test_the_field_cases_cover_every_shaping_config_field():
    assert {case.split("=")[0] for case in FIELD_CASES} == set(ShapingConfig.model_fields)


def test_vec_episode_end_scores_terminal_obs_and_resets_that_env(dictionary):
    venv = VecEvoVLAReward(
        DummyVecEnv([lambda: stack_env(max_episode_steps=5), lambda: stack_env()]),
        TinyScorer(),
        dictionary,
        small_config(),
    )
    venv.seed(0)
    venv.reset()
    for a in actions(5):
        obs, _, dones, infos = venv.step(np.stack([a, a]))
    assert dones.tolist() == [True, False]
    terminal = infos[0]["terminal_observation"]
    assert {"stage", "instruction", "memory", "memory_mask"} <= set(terminal)
    assert terminal["memory_mask"].sum() > 0  # the terminal step's context, before the reset
    assert not obs["memory_mask"][0].any() and obs["memory_mask"][1].any()
    assert obs["stage"][0] == 0
    assert venv.shaping.progress.memory.t.tolist() == [0, 5]
    assert not venv.shaping.curiosity.has_prev[0] or venv.shaping.curiosity.has_prev[1]
    # the terminal step still got a curiosity reward? not for a simulator-reading provider
    assert infos[0]["reward_curiosity"] == 0.0 and infos[1]["reward_curiosity"] > 0.0


@pytest.mark.parametrize(
    ("ablation", "absent_key", "zero_term"),
    [("no_memory", "memory", "reward_progress"), ("no_poe", None, "reward_curiosity")],
)
def test_ablations_remove_their_term(dictionary, ablation, absent_key, zero_term):
    env = shape_env(stack_env(), TinyScorer(), dictionary, small_config(ablation))
    obs, _ = env.reset(seed=0)
    if absent_key:
        assert absent_key not in obs
    for a in actions(4):
        _, _, _, _, info = env.step(a)
        assert info[zero_term] == 0.0
        assert set(TERM_KEYS) <= set(info)


def test_no_smoothing_makes_r_stage_a_raw_score_difference(dictionary):
    env = StageAlignedReward(
        stack_env(), TinyScorer(), dictionary, config=small_config("no_smoothing").sar
    )
    env.reset(seed=0)
    scores = []
    for a in actions(4):
        _, _, _, _, info = env.step(a)
        scores.append((info["stage_score"], info["reward_stage"]))
    # u_bar = u: r_stage(t) = u_0(t) - u_0(t-1) while stage 0 is active (u_bar starts at 0)
    assert scores[0][1] == pytest.approx(scores[0][0])
    assert scores[1][1] == pytest.approx(scores[1][0] - scores[0][0])


def test_gymnasium_checker_passes_on_the_stage_aligned_env(dictionary):
    # SAR resets with the episode, so the checker's same-seed determinism holds; POE and the
    # memory learn online across episodes, so their rewards are not a function of the seed
    # alone (spaces of the full stack are checked in test_full_stack_writes_every_key...)
    from gymnasium.utils.env_checker import check_env

    check_env(StageAlignedReward(stack_env(), TinyScorer(), dictionary), skip_render_check=True)


def test_spec_records_the_wrapper_stack(dictionary):
    env = gym.make("EvoVLA/Stack-v0", obs_mode="both", image_size=IMAGE)
    env = shape_env(env, TinyScorer(), dictionary, small_config())
    names = [w.name for w in env.spec.additional_wrappers]
    assert names[-5:] == [
        "StageAlignedReward",
        "PoseCuriosity",
        "MemoryGatedProgress",
        "CappedExploration",  # the default exploration budget
        "IntrinsicReward",
    ]


def test_the_terms_run_in_one_order_however_the_wrappers_are_stacked(dictionary):
    """POE reads the active stage's target from SAR whether SAR is wrapped below or above it."""
    cfg = small_config()
    below = PoseCuriosity(StageAlignedReward(stack_env(), TinyScorer(), dictionary), config=cfg.poe)
    above = StageAlignedReward(PoseCuriosity(stack_env(), config=cfg.poe), TinyScorer(), dictionary)
    for env in (below, above):
        env.reset(seed=0)
    for a in actions(6):
        infos = [env.step(a)[-1] for env in (below, above)]
        for key in ("reward_stage", "stage", "reward_curiosity", "reward_progress_base"):
            assert infos[0][key] == infos[1][key], key


def test_a_wrapper_applied_twice_or_the_memory_without_sar_is_refused(dictionary):
    env = PoseCuriosity(StageAlignedReward(stack_env(), TinyScorer(), dictionary))
    with pytest.raises(ShapingStackError, match="already wrapped in PoseCuriosity"):
        PoseCuriosity(env)
    with pytest.raises(InvalidConfigError, match="rho"):
        IntrinsicReward(env, rho=-1.0)
    shaped = IntrinsicReward(env)  # the constructors that failed left the stack as it was
    with pytest.raises(ShapingStackError, match="already wrapped in IntrinsicReward"):
        IntrinsicReward(shaped)
    with pytest.raises(TypeError, match="needs a StageAlignedReward below it"):
        MemoryGatedProgress(PoseCuriosity(stack_env()))


def test_env_without_images_is_refused_with_the_fix(dictionary):
    with pytest.raises(MissingImageError, match="obs_mode='pixels' or 'both'"):
        StageAlignedReward(make_env("stack", obs_mode="state"), TinyScorer(), dictionary)


def test_env_without_pose_is_refused_with_the_fix():
    env = gym.make("CartPole-v1")
    with pytest.raises(MissingPoseError, match="ObservationPoseProvider"):
        PoseCuriosity(env)


def test_dictionary_of_another_stage_count_than_the_tracker_is_refused(dictionary):
    other = StageDictionary("x", "y", [Triplet("a", "b", "c")] * 3)
    with pytest.raises(StageCountMismatchError, match="has 3"):
        StageTerm(TinyScorer(), other, 1, tracker=StageTracker(1, dictionary.num_stages))


def test_shaping_config_round_trips_and_rejects_unknown_keys():
    cfg = small_config("no_hard_negatives")
    again = ShapingConfig.from_dict(cfg.to_dict())
    assert again == cfg
    with pytest.raises(InvalidConfigError, match=r"shaping config: unknown key\(s\) \['gamma'\]"):
        ShapingConfig.from_dict({"rho": 0.6, "gamma": 0.9})
    with pytest.raises(InvalidConfigError, match=r"sar: unknown key\(s\) \['temperature'\]"):
        ShapingConfig.from_dict({"sar": {"temperature": 0.1}})
    with pytest.raises(Exception, match="rho"):
        ShapingConfig(rho=-1.0)
    with pytest.raises(Exception, match="unknown ablation"):
        ShapingConfig.ablation("no_reward")


def test_every_shaping_config_field_reaches_both_entry_points(dictionary):
    """shape_env's wrapper stack and VecEvoVLAReward read the same ShapingConfig the same way;
    a new ShapingConfig field fails here until it is checked on both."""
    import torch as th

    from evovla_sb3.rewards.sar import SARConfig
    from evovla_sb3.wrappers import CappedExploration, IntrinsicReward, MemoryGatedProgress

    cfg = small_config(rho=0.3, seed=7, torch_threads=2, exploration_budget=0.25)
    cfg.sar = SARConfig(tau=0.1, window=4, theta=0.6)
    scorer = TinyScorer()
    env = shape_env(stack_env(), scorer, dictionary, cfg)
    shaping = VecEvoVLAReward(DummyVecEnv([stack_env]), scorer, dictionary, cfg).shaping

    def layer(cls):
        found = env
        while not isinstance(found, cls):
            found = found.env
        return found

    def weights(module) -> list:
        return [p.detach().clone() for p in module.parameters()]

    stage, cur = layer(StageAlignedReward).term, layer(PoseCuriosity).term
    prog = layer(MemoryGatedProgress).term
    checks = {
        "rho": (layer(IntrinsicReward).rho, shaping.config.rho, 0.3),
        "sar": (stage.config, shaping.stage.config, cfg.sar),
        "poe": (cur.config, shaping.curiosity.config, cfg.poe.replace(action_dim=7)),
        "memory": (
            prog.config,
            shaping.progress.config,
            cfg.memory.replace(input_dim=scorer.embed_dim),
        ),
        "device": (cur.model.device, shaping.curiosity.model.device, th.device("cpu")),
        "torch_threads": (
            (stage.threads, cur.threads, prog.threads),
            (shaping.stage.threads, shaping.curiosity.threads, shaping.progress.threads),
            (2, 2, 2),
        ),
        "exploration_budget": (
            layer(CappedExploration).budget.budget,
            shaping.budget.budget,
            0.25,
        ),
    }
    for name, (ours, batched, expected) in checks.items():
        assert ours == batched == expected, name
    # the seed: the same initial world-model and memory weights on both sides
    for a, b in zip(
        weights(cur.model.forward_model),
        weights(shaping.curiosity.model.forward_model),
        strict=True,
    ):
        assert th.equal(a, b)
    for a, b in zip(weights(prog.memory.gru), weights(shaping.progress.memory.gru), strict=True):
        assert th.equal(a, b)
    assert set(checks) | {"seed"} == set(ShapingConfig.model_fields)
    env.close()
