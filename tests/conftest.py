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
