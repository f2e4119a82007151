"""The shaping wrappers: keys, values, episode ends, batched == per-env, ablations, bad input."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv
from tiny_scorer import TinyScorer

from evovla_sb3.envs import make_env
from evovla_sb3.errors import InvalidConfigError
from evovla_sb3.rewards.sar import StageCountMismatchError, StageTracker
from evovla_sb3.rewards.shaping import INTRINSIC_TERMS, TERM_KEYS, ShapingConfig
from evovla_sb3.rewards.terms import StageTerm
from evovla_sb3.stages.dictionary import StageDictionary, Triplet
from evovla_sb3.stages.pipeline import load_shipped_dictionary
from evovla_sb3.wrappers import (
    MissingImageError,
    MissingPoseError,
    PoseCuriosity,
    StageAlignedReward,
    VecEvoVLAReward,
    shape_env,
)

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


@pytest.mark.parametrize("budget", [None, 0.02])
def test_vec_wrapper_matches_the_gymnasium_stack_step_for_step(dictionary, budget):
    cfg = small_config(exploration_budget=budget)
    gym_env = shape_env(stack_env(), TinyScorer(), dictionary, cfg)
    venv = VecEvoVLAReward(DummyVecEnv([stack_env]), TinyScorer(), dictionary, cfg)
    venv.seed(3)
    gym_env.reset(seed=3)
    vobs = venv.reset()
    for a in actions(15, seed=1):
        obs, reward, _, _, info = gym_env.step(a)
        vobs, vreward, _, vinfos = venv.step(a[None])
        for key in TERM_KEYS:
            assert vinfos[0][key] == pytest.approx(info[key], rel=1e-6, abs=1e-9), key
        assert vreward[0] == pytest.approx(reward, rel=1e-5, abs=1e-7)
        np.testing.assert_allclose(vobs["memory"][0], obs["memory"], rtol=1e-5, atol=1e-6)
        assert vobs["stage"][0] == obs["stage"]
        if budget is None:
            assert info["reward_budget"] == 0.0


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
