"""Reference policies for evaluation: the scripted expert, uniform random actions, and idle.

Each policy has ``reset(env, seed)`` (called after ``env.reset``) and ``act(obs) -> action``.
Trained policies join this registry in a later release through the same two methods.
"""

from __future__ import annotations

import numpy as np

from evovla_sb3.envs.expert import ScriptedExpert
from evovla_sb3.errors import EvoVLAError


class ExpertPolicy:
    """The task's scripted expert (reads the simulator, acts through the 7-D action)."""

    def reset(self, env, seed: int) -> None:
        self._expert = ScriptedExpert(env)

    def act(self, obs) -> np.ndarray:
        return self._expert.act()


class RandomPolicy:
    """Uniform random actions in [-1, 1]^7, drawn from a generator seeded per episode."""

    def reset(self, env, seed: int) -> None:
        self._rng = np.random.default_rng(seed)
        self._dim = env.action_space.shape[0]

    def act(self, obs) -> np.ndarray:
        return self._rng.uniform(-1.0, 1.0, self._dim)


class IdlePolicy:
    """Holds still with the gripper open: zero twist, gripper command +1."""

    def reset(self, env, seed: int) -> None:
        self._action = np.zeros(env.action_space.shape[0])
        self._action[-1] = 1.0

    def act(self, obs) -> np.ndarray:
        return self._action


POLICIES = {"expert": ExpertPolicy, "random": RandomPolicy, "idle": IdlePolicy}


def make_policy(name: str):
    """Instantiate a reference policy by name (``expert``, ``random``, ``idle``)."""
    try:
        return POLICIES[name]()
    except KeyError:
        raise EvoVLAError(
            f"unknown policy {name!r}; valid policies are: {', '.join(POLICIES)}."
        ) from None
