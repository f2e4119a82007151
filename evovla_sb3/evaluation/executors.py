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

__all__ = [
    "EXECUTORS",
    "ChunkEnsemble",
    "ExecutorError",
    "FirstAction",
    "TemporalEnsemble",
    "chunk_size_of",
    "make_executor",
]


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


class ChunkEnsemble:
    """The temporal ensemble's state and weights: chunks in, one executed action per env out.

    The one place the ensemble is computed: :class:`TemporalEnsemble` (evaluation, DAgger)
    pushes the chunk's means; :class:`~evovla_sb3.wrappers.VecTemporalEnsemble` (PPO's
    rollouts) pushes a chunk whose row 0 is PPO's sampled first action.

    Args:
        n_envs: batch size, >= 1.
        chunk_size: C of the policy.
        action_dim: A.
        decay: ``m`` of ACT's weights ``exp(-m i)``, i = 0 for the oldest prediction, >= 0.
        horizon: how many of each chunk's actions take part, 1..C (None: all C).
    """

    def __init__(
        self,
        n_envs: int,
        chunk_size: int,
        action_dim: int,
        decay: float = 0.01,
        horizon: int | None = None,
    ):
        self.decay, self.horizon = float(decay), _checked_horizon(decay, horizon, chunk_size)
        h = self.horizon
        self._buf = np.zeros((n_envs, h, h, action_dim), np.float32)  # env, age, row
        self._count = np.zeros(n_envs, int)

    @property
    def n_envs(self) -> int:
        return len(self._buf)

    def episode_done(self, dones) -> None:
        """Forget the chunks of the envs whose episode ended."""
        self._count[np.asarray(dones, bool)] = 0

    def newest_weight(self) -> np.ndarray:
        """``(n_envs,)``: the weight of the newest chunk's row 0 in the next executed action
        (1 on an episode's first step, about 1/C once C chunks are in)."""
        count = np.minimum(self._count + 1, self.horizon)
        return np.array([self._weights(int(c))[-1] for c in count])

    def push(self, chunk: np.ndarray) -> np.ndarray:
        """Add this step's chunks ``(n, >= horizon, A)`` and return ``(n, A)``: per env, the
        weighted mean of every stored prediction for this step."""
        h = self.horizon
        # age 0 is the newest chunk; shift the others one step older, dropping the oldest
        self._buf[:, 1:] = self._buf[:, :-1].copy()
        self._buf[:, 0] = chunk[:, :h]
        self._count = np.minimum(self._count + 1, h)
        out = np.empty((len(chunk), chunk.shape[-1]), np.float32)
        for i in range(len(chunk)):
            ages = np.arange(self._count[i])  # the chunk of age k predicted this step at row k
            w = self._weights(len(ages))[::-1]  # index 0: the newest chunk
            out[i] = (self._buf[i, ages, ages] * w[:, None]).sum(0)
        return out

    def _weights(self, n: int) -> np.ndarray:
        """Normalized ACT weights ``exp(-m i)`` of ``n`` predictions, oldest first."""
        w = np.exp(-self.decay * np.arange(n))
        return w / w.sum()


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
        self.chunk_size = chunk_size_of(model.policy)
        _checked_horizon(decay, horizon, self.chunk_size)
        self.model, self.decay, self.horizon = model, float(decay), horizon
        low, high = model.action_space.low, model.action_space.high
        self._low, self._high = np.asarray(low), np.asarray(high)
        self._ensemble: ChunkEnsemble | None = None

    def reset(self, n_envs: int) -> None:
        a = int(np.prod(self.model.action_space.shape))
        self._ensemble = ChunkEnsemble(n_envs, self.chunk_size, a, self.decay, self.horizon)

    def episode_done(self, dones) -> None:
        if self._ensemble is not None:
            self._ensemble.episode_done(dones)

    def __call__(self, obs) -> np.ndarray:
        if self._ensemble is None or self._ensemble.n_envs != _batch_size(obs):
            self.reset(_batch_size(obs))
        policy = self.model.policy
        policy.set_training_mode(False)
        with th.no_grad():
            chunk = policy.predict_action_chunk(obs).cpu().numpy()
        return np.clip(self._ensemble.push(chunk), self._low, self._high)


def _checked_horizon(decay: float, horizon: int | None, chunk_size: int) -> int:
    """The ensemble's horizon (None: ``chunk_size``); ExecutorError for a bad decay/horizon."""
    if decay < 0:
        raise ExecutorError(f"decay={decay} must be >= 0")
    horizon = chunk_size if horizon is None else int(horizon)
    if not 1 <= horizon <= chunk_size:
        raise ExecutorError(f"horizon={horizon} must be in [1, chunk_size={chunk_size}]")
    return horizon


def chunk_size_of(policy) -> int:
    """The policy's chunk size C; :class:`ExecutorError` if it predicts no chunk."""
    if not hasattr(policy, "predict_action_chunk"):
        raise ExecutorError(
            f"{type(policy).__name__} predicts no action chunk: use executor 'first' or "
            "an EvoVLAPolicy"
        )
    return int(policy.chunk_size)


def _batch_size(obs) -> int:
    value = next(iter(obs.values())) if isinstance(obs, dict) else obs
    return int(np.asarray(value).shape[0])


EXECUTORS = {"first": FirstAction, "ensemble": TemporalEnsemble}


def make_executor(name: str, model, **kwargs):
    """The executor ``name`` (:data:`EXECUTORS`) for ``model``."""
    if name not in EXECUTORS:
        raise ExecutorError(f"executor {name!r} is unknown; choose one of {', '.join(EXECUTORS)}")
    return EXECUTORS[name](model, **kwargs)
