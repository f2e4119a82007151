"""How a policy's action chunk becomes the executed action: first action, or temporal ensembling.

:class:`EvoVLAPolicy` predicts a chunk of C actions per step. PPO's Gaussian is over the first
one, so :class:`FirstAction` (execute row 0, receding horizon) is what PPO fine-tunes.
:class:`TemporalEnsemble` executes, at step t, a weighted mean of every prediction made for t
by the chunks of steps t - C + 1 .. t (ACT, Zhao et al. 2023): pauses and small hesitations
average out, at the price of reacting to a change with a lag. ACT weighs prediction i (0 the
oldest) by ``exp(-m i)``; ``m`` is ``decay`` here.

Both are callables ``executor(obs) -> actions (n_envs, action_dim)`` with :meth:`reset` at the
start of a batch and :meth:`episode_done` for envs whose episode ended (their history is
dropped). :func:`make_executor` builds one by name (``first``, ``ensemble``).

Example::

    executor = make_executor("ensemble", model)
    executor.reset(venv.num_envs)
    obs = venv.reset()
    obs, _, dones, _ = venv.step(executor(obs))
    executor.episode_done(dones)
"""

from __future__ import annotations

import numpy as np
import torch as th

from evovla_sb3.errors import EvoVLAError

__all__ = ["EXECUTORS", "ExecutorError", "FirstAction", "TemporalEnsemble", "make_executor"]


class ExecutorError(EvoVLAError, ValueError):
    """An executor name or setting that does not exist or cannot run with the policy."""


class FirstAction:
    """Execute the Gaussian's mean (or a sample), the chunk's first action: what PPO trains."""

    name = "first"

    def __init__(self, model, deterministic: bool = True):
        self.model, self.deterministic = model, deterministic

    def reset(self, n_envs: int) -> None:
        pass

    def episode_done(self, dones) -> None:
        pass

    def __call__(self, obs) -> np.ndarray:
        return self.model.predict(obs, deterministic=self.deterministic)[0]


class TemporalEnsemble:
    """Execute the weighted mean of all chunk predictions for the current step (ACT).

    Args:
        model: an SB3 model whose policy has ``predict_action_chunk`` (EvoVLAPolicy).
        decay: ``m`` of ACT's weights ``exp(-m i)``, i = 0 for the oldest prediction, >= 0
            (0: plain mean; ACT uses 0.01).
        horizon: how many of the chunk's actions take part, 1..C (None: all C).
    """

    name = "ensemble"

    def __init__(self, model, decay: float = 0.01, horizon: int | None = None):
        policy = model.policy
        if not hasattr(policy, "predict_action_chunk"):
            raise ExecutorError(
                f"{type(policy).__name__} predicts no action chunk: use executor 'first' or "
                "an EvoVLAPolicy"
            )
        if decay < 0:
            raise ExecutorError(f"decay={decay} must be >= 0")
        c = int(policy.chunk_size)
        horizon = c if horizon is None else int(horizon)
        if not 1 <= horizon <= c:
            raise ExecutorError(f"horizon={horizon} must be in [1, chunk_size={c}]")
        self.model, self.decay, self.horizon = model, float(decay), horizon
        low, high = model.action_space.low, model.action_space.high
        self._low, self._high = np.asarray(low), np.asarray(high)
        self._buf: np.ndarray | None = None  # (n, H, H, A): [env, age, offset]
        self._count: np.ndarray | None = None

    def reset(self, n_envs: int) -> None:
        a = int(np.prod(self.model.action_space.shape))
        self._buf = np.zeros((n_envs, self.horizon, self.horizon, a), np.float32)
        self._count = np.zeros(n_envs, int)

    def episode_done(self, dones) -> None:
        if self._count is not None:
            self._count[np.asarray(dones, bool)] = 0

    def __call__(self, obs) -> np.ndarray:
        if self._buf is None or self._buf.shape[0] != _batch_size(obs):
            self.reset(_batch_size(obs))
        policy = self.model.policy
        policy.set_training_mode(False)
        with th.no_grad():
            chunk = policy.predict_action_chunk(obs).cpu().numpy()[:, : self.horizon]
        h = self.horizon
        # age 0 is the newest chunk; shift the others one step older, dropping the oldest
        self._buf[:, 1:] = self._buf[:, :-1].copy()
        self._buf[:, 0] = chunk
        self._count = np.minimum(self._count + 1, h)
        out = np.empty((len(chunk), chunk.shape[-1]), np.float32)
        for i in range(len(chunk)):
            ages = np.arange(self._count[i])  # the chunk of age k predicted this step at k
            preds = self._buf[i, ages, ages]
            # ACT: weight exp(-m i) with i = 0 for the oldest prediction
            w = np.exp(-self.decay * np.arange(len(ages)))[::-1]
            out[i] = (preds * w[:, None]).sum(0) / w.sum()
        return np.clip(out, self._low, self._high)


def _batch_size(obs) -> int:
    value = next(iter(obs.values())) if isinstance(obs, dict) else obs
    return int(np.asarray(value).shape[0])


EXECUTORS = {"first": FirstAction, "ensemble": TemporalEnsemble}


def make_executor(name: str, model, **kwargs):
    """The executor ``name`` (:data:`EXECUTORS`) for ``model``."""
    if name not in EXECUTORS:
        raise ExecutorError(f"executor {name!r} is unknown; choose one of {', '.join(EXECUTORS)}")
    return EXECUTORS[name](model, **kwargs)
