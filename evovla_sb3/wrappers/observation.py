"""Observation keys the shaping adds for the policy (DESIGN section 10), and their spaces.

``stage`` (the tracker's kappa, ``Discrete(K)``), ``instruction`` (the scorer's text embedding of
the task instruction), ``memory`` (``K x d`` context tokens) and ``memory_mask`` (``K`` valid
flags). A ``Dict`` observation gains the keys; any other observation becomes
``{"observation": obs, ...}``.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

__all__ = ["BASE_KEY", "add_keys", "extend_space", "instruction_space", "memory_spaces"]

BASE_KEY = "observation"  # where a non-Dict observation goes once keys are added


def extend_space(space: spaces.Space, extra: dict[str, spaces.Space]) -> spaces.Dict:
    """``space`` with ``extra`` keys added (a non-Dict space is nested under :data:`BASE_KEY`)."""
    base = dict(space.spaces) if isinstance(space, spaces.Dict) else {BASE_KEY: space}
    clash = sorted(set(base) & set(extra))
    if clash:
        raise ValueError(
            f"observation already has key(s) {clash}: the shaping wrappers would overwrite them; "
            "apply each shaping wrapper once, or rename the env's keys"
        )
    return spaces.Dict({**base, **extra})


def add_keys(obs, extra: dict[str, np.ndarray]) -> dict:
    """One observation (or a VecEnv batch) with ``extra`` keys added, like :func:`extend_space`."""
    base = dict(obs) if isinstance(obs, dict) else {BASE_KEY: obs}
    base.update(extra)
    return base


def instruction_space(dim: int) -> spaces.Box:
    return spaces.Box(-1.0, 1.0, shape=(int(dim),), dtype=np.float32)


def memory_spaces(top_k: int, dim: int) -> dict[str, spaces.Space]:
    # the stored items are LayerNorm-ed projections, written back by convex combinations: their
    # entries stay within a few units, but no bound is guaranteed, so the box is unbounded
    return {
        "memory": spaces.Box(-np.inf, np.inf, shape=(int(top_k), int(dim)), dtype=np.float32),
        "memory_mask": spaces.MultiBinary(int(top_k)),
    }
