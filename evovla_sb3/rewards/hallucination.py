"""Hallucination Rate (HR), an evaluation-only metric (paper section 4, DESIGN section 5).

For the active stage ``k`` of each env at each step, with ``u_k(t)`` the evaluator score and
``c_k(t)`` the ground-truth completion of that stage (from the simulator's stage events)::

    HR = E[1{u_k(t) > theta and c_k(t) = 0}] / E[1{u_k(t) > theta}]

the expectation running over episodes, steps and active stages, i.e. the count of hallucinated
steps divided by the count of high-score steps. ``theta`` = 0.7; the comparison is strict. With
no step above theta HR is undefined: :meth:`HallucinationMeter.result` reports NaN with
``above == 0``, never 0. ``c_k`` is never used for training or model selection.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Any

import numpy as np

from evovla_sb3.errors import InvalidConfigError
from evovla_sb3.rewards.sar import ScoreShapeError

__all__ = ["HRResult", "HallucinationMeter"]


@dataclass(frozen=True)
class HRResult:
    """Accumulated Hallucination Rate.

    Attributes:
        hr: ``hallucinated / above`` in [0, 1], or NaN when ``above == 0`` (undefined).
        above: number of (env, step) samples whose active-stage score exceeded theta.
        hallucinated: samples above theta whose stage was not actually completed.
        steps: all (env, step) samples counted, above theta or not.
    """

    hr: float
    above: int
    hallucinated: int
    steps: int


class HallucinationMeter:
    """Accumulates the Hallucination Rate over batched steps and episodes.

    Example:
        >>> import numpy as np
        >>> meter = HallucinationMeter(theta=0.7)
        >>> meter.update(np.array([0.9, 0.8, 0.3]), np.array([True, False, False]))
        >>> meter.result()  # 2 above theta, 1 of them not completed
        HRResult(hr=0.5, above=2, hallucinated=1, steps=3)
    """

    def __init__(self, theta: float = 0.7) -> None:
        """Build a meter with the "high score" threshold ``theta`` in [0, 1)."""
        if isinstance(theta, bool) or not isinstance(theta, numbers.Real):
            raise InvalidConfigError(
                f"theta must be a real number in [0, 1), got {theta!r}; the paper uses 0.7"
            )
        theta = float(theta)
        if not (0.0 <= theta < 1.0) or not math.isfinite(theta):
            raise InvalidConfigError(
                f"theta must lie in [0, 1) (scores are in [0, 1], so theta >= 1 counts nothing), "
                f"got {theta!r}; the paper uses 0.7"
            )
        self.theta = theta
        self.reset()

    def reset(self) -> None:
        """Clear all accumulated counts."""
        self._above = 0
        self._hallucinated = 0
        self._steps = 0

    def update(
        self, u_active: np.ndarray, completed: np.ndarray, mask: np.ndarray | None = None
    ) -> None:
        """Count one batched step.

        Args:
            u_active: (n,) evaluator score of each env's active stage, in [0, 1].
            completed: (n,) bool, ground-truth completion ``c_k`` of that stage at this step.
            mask: optional (n,) bool, which envs to count (e.g. False for envs whose episode
                already ended); None counts all.
        """
        u = np.asarray(u_active, dtype=np.float64)
        if u.ndim != 1:
            raise ScoreShapeError(
                f"u_active must have shape (n_envs,), one active-stage score per env, got shape "
                f"{u.shape}; index the (n_envs, K) scores with each env's kappa"
            )
        if not np.all(np.isfinite(u)) or np.any(u < 0.0) or np.any(u > 1.0):
            raise ScoreShapeError("u_active must hold finite scores in [0, 1]")
        c = self._bool_array("completed", completed, u.shape[0])
        m = (
            np.ones(u.shape[0], dtype=bool)
            if mask is None
            else self._bool_array("mask", mask, u.shape[0])
        )
        high = (u > self.theta) & m
        self._above += int(np.count_nonzero(high))
        self._hallucinated += int(np.count_nonzero(high & ~c))
        self._steps += int(np.count_nonzero(m))

    @staticmethod
    def _bool_array(name: str, value: Any, n: int) -> np.ndarray:
        """Return ``value`` as a bool (n,) array; 0/1 integers are accepted, others rejected."""
        arr = np.asarray(value)
        if arr.shape != (n,):
            raise ScoreShapeError(
                f"{name} must have shape ({n},) to match u_active, got shape {arr.shape}"
            )
        if arr.dtype != np.bool_:
            if not np.issubdtype(arr.dtype, np.integer) or np.any((arr != 0) & (arr != 1)):
                raise ScoreShapeError(
                    f"{name} must be bool (or 0/1 integers), got dtype {arr.dtype}; "
                    f"pass the ground-truth completion flags as booleans"
                )
            arr = arr.astype(bool)
        return arr

    def result(self) -> HRResult:
        """The HR so far: NaN (with ``above == 0``) when no step scored above theta."""
        hr = self._hallucinated / self._above if self._above > 0 else math.nan
        return HRResult(
            hr=hr, above=self._above, hallucinated=self._hallucinated, steps=self._steps
        )
