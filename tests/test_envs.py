"""Every task: spec conformance, determinism, NaN-free rollouts, typed errors, instability."""

from __future__ import annotations

import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from conftest import run_expert
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from evovla_sb3.envs import TASKS, make_env
from evovla_sb3.envs.base import UNSTABLE_WARNING
from evovla_sb3.errors import (
    InvalidActionError,
    InvalidConfigError,
    InvalidObsModeError,
    UnknownTaskError,
)

EXPECTED_STAGES = {"stack": 18, "jujube_cup": 19, "block_bridge": 79, "stack_reversed": 18}
EXPECTED_CAPS = {"stack": 400, "jujube_cup": 400, "block_bridge": 1000, "stack_reversed": 400}


def test_stack_reversed_builds_the_tower_the_other_way():
    env = make_env("stack_reversed", obs_mode="state")
    _, infos, _ = run_expert(env, seed=0)
    assert infos[-1]["is_success"]
    ph = env.unwrapped.physics
    heights = {name: ph.pos(name)[2] for name in ("cube_a", "cube_b", "cube_c")}
    assert heights["cube_c"] < heights["cube_b"] < heights["cube_a"]  # C at the bottom
    env.close()


@pytest.mark.parametrize("obs_mode", ["state", "pixels", "both"])
def test_checkers_pass(task, obs_mode, make):
    env = make(task, obs_mode=obs_mode, image_size=32)
    gym_check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(env.unwrapped, warn=False)


@pytest.mark.parametrize(
    "obs_mode,keys",
    [
        ("state", {"proprio", "state"}),
        ("pixels", {"proprio", "image", "wrist_image"}),
        ("both", {"proprio", "state", "image", "wrist_image"}),
    ],
)
def test_observation_keys_and_image_size(task, obs_mode, keys, make):
    env = make(task, obs_mode=obs_mode, image_size=(48, 64))
    obs, info = env.reset(seed=0)
    assert set(obs) == keys
    assert env.observation_space.contains(obs)
    if "image" in obs:
        assert obs["image"].shape == obs["wrist_image"].shape == (48, 64, 3)
        assert obs["image"].std() > 0 and obs["wrist_image"].std() > 0  # not blank frames


def test_spec_cap_stages_instruction(task, make):
    env = make(task)
    assert env.spec.max_episode_steps == EXPECTED_CAPS[task]
    base = env.unwrapped
    assert base.num_stages == EXPECTED_STAGES[task] == len(set(base.stage_names))
    _, info = env.reset(seed=0)
    assert isinstance(base.instruction, str) and len(base.instruction) > 10
    assert info["instruction"] == base.instruction
    assert info["stage_gt"] == -1 and info["stage_complete"].shape == (base.num_stages,)
    assert info["is_success"] is False and info["unstable"] == 0


def test_info_keys_fixed_from_reset(task, make):
    env = make(task)
    _, info0 = env.reset(seed=1)
    _, reward, _, _, info1 = env.step(env.action_space.sample())
    assert set(info0) == set(info1)
    assert reward == 0.0


def test_make_by_module_prefix_in_fresh_process():
    code = (
        "import gymnasium as gym; env = gym.make('evovla_sb3:EvoVLA/Stack-v0'); "
        "obs, _ = env.reset(seed=0); print(sorted(obs))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "proprio" in out.stdout


def test_same_seed_identical_observations(task, make):
    env_a, env_b = (
        make(task, obs_mode="both", image_size=32),
        make(task, obs_mode="both", image_size=32),
    )
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (15, 7))
    obs_a, _ = env_a.reset(seed=7)
    obs_b, _ = env_b.reset(seed=7)
    for action in actions:
        for key in obs_a:
            np.testing.assert_array_equal(obs_a[key], obs_b[key])
        obs_a, *_ = env_a.step(action)
        obs_b, *_ = env_b.step(action)


