"""Stage-Aligned Reward (SAR): contrastive stage scores, temporal smoothing and stage gating.

Everything here is pure numpy (float64), batched over ``n`` environments, and has no knowledge of
scorers or wrappers: a wrapper computes the similarity triplets, calls :func:`stage_scores`, and
feeds the scores to one :class:`StageTracker` per vector env.

Equations (paper section 3, DESIGN section 5), for env ``i``, stage ``k`` and step ``t``::

    u_k(t)      = sigmoid((s+_k(t) - max(s-_k(t), s_h_k(t))) / tau)          # tau DIVIDES
    u_bar_k(t)  = (1 - alpha) * u_bar_k(t-1) + alpha * u_k(t),  u_bar_k(0) = 0
    r_stage(t)  = u_bar_kappa(t) - u_bar_kappa(t-1),  kappa = kappa_t (the stage active at t)

The paper writes ``sigmoid(tau * margin)``; with tau = 0.05 and cosine margins of a few hundredths
that pins ``u`` at 0.5 +- 0.003 (the official code's bug, DESIGN section 11), so tau is a
temperature and divides. ``use_hard_negatives=False`` is the paper's ablation: only ``s-``
competes with ``s+``. ``smoothing=False`` is the no-temporal-smoothing ablation: ``u_bar = u``.

Stage gating (window ``m = 8``). The paper advances when the window *average* of r_stage exceeds
0.15, which can never fire: with alpha = 0.05 and u in [0, 1], one r_stage is at most 0.05.
Following DESIGN section 5, the gate uses the window *sum*, which telescopes::

    G_i(t) = sum_{j=t-m+1..t} r_stage(j) = u_bar_kappa(t) - u_bar_kappa(t-m)

with ``u_bar_kappa(t - m)`` read from the history of stage kappa's *own* EMA (every stage's EMA is
updated at every step, active or not; before step ``m`` of an episode it is the initial 0). Env
``i`` advances (``kappa += 1``) at step ``t`` when all of these hold:

1. the episode has run at least ``m`` scored steps (a full window: a partial one would let a
   single jump at the start pass a stage);
2. the current stage has been active for at least ``min_dwell`` steps (default 1: at most one
   advance per step);
3. ``G_i(t) > gate_threshold`` (sustained rise of the stage's smoothed score, 0.15 by default);
4. ``u_kappa(t) > theta`` (the raw score is high *now*, 0.7 by default, the HR threshold), so
   progress that has stalled below the "completed" level does not pass a stage.

Lookahead (``lookahead``, default 1): conditions 3 and 4 are also checked for the next
``lookahead`` stages, each on its own EMA history; when they hold for stage ``kappa + j``, and
every stage it skips has *risen* (met condition 3 at some step since ``kappa`` became active),
the tracker moves past it (``kappa += j + 1``): the stages are sequential, so the completion of
a later stage implies the earlier ones. This is the case of a stage whose score rose but peaked
below ``theta`` while its window sum was high: the strict gate then stalls for the rest of the
episode (on Stack, 3 of 12 held-out expert episodes stopped at stage 0 or 2 with an earlier
evaluator; those 3 reached the last stage with lookahead 1). Requiring the skipped stage's rise
keeps random motion, whose raw scores spike without a sustained rise, from skipping stages.
``r_stage`` and the window sum stay those of the stage active when the step was scored.

Why the stage's own history and not a window restarted at the advance: a stage's score is high
from its completion until the next stage completes (what its text describes is left behind
then). A window restarted at each advance makes every stage wait ``m`` steps, so on stages
shorter than ``m`` the tracker falls behind, and once it is a whole stage behind, the stage it
waits on is no longer visible and it stalls for good. With the stage's own history the tracker
passes a stage ~4 steps (alpha = 0.05) after its score rises, and catches up when it has lagged.

Consequences worth knowing (asserted in the tests): a constant high score from the start looks
like progress while the EMA warms up from 0: with alpha = 0.05 and u = 0.9 for every stage, the
strict gate (``lookahead=0``) passes one stage per step from step 8 (window sum 0.303) to step 21
(0.156) and then never again (the sum falls as 0.303 * 0.95^(t-8)); with the default lookahead
two stages per step, through step 17. A scorer that rates every stage high is degenerate
(its Hallucination Rate shows it); real evaluators rate one stage at a time. Scores oscillating
0.95 / 0.05 from the start also pass stages during the warm-up, but once the EMA has settled an
oscillating score never advances, and neither does a constant low one. The warm-up is kept on
purpose: a stage already satisfied at reset must still be passable.

The last stage: ``kappa`` is capped at ``K - 1`` (the paper's ``min(kappa + 1, K)`` would leave
no active stage to score). The gate still runs there: when it fires, ``finished`` is set for the
env (reported once as ``advanced``), so the last stage's completion is visible to evaluation,
while ``kappa`` and ``r_stage`` keep following stage ``K - 1``. Task success comes from the
extrinsic reward, not from passing the last stage.
"""

