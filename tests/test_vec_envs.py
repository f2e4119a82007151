"""Policy envs in subprocesses: the poses reach the shaping through ``info``, and a
SubprocVecEnv stack shapes exactly the rewards of the DummyVecEnv one."""

from __future__ import annotations

import numpy as np
import pytest

from evovla_sb3.data.stats import load_task_stats
from evovla_sb3.envs import make_env
from evovla_sb3.rewards.compact import load_default_evaluator
from evovla_sb3.rewards.shaping import ShapingConfig
from evovla_sb3.stages.pipeline import load_shipped_dictionary
from evovla_sb3.training.envs import make_venv
from evovla_sb3.wrappers.providers import (
    POSES_KEY,
    InfoPoseProvider,
    MissingPoseError,
    ObservationPoseProvider,
    PosesInInfo,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_poses_in_info_are_the_simulators_terminal_states_included():
    env = PosesInInfo(make_env("stack", obs_mode="state", max_episode_steps=6))
    names = env.unwrapped.object_names
    from_obs = ObservationPoseProvider.for_discoverse(names)
    from_info = InfoPoseProvider.for_discoverse(names)
    obs, info = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(6):  # up to the truncation: the last info is the terminal state's
        for name in names:
            for a, b in zip(from_obs(obs, info, name), from_info(obs, info, name), strict=True):
                np.testing.assert_allclose(a[0], b[0], atol=1e-6)  # positions
                np.testing.assert_allclose(np.abs(a[1] @ b[1]), 1.0, atol=1e-6)  # same rotation
        obs, _, terminated, truncated, info = env.step(rng.uniform(-1, 1, 7).astype(np.float32))
    assert truncated and set(info[POSES_KEY]) == {"ee", *names}
    assert "poses" not in env.observation_space.spaces  # privileged: never an observation
    assert from_info.yaw_symmetry("cube_a") == 4
    env.close()


def test_info_pose_provider_names_the_wrapper_when_info_has_no_poses():
    provider = InfoPoseProvider(["cube_a"])
    with pytest.raises(MissingPoseError, match="PosesInInfo"):
        provider({}, {}, "cube_a")
    with pytest.raises(MissingPoseError, match="no object 'cube_z'"):
        provider({}, {POSES_KEY: {"ee": np.zeros(7)}}, "cube_z")


def _rewards(vec_env: str, steps: int) -> tuple[np.ndarray, np.ndarray]:
    stats = load_task_stats("stack")
    venv = make_venv(
        "stack",
        2,
        32,
        stats,
        ShapingConfig(seed=0),
        load_default_evaluator("stack"),
        load_shipped_dictionary("stack"),
        max_episode_steps=12,
        vec_env=vec_env,
    )
    try:
        venv.seed(0)
        venv.reset()
        rng = np.random.default_rng(0)
        rewards, curiosity = [], []
        for _ in range(steps):
            _, r, _, infos = venv.step(rng.uniform(-1, 1, (2, 7)).astype(np.float32))
            rewards.append(r.copy())
            curiosity.append([info["reward_curiosity"] for info in infos])
    finally:
        venv.close()
    return np.array(rewards), np.array(curiosity)


def test_subprocess_envs_shape_the_rewards_of_in_process_ones():
    """30 steps over two resets per env: every shaped reward and POE term identical."""
    dummy, dummy_cur = _rewards("dummy", 30)
    subproc, subproc_cur = _rewards("subproc", 30)
    np.testing.assert_array_equal(dummy, subproc)
    np.testing.assert_array_equal(dummy_cur, subproc_cur)
    assert np.abs(dummy_cur).sum() > 0  # POE paid something, so the poses were read


def test_make_venv_refuses_an_unknown_vec_env():
    with pytest.raises(ValueError, match="choose one of dummy, subproc"):
        make_venv("stack", 1, 32, load_task_stats("stack"), vec_env="ray")