def test_different_seeds_different_initial_conditions(task, make):
    env = make(task)
    states = [env.reset(seed=s)[0]["state"] for s in range(5)]
    for i in range(5):
        for j in range(i + 1, 5):
            assert not np.allclose(states[i], states[j])


def test_random_rollout_finite(task, make):
    env = make(task)
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(3)
    for _ in range(60):
        obs, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, 7))
        assert all(np.isfinite(v).all() for v in obs.values())
        assert info["unstable"] == 0
        if terminated or truncated:
            break


def test_unknown_task_and_obs_mode_errors():
    with pytest.raises(UnknownTaskError, match="valid tasks are: stack, jujube_cup, block_bridge"):
        make_env("stacking")
    with pytest.raises(InvalidObsModeError, match="'rgb'.*state, pixels, both"):
        make_env("stack", obs_mode="rgb")
    with pytest.raises(InvalidConfigError, match="image_size"):
        make_env("stack", obs_mode="pixels", image_size=4)


@pytest.mark.parametrize(
    "bad,match",
    [
        (np.zeros(6), r"shape \(6,\).*expects shape \(7,\)"),
        (np.zeros((1, 7)), r"shape \(1, 7\)"),
        (np.array([0, 0, np.nan, 0, 0, 0, 1.0]), "NaN or infinite"),
        (np.array([0, 0, 0, np.inf, 0, 0, 1.0]), "NaN or infinite"),
    ],
)
def test_bad_actions_raise_typed_errors(bad, match, make):
    env = make("stack")
    env.reset(seed=0)
    with pytest.raises(InvalidActionError, match=match):
        env.step(bad)


def test_unstable_simulation_truncates_with_last_finite_obs(make, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT into the working directory
    env = make("stack")
    obs0, _ = env.reset(seed=0)
    obs1, *_ = env.step(np.zeros(7))
    base = env.unwrapped
    dof = base.physics.free_dof["cube_a"]
    base.data.qvel[dof] = 1e12  # beyond MuJoCo's velocity bound: it warns and resets the data
    obs2, reward, terminated, truncated, info = env.step(np.zeros(7))
    assert truncated and not terminated and reward == 0.0
    assert info["unstable"] == UNSTABLE_WARNING
    for key in obs1:
        np.testing.assert_array_equal(obs2[key], obs1[key])
        assert np.isfinite(obs2[key]).all()


def test_registered_ids():
    for env_id, _, _ in TASKS.values():
        assert env_id in gym.registry


def test_rendering_without_gl_backend_raises_actionable_error():
    code = (
        "import evovla_sb3, gymnasium as gym\n"
        "from evovla_sb3.errors import RenderingError\n"
        "try:\n"
        "    gym.make('EvoVLA/Stack-v0', obs_mode='pixels').reset(seed=0)\n"
        "except RenderingError as err:\n"
        "    print('RenderingError:', err)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "DISPLAY"}
    env["MUJOCO_GL"] = "glfw"  # no display here: GLFW cannot create a context
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert "RenderingError:" in out.stdout, out.stderr
    assert "MUJOCO_GL=egl" in out.stdout


def test_observations_stay_in_space_under_extreme_actions(task, make):
    env = make(task)
    obs, _ = env.reset(seed=2)
    rng = np.random.default_rng(2)
    for step in range(150):
        action = np.sign(rng.uniform(-1, 1, 7))  # saturated commands push every joint limit
        obs, _, terminated, truncated, _ = env.step(action)
        assert env.observation_space.contains(obs), f"step {step}"
        if terminated or truncated:
            obs, _ = env.reset(seed=step)


def test_rendering_then_torch_optimizer_does_not_crash():
    """Mesa's LLVM loaded before triton's used to segfault the first torch optimizer."""
    code = (
        "import evovla_sb3, torch\n"
        "env = evovla_sb3.make_env('stack', obs_mode='pixels', image_size=32)\n"
        "env.reset(seed=0); env.close()\n"
        "torch.optim.Adam([torch.zeros(1, requires_grad=True)])\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr[-2000:]
