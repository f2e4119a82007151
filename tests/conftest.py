"""Shared fixtures: offscreen rendering, task names, and a rollout helper."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # see evovla_sb3/__init__.py

import numpy as np  # noqa: E402
import pytest  # noqa: E402

import evovla_sb3  # noqa: E402,F401  (registers the envs)
from evovla_sb3.envs import TASKS, make_env  # noqa: E402
from evovla_sb3.envs.expert import ScriptedExpert  # noqa: E402

ALL_TASKS = list(TASKS)

#: an `evovla train` config small enough for tests (32 px, 2 demos, 64 PPO steps, 40-step episodes)
TINY_TRAIN = {
    "task": "stack",
    "total_steps": 64,
    "n_envs": 2,
    "image_size": 32,
    "demos": 2,
    "calibrate_epochs": 1,
    "near_miss_episodes": 0,
    "bc_epochs": 2,
    "dagger_rounds": 0,  # DAgger has its own tests (test_dagger.py, test_training.py)
    "critic_warmup_epochs": 1,
    "eval_episodes": 2,
    "bc_eval_episodes": 2,
    "eval_every": 32,
    "periodic_eval_episodes": 2,
    "checkpoint_every": 32,
    "max_episode_steps": 40,
    "features_dim": 32,
    "ppo": {"n_steps": 16, "batch_size": 16, "n_epochs": 1},
}


@pytest.fixture(scope="module")
def one_torch_thread():
    """Tiny models run faster on one torch thread, and are immune to a busy 2-core machine.

    Request it per module with ``pytestmark = pytest.mark.usefixtures("one_torch_thread")``.
    """
    from evovla_sb3.rewards.threads import intra_op_threads

    with intra_op_threads(1):
        yield


@pytest.fixture(params=ALL_TASKS)
def task(request) -> str:
    return request.param


def run_expert(env, seed: int):
    """Run the scripted expert for one episode; return (actions, infos, expert state trace)."""
    env.reset(seed=seed)
    expert = ScriptedExpert(env)
    actions, infos, states = [], [], []
    while True:
        action = expert.act()
        states.append(expert.state_name)
        _, _, terminated, truncated, info = env.step(action)
        actions.append(action)
        infos.append(info)
        if terminated or truncated:
            return np.array(actions), infos, states


@pytest.fixture
def make():
    """``make(task, **kw)`` that closes every env it made at teardown."""
    made = []

    def _make(task_name, **kwargs):
        env = make_env(task_name, **kwargs)
        made.append(env)
        return env

    yield _make
    for env in made:
        env.close()