from __future__ import annotations

import math
import numbers
from typing import Annotated, Any

import numpy as np
from pydantic import Field, model_validator

from evovla_sb3.errors import EvoVLAError, InvalidConfigError
from evovla_sb3.settings import Settings

__all__ = [
    "SARConfig",
    "ScoreShapeError",
    "StageCountMismatchError",
    "StageTracker",
    "sigmoid",
    "stage_scores",
]


class ScoreShapeError(EvoVLAError, ValueError):
    """An array of scores or similarities with the wrong shape, dtype or non-finite values."""


class StageCountMismatchError(EvoVLAError, ValueError):
    """Scores for a number of stages other than the one the tracker was built with."""


def _positive_finite(name: str, value: Any, fix: str) -> float:
    """Return ``value`` as a float, or raise InvalidConfigError unless it is finite and > 0."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InvalidConfigError(f"{name} must be a real number > 0, got {value!r}; {fix}")
    value = float(value)
    if not math.isfinite(value) or value <= 0.0:
        raise InvalidConfigError(f"{name} must be finite and > 0, got {value!r}; {fix}")
    return value


def sigmoid(x: np.ndarray) -> np.ndarray:
    """Numerically stable logistic function, float64."""
    x = np.asarray(x, dtype=np.float64)
    return np.exp(-np.logaddexp(0.0, -x))


def stage_scores(
    similarity: np.ndarray, tau: float = 0.05, use_hard_negatives: bool = True
) -> np.ndarray:
    """Stage scores ``u`` of shape (n, K) from cosine similarities of shape (n, K, 3).

    ``similarity[..., 0]`` is ``s+`` (positive text), ``[..., 1]`` is ``s-`` (negative) and
    ``[..., 2]`` is ``s_h`` (hard negative). ``u = sigmoid((s+ - max(s-, s_h)) / tau)``; with
    ``use_hard_negatives=False`` the margin is ``s+ - s-`` (the paper's ablation).

    >>> float(stage_scores(np.array([[[0.30, 0.20, 0.25]]]))[0, 0])  # sigmoid(0.05 / 0.05)
    0.7310585786300049
    """
    tau = _positive_finite("tau", tau, "use a temperature such as 0.05 (it divides the margin)")
    sim = np.asarray(similarity, dtype=np.float64)
    if sim.ndim != 3 or sim.shape[2] != 3:
        raise ScoreShapeError(
            f"similarity must have shape (n_envs, num_stages, 3) holding [positive, negative, "
            f"hard_negative] cosine similarities, got shape {sim.shape}; stack the three "
            f"similarities of each stage on the last axis"
        )
    if not np.all(np.isfinite(sim)):
        raise ScoreShapeError(
            "similarity holds NaN or infinite values; check the image and text embeddings "
            "(a zero-norm embedding gives NaN cosine similarities)"
        )
    pos, neg, hard = sim[..., 0], sim[..., 1], sim[..., 2]
    rival = np.maximum(neg, hard) if use_hard_negatives else neg
    return sigmoid((pos - rival) / tau)


class SARConfig(Settings):
    """Hyperparameters of SAR smoothing and gating (paper Table 7, DESIGN sections 5 and 8).

    Attributes:
        tau: temperature of the contrastive score, > 0; the margin is divided by it. Default 0.05.
        alpha: EMA rate of the temporal smoothing, in (0, 1]; 1 keeps only the newest score.
            Default 0.05.
        window: gating window ``m`` in steps, an int >= 1; the gate compares the smoothed score
            of the active stage with its value ``window`` steps earlier. Default 8.
        min_dwell: steps a stage must have been active before the gate may pass it, an int in
            [1, window]. Default 1 (one advance per step at most).
        gate_threshold: the window sum of r_stage (= ``u_bar(t) - u_bar(t - window)``) must
            exceed this to advance, in [0, 1). Default 0.15.
        theta: the active stage's raw score must exceed this at the advance step, in [0, 1);
            the same "high score" threshold as the Hallucination Rate. Default 0.7.
        lookahead: how many stages past the active one the gate also checks, an int >= 0. When
            the gate fires for stage ``kappa + j`` (``j <= lookahead``) and every stage it skips
            has risen (window sum above ``gate_threshold`` since ``kappa`` became active), the
            tracker moves past it (stages are sequential: completing one implies the ones before
            it). Default 1, so a stage whose score rose but peaked below ``theta`` does not stall
            the tracker for good; 0 is the strict one-stage gate.
        smoothing: True applies the EMA; False is the no-smoothing ablation (``u_bar = u``).
            Default True.
        use_hard_negatives: True uses ``max(s-, s_h)`` as the rival similarity; False is the
            no-hard-negatives ablation (``s-`` only). Used by :meth:`scores`. Default True.
    """

    tau: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 0.05
    # smoothing=False, not alpha=0, disables the smoothing
    alpha: Annotated[float, Field(gt=0, le=1)] = 0.05
    window: Annotated[int, Field(ge=1)] = 8
    min_dwell: Annotated[int, Field(ge=1)] = 1
    gate_threshold: Annotated[float, Field(ge=0, lt=1)] = 0.15
    theta: Annotated[float, Field(ge=0, lt=1)] = 0.7
    lookahead: Annotated[int, Field(ge=0)] = 1
    smoothing: bool = True
    use_hard_negatives: bool = True

    @model_validator(mode="after")
    def _dwell_within_window(self) -> SARConfig:
        if self.min_dwell > self.window:
            raise ValueError(
                f"min_dwell = {self.min_dwell} is out of range: must be in [1, window = "
                f"{self.window}] (the default 1 allows one advance per step)"
            )
        return self

    def scores(self, similarity: np.ndarray) -> np.ndarray:
        """:func:`stage_scores` with this config's ``tau`` and ``use_hard_negatives``."""
        return stage_scores(similarity, tau=self.tau, use_hard_negatives=self.use_hard_negatives)


class StageTracker:
    """Batched SAR state: active stage, smoothed scores, gating window and r_stage.

    State per env ``i``: ``kappa[i]`` (first stage not yet passed, starts at 0), ``u_bar[i]``
    (EMA of all K stage scores, starts at 0), the last ``window + 1`` values of ``u_bar[i]`` (so
    the window sum of r_stage is an exact difference), the steps scored since the reset and the
    steps spent in the current stage.

    Example:
        >>> import numpy as np
        >>> tracker = StageTracker(n_envs=2, num_stages=3)
        >>> u = np.array([[0.9, 0.1, 0.1], [0.2, 0.1, 0.1]])
        >>> for _ in range(8):
        ...     out = tracker.step(u)
        >>> out["kappa"].tolist(), out["advanced"].tolist()  # env 0 passed stage 0 at step 8
        ([1, 0], [True, False])
        >>> round(float(out["r_stage"][0]), 6)  # u_bar_0(8) - u_bar_0(7) = 0.05*0.9*0.95**7
        0.031425
        >>> tracker.reset(np.array([True, False]))
        >>> tracker.kappa.tolist()
        [0, 0]
    """

    def __init__(self, n_envs: int, num_stages: int, config: SARConfig | None = None) -> None:
        """Build a tracker for ``n_envs`` environments and a dictionary of ``num_stages``."""
        for name, value in (("n_envs", n_envs), ("num_stages", num_stages)):
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
                raise InvalidConfigError(f"{name} must be an int >= 1, got {value!r}")
        if config is not None and not isinstance(config, SARConfig):
            raise InvalidConfigError(
                f"config must be a SARConfig or None, got {type(config).__name__}; "
                f"build one with SARConfig(...)"
            )
        self.n_envs = int(n_envs)
        self.num_stages = int(num_stages)
        self.config = config if config is not None else SARConfig()
        m = self.config.window
        self.kappa = np.zeros(self.n_envs, dtype=np.int64)
        self.u_bar = np.zeros((self.n_envs, self.num_stages), dtype=np.float64)
        # hist[:, -1 - j] is u_bar(t - j) of every stage, j = 0..window (0 before the reset).
        self.hist = np.zeros((self.n_envs, m + 1, self.num_stages), dtype=np.float64)
        # Steps scored since the reset, capped at window (a full window when == window).
        self.count = np.zeros(self.n_envs, dtype=np.int64)
        # Steps scored in the current stage, capped at window.
        self.dwell = np.zeros(self.n_envs, dtype=np.int64)
        # True once the gate has passed the last stage (kappa stays at K - 1).
        self.finished = np.zeros(self.n_envs, dtype=bool)
        # Per stage: its window sum exceeded the gate threshold since kappa became active.
        self.rose = np.zeros((self.n_envs, self.num_stages), dtype=bool)

    # ------------------------------------------------------------------ validation helpers
    def _check_scores(self, u: Any) -> np.ndarray:
        """Return ``u`` as float64 (n_envs, num_stages), or raise a typed error."""
        arr = np.asarray(u, dtype=np.float64)
        if arr.ndim != 2:
            raise ScoreShapeError(
                f"u must have shape (n_envs, num_stages) = ({self.n_envs}, {self.num_stages}), "
                f"got shape {arr.shape}; pass one row of stage scores per env"
            )
        if arr.shape[1] != self.num_stages:
            raise StageCountMismatchError(
                f"u holds scores for {arr.shape[1]} stages but this tracker was built for "
                f"{self.num_stages}; score with the stage dictionary the tracker was built with "
                f"(or build a new StageTracker with num_stages={arr.shape[1]})"
            )
        if arr.shape[0] != self.n_envs:
            raise ScoreShapeError(
                f"u holds {arr.shape[0]} env rows but this tracker was built for "
                f"n_envs={self.n_envs}; pass one row per env of the vector env"
            )
        if not np.all(np.isfinite(arr)) or np.any(arr < 0.0) or np.any(arr > 1.0):
            raise ScoreShapeError(
                "u must hold finite stage scores in [0, 1]; compute them with stage_scores()"
            )
        return arr

    def _check_mask(self, mask: Any) -> np.ndarray:
        """Return ``mask`` as a bool (n_envs,) array (None means every env)."""
        if mask is None:
            return np.ones(self.n_envs, dtype=bool)
        arr = np.asarray(mask)
        if arr.shape != (self.n_envs,) or arr.dtype != np.bool_:
            raise ScoreShapeError(
                f"mask must be a bool array of shape ({self.n_envs},), got dtype {arr.dtype} and "
                f"shape {arr.shape}; pass e.g. the vector env's `dones`"
            )
        return arr

    # ------------------------------------------------------------------ core API
    def step(self, u: np.ndarray) -> dict[str, np.ndarray]:
        """Update with scores ``u`` (n_envs, K); return r_stage, u_kappa, kappa and advanced.

        Returned arrays, all of shape (n_envs,):
            ``r_stage``: ``u_bar_kappa(t) - u_bar_kappa(t-1)`` for the stage active at t.
            ``window_sum``: that stage's window sum of r_stage, ``u_bar(t) - u_bar(t - window)``.
            ``u_kappa``: the raw score of that stage, ``u[i, kappa_scored[i]]`` (for HR).
            ``kappa_scored``: the stage active at t, before any advance.
            ``kappa``: the active stage after this step (the ``stage`` observation).
            ``advanced``: True where the gate fired at this step (then kappa = kappa_scored + 1,
            or, on the last stage, ``finished`` became True).
        """
        u = self._check_scores(u)
        cfg = self.config
        rows = np.arange(self.n_envs)
        k = self.kappa.copy()

        prev = self.u_bar[rows, k]
        if cfg.smoothing:
            self.u_bar = (1.0 - cfg.alpha) * self.u_bar + cfg.alpha * u
        else:
            self.u_bar = u.copy()
        cur = self.u_bar[rows, k]
        r_stage = cur - prev
        u_kappa = u[rows, k]

        self.hist[:, :-1] = self.hist[:, 1:]
        self.hist[:, -1] = self.u_bar
        self.count = np.minimum(self.count + 1, cfg.window)
        self.dwell = np.minimum(self.dwell + 1, cfg.window)

        window_sum = cur - self.hist[rows, 0, k]
        # the gate for the active stage and the next `lookahead` ones (capped at the last)
        ahead = np.minimum(k[:, None] + np.arange(cfg.lookahead + 1), self.num_stages - 1)
        rising = (self.u_bar - self.hist[:, 0]) > cfg.gate_threshold  # condition 3, every stage
        self.rose |= rising
        fires = rising[rows[:, None], ahead] & (u[rows[:, None], ahead] > cfg.theta)
        # a later stage may only fire if every stage it skips rose since kappa became active
        skipped_rose = np.cumprod(self.rose[rows[:, None], ahead], axis=1).astype(bool)
        fires[:, 1:] &= skipped_rose[:, :-1]
        ready = (self.count >= cfg.window) & (self.dwell >= cfg.min_dwell) & ~self.finished
        advanced = ready & fires.any(axis=1)
        # past the furthest stage that fired
        passed = ahead[rows, cfg.lookahead - np.argmax(fires[:, ::-1], axis=1)]
        last = advanced & (passed == self.num_stages - 1)
        self.finished |= last
        moved = advanced & ~last
        if np.any(moved):
            self.kappa[moved] = passed[moved] + 1
            self.dwell[moved] = 0
            self.rose[moved] = False
        if np.any(last):  # the last stage's completion: kappa stays on it
            self.kappa[last] = self.num_stages - 1
            self.dwell[last] = 0

        return {
            "r_stage": r_stage,
            "window_sum": window_sum,
            "u_kappa": u_kappa,
            "kappa_scored": k,
            "kappa": self.kappa.copy(),
            "advanced": advanced,
        }

    def reset(self, mask: np.ndarray | None = None) -> None:
        """Reset kappa, EMA and window of the envs where ``mask`` is True (None: all envs)."""
        mask = self._check_mask(mask)
        self.kappa[mask] = 0
        self.u_bar[mask] = 0.0
        self.hist[mask] = 0.0
        self.count[mask] = 0
        self.dwell[mask] = 0
        self.finished[mask] = False
        self.rose[mask] = False

    def window_sum(self) -> np.ndarray:
        """Current window sum of r_stage per env, ``u_bar_kappa(t) - u_bar_kappa(t - window)``."""
        rows = np.arange(self.n_envs)
        return self.u_bar[rows, self.kappa] - self.hist[rows, 0, self.kappa]

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, np.ndarray]:
        """Copies of the state as numpy arrays (for checkpoint bundles)."""
        return {
            "kappa": self.kappa.copy(),
            "u_bar": self.u_bar.copy(),
            "hist": self.hist.copy(),
            "count": self.count.copy(),
            "dwell": self.dwell.copy(),
            "finished": self.finished.copy(),
            "rose": self.rose.copy(),
        }

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Restore a :meth:`state_dict`; raise a typed error if it does not fit this tracker."""
        expected = {
            "kappa": (self.n_envs,),
            "u_bar": (self.n_envs, self.num_stages),
            "hist": (self.n_envs, self.config.window + 1, self.num_stages),
            "count": (self.n_envs,),
            "dwell": (self.n_envs,),
        }
        missing = sorted(set(expected) - set(state))
        if missing:
            raise ScoreShapeError(
                f"tracker state lacks {missing}; pass a dict made by StageTracker.state_dict()"
            )
        arrays = {name: np.asarray(state[name]) for name in expected}
        if arrays["u_bar"].ndim == 2 and arrays["u_bar"].shape[1] != self.num_stages:
            raise StageCountMismatchError(
                f"tracker state holds {arrays['u_bar'].shape[1]} stages but this tracker was "
                f"built for {self.num_stages}; rebuild it with the checkpoint's stage dictionary"
            )
        for name, shape in expected.items():
            if arrays[name].shape != shape:
                raise ScoreShapeError(
                    f"tracker state '{name}' has shape {arrays[name].shape}, expected {shape} "
                    f"(n_envs={self.n_envs}, num_stages={self.num_stages}, "
                    f"window={self.config.window}); rebuild the tracker with the checkpoint's "
                    f"n_envs, dictionary and SARConfig"
                )
        kappa = arrays["kappa"].astype(np.int64)
        count = arrays["count"].astype(np.int64)
        if np.any(kappa < 0) or np.any(kappa >= self.num_stages):
            raise ScoreShapeError(
                f"tracker state 'kappa' must lie in [0, {self.num_stages - 1}], got "
                f"{kappa.tolist()}; the checkpoint does not match this dictionary"
            )
        if np.any(count < 0) or np.any(count > self.config.window):
            raise ScoreShapeError(
                f"tracker state 'count' must lie in [0, {self.config.window}], got "
                f"{count.tolist()}; the checkpoint does not match this SARConfig.window"
            )
        self.kappa = kappa.copy()
        self.u_bar = arrays["u_bar"].astype(np.float64).copy()
        self.hist = arrays["hist"].astype(np.float64).copy()
        self.count = count.copy()
        self.dwell = np.clip(arrays["dwell"].astype(np.int64), 0, self.config.window)
        finished = np.asarray(state.get("finished", np.zeros(self.n_envs, dtype=bool)))
        if finished.shape != (self.n_envs,):
            raise ScoreShapeError(
                f"tracker state 'finished' has shape {finished.shape}, expected ({self.n_envs},)"
            )
        self.finished = finished.astype(bool).copy()
        rose = np.asarray(state.get("rose", np.zeros((self.n_envs, self.num_stages), dtype=bool)))
        if rose.shape != (self.n_envs, self.num_stages):
            raise ScoreShapeError(
                f"tracker state 'rose' has shape {rose.shape}, expected "
                f"({self.n_envs}, {self.num_stages})"
            )
        self.rose = rose.astype(bool).copy()
