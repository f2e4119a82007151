"""The combined EvoVLA reward for a batch of envs: configuration, combination, orchestration.

Paper eq. 1 (DESIGN section 5)::

    reward_intrinsic = r_stage + r_cur + r_prog            # unweighted, what V_i learns
    reward           = r_e + rho * reward_intrinsic        # for single-critic baselines

plus, with ``ShapingConfig.exploration_budget`` set, ``r_budget`` <= 0 in the intrinsic sum: what
``r_cur + r_prog`` paid beyond the budget of the active stage (:mod:`~evovla_sb3.rewards.budget`).

:class:`ShapingConfig` gathers every term's config and the paper's ablation switches;
:class:`EvoVLAShaping` runs the three terms of :mod:`evovla_sb3.rewards.terms` for ``n`` envs in
the one order both the VecEnv wrapper and the gymnasium wrapper stack follow:

1. SAR scores the frames the step produced (one scorer call for the batch) -> ``r_stage``,
   the new ``kappa``, the window sums and the image embeddings;
2. POE scores the transition ``z_t -> z_{t+1}`` of each env's *previously* active stage's
   target -> ``r_cur``, ``r_base``; then records ``z`` for the (possibly new) active target;
3. LHM steps on the embeddings with ``r_base`` -> ``r_prog`` and the context tokens, then
   trains on step 1's window sums;
4. the exploration budget charges ``r_cur + r_prog`` to the stage -> ``r_budget``;
5. :func:`combine`.

The gradient steps (the memory's every ``bptt_steps`` steps, the world models' every
``update_every`` steps) run in worker threads during the caller's next env step; the next step
waits for them first, so the numbers equal a serial run. The reward models run their ops on one
torch thread each (``ShapingConfig.torch_threads``, :mod:`~evovla_sb3.rewards.threads`).

Ablations (paper Table 3): ``no_hard_negatives`` (SAR rival is ``s-`` only; train the evaluator
with ``evovla calibrate --no-hard-negatives`` for the full ablation), ``no_smoothing`` (no EMA),
``no_memory`` (no LHM: ``r_prog = 0``, no context tokens), ``no_poe`` (no world models:
``r_cur = r_base = 0``, so ``r_prog = 0`` too).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Sequence
from typing import Annotated

import numpy as np
from pydantic import AfterValidator, Field

from evovla_sb3.errors import InvalidConfigError
from evovla_sb3.rewards.budget import DEFAULT_BUDGET, ExplorationBudget, check_budget
from evovla_sb3.rewards.memory import MemoryConfig
from evovla_sb3.rewards.poe import POEConfig
from evovla_sb3.rewards.sar import SARConfig
from evovla_sb3.rewards.terms import CuriosityTerm, ProgressTerm, StageTerm, relative_pose_batch
from evovla_sb3.rewards.threads import REWARD_THREADS, check_threads
from evovla_sb3.settings import Settings

__all__ = [
    "ABLATIONS",
    "INTRINSIC_TERMS",
    "TERM_KEYS",
    "EvoVLAShaping",
    "ShapingConfig",
    "check_rho",
    "combine",
]

# info keys written by the shaping (DESIGN section 10), in the order they are reported
TERM_KEYS = (
    "reward_extrinsic",
    "reward_stage",
    "reward_curiosity",
    "reward_progress_base",
    "reward_progress",
    "reward_budget",
    "reward_intrinsic",
)
#: the terms whose sum is ``reward_intrinsic`` (``reward_progress_base`` is r_prog's input)
INTRINSIC_TERMS = ("reward_stage", "reward_curiosity", "reward_progress", "reward_budget")
ABLATIONS = ("no_hard_negatives", "no_smoothing", "no_memory", "no_poe")

# A pose reader: env index and target object -> ((ee_pos, ee_quat), (obj_pos, obj_quat), yaw
# symmetry), or None when the provider cannot see that env's state (no POE for it this step).
PoseReader = Callable[[int, "str | None"], "tuple | None"]


def check_rho(rho) -> float:
    """``rho`` as a float, or :class:`InvalidConfigError` unless it is finite and >= 0."""
    if isinstance(rho, bool) or not isinstance(rho, numbers.Real) or not 0 <= rho < math.inf:
        raise InvalidConfigError(f"rho={rho!r}: must be a finite number >= 0 (paper 0.6)")
    return float(rho)


def combine(r_e, r_stage, r_cur, r_prog, rho: float, r_budget=0.0) -> tuple[np.ndarray, np.ndarray]:
    """``(r_e + rho * intrinsic, intrinsic)``, ``intrinsic = r_stage + r_cur + r_prog + r_budget``.

    >>> shaped, intrinsic = combine(1.0, 0.05, 0.1, 0.02, rho=0.6)
    >>> round(float(intrinsic), 6), round(float(shaped), 6)  # 0.17; 1 + 0.6 * 0.17
    (0.17, 1.102)
    """
    intrinsic = (
        np.asarray(r_stage, np.float64)
        + np.asarray(r_cur)
        + np.asarray(r_prog)
        + np.asarray(r_budget)
    )
    return np.asarray(r_e, np.float64) + rho * intrinsic, intrinsic


class ShapingConfig(Settings):
    """Everything that configures the EvoVLA reward; validated on construction.

    Attributes:
        rho: weight of the intrinsic reward in ``r_e + rho * intrinsic``, finite >= 0
            (paper: 0.6). ``rho`` is applied once: DualValuePPO applies it in the advantage.
        sar: :class:`SARConfig` (tau, alpha, gating window/threshold, theta, smoothing, hard
            negatives).
        poe: :class:`POEConfig`, or None for the no-POE ablation.
        memory: :class:`MemoryConfig`, or None for the no-memory ablation. Its ``input_dim`` is
            set to the scorer's embedding size when the shaping is built.
        seed: seeds the world models and the memory, int >= 0.
        device: torch device of the world models and memory (the scorer has its own).
        torch_threads: torch intra-op threads of the reward models (scorer call, world models,
            memory), int >= 1, or None to keep torch's setting; default 1
            (:mod:`~evovla_sb3.rewards.threads`: their ops are too small to share).
        exploration_budget: most ``r_cur + r_prog`` paid per stage of an episode, finite >= 0,
            or None (the paper's reward: no cap, under which random motion out-earns the
            expert); default :data:`~evovla_sb3.rewards.budget.DEFAULT_BUDGET` (0.5, our
            reading; :mod:`~evovla_sb3.rewards.budget`).
    """

    rho: Annotated[float, AfterValidator(check_rho)] = 0.6
    sar: SARConfig = Field(default_factory=SARConfig)
    poe: POEConfig | None = Field(default_factory=POEConfig)
    memory: MemoryConfig | None = Field(default_factory=MemoryConfig)
    seed: int = 0
    device: str = "cpu"
    torch_threads: Annotated[int | None, AfterValidator(check_threads)] = REWARD_THREADS
    exploration_budget: Annotated[float | None, AfterValidator(check_budget)] = DEFAULT_BUDGET

    @classmethod
    def ablation(cls, *names: str, **overrides) -> ShapingConfig:
        """The default config with the named ablations applied (see :data:`ABLATIONS`).

        >>> ShapingConfig.ablation("no_memory", "no_smoothing").memory is None
        True
        """
        unknown = [n for n in names if n not in ABLATIONS]
        if unknown:
            raise InvalidConfigError(
                f"unknown ablation(s) {unknown}; choose from {', '.join(ABLATIONS)}"
            )
        cfg = cls(**overrides)
        sar = cfg.sar
        if "no_hard_negatives" in names:
            sar = sar.replace(use_hard_negatives=False)
        if "no_smoothing" in names:
            sar = sar.replace(smoothing=False)
        cfg.sar = sar
        if "no_memory" in names:
            cfg.memory = None
        if "no_poe" in names:
            cfg.poe = None
        return cfg

    @classmethod
    def from_dict(cls, data: dict) -> ShapingConfig:
        """Rebuild from :meth:`to_dict` output; unknown keys or bad values raise
        :class:`~evovla_sb3.settings.ConfigError` (an InvalidConfigError)."""
        return cls.from_mapping(data, "shaping config")


class EvoVLAShaping:
    """All three terms for ``n`` envs, stepped in the documented order (module doc).

    Args:
        scorer: frozen :class:`~evovla_sb3.rewards.scorer.ImageTextScorer`.
        dictionary: stage dictionary the scorer scores against.
        n_envs: number of envs, int >= 1.
        config: :class:`ShapingConfig` (defaults when None).
        instruction: task instruction; its text embedding is the ``instruction`` observation
            (default: the dictionary's ``task_description``).
    """

    def __init__(
        self,
        scorer,
        dictionary,
        n_envs: int,
        config: ShapingConfig | None = None,
        instruction: str | None = None,
    ) -> None:
        self.config = config if config is not None else ShapingConfig()
        if not isinstance(self.config, ShapingConfig):
            raise InvalidConfigError(f"config must be a ShapingConfig, got {type(config)}")
        cfg = self.config
        self.n_envs = int(n_envs)
        self.scorer = scorer
        threads = cfg.torch_threads
        self.stage = StageTerm(scorer, dictionary, self.n_envs, cfg.sar, threads=threads)
        self.curiosity = None
        if cfg.poe is not None:
            self.curiosity = CuriosityTerm(
                self.n_envs, cfg.poe, seed=cfg.seed, device=cfg.device, threads=threads
            )
        self.progress = None
        if cfg.memory is not None:
            mem = cfg.memory.replace(input_dim=int(scorer.embed_dim))
            self.progress = ProgressTerm(
                self.n_envs, mem, seed=cfg.seed, device=cfg.device, threads=threads
            )
        self.budget = None
        if cfg.exploration_budget is not None:
            self.budget = ExplorationBudget(self.n_envs, cfg.exploration_budget)
        text = instruction if instruction is not None else dictionary.task_description
        self.instruction = scorer.encode_texts([text])[0]

    # ------------------------------------------------------------------ poses
    def _z(self, rows: Sequence[int], targets: Sequence, read: PoseReader):
        """Relative poses of ``rows`` for ``targets``; rows whose reader returns None -> invalid."""
        z = np.zeros((self.n_envs, 6))
        ok = np.zeros(self.n_envs, dtype=bool)
        ee_p, ee_q, ob_p, ob_q, sym, idx = [], [], [], [], [], []
        for i, target in zip(rows, targets, strict=True):
            got = read(int(i), target)
            if got is None:
                continue
            (p, q), (op, oq), s = got
            ee_p.append(p), ee_q.append(q), ob_p.append(op), ob_q.append(oq), sym.append(s)
            idx.append(int(i))
        if idx:
            z[idx] = relative_pose_batch(ee_p, ee_q, ob_p, ob_q, sym)
            ok[idx] = True
        return z, ok

    def observe_reset(self, mask: np.ndarray, read: PoseReader | None) -> None:
        """Episode starts of envs in ``mask``: clear their state, record their first pose."""
        mask = np.asarray(mask, dtype=bool)
        self.stage.reset(mask)
        if self.progress is not None:
            self.progress.reset(mask)
        if self.budget is not None:
            self.budget.reset(mask)
        if self.curiosity is not None:
            self.curiosity.reset(mask)
            if read is not None:
                rows = np.flatnonzero(mask)
                z, ok = self._z(rows, [self.stage.target(i) for i in rows], read)
                self.curiosity.observe(z, ok)

    def wait(self) -> None:
        """Finish the gradient steps still running in the background (before reading weights)."""
        for term in (self.curiosity, self.progress):
            if term is not None:
                term.wait()

    # ------------------------------------------------------------------ step
    def step(self, images, actions, rewards, read_next: PoseReader | None) -> dict:
        """One env step of every env: terms, combined reward and the policy's extra inputs.

        Args:
            images: ``(n, V, H, W, 3)`` uint8 frames of the observation each env's step produced
                (its terminal observation where the episode ended).
            actions: ``(n, action_dim)`` actions taken.
            rewards: ``(n,)`` extrinsic rewards.
            read_next: pose reader for the same observations (None without POE).

        Returns:
            dict of ``(n,)`` arrays keyed by :data:`TERM_KEYS`, ``reward`` (combined), plus
            ``stage`` (kappa after the step), ``stage_score`` (u of the stage scored),
            ``stage_advanced``, ``progress_gate``, ``memory`` ``(n, K, d)`` and
            ``memory_mask`` ``(n, K)`` (absent without memory), and ``poe`` losses (floats).
        """
        n = self.n_envs
        target_before = [self.stage.target(i) for i in range(n)]
        sar = self.stage.step(images)
        out = {
            "reward_extrinsic": np.asarray(rewards, np.float64).reshape(n),
            "reward_stage": sar["r_stage"],
            "stage": sar["kappa"],
            "stage_score": sar["u_kappa"],
            "stage_scored": sar["kappa_scored"],
            "stage_advanced": sar["advanced"],
            "stage_window_sum": sar["window_sum"],
        }
        r_cur = r_base = np.zeros(n)
        out["loss_forward"] = out["loss_forward_bar"] = math.nan
        if self.curiosity is not None and read_next is not None:
            z_next, ok = self._z(range(n), target_before, read_next)
            poe = self.curiosity.step(actions, z_next, ok)
            r_cur, r_base = poe["r_cur"], poe["r_base"]
            out["loss_forward"], out["loss_forward_bar"] = (
                poe["loss_forward"],
                poe["loss_forward_bar"],
            )
            # the next transition starts here, measured on the target of the stage now active
            self.curiosity.begin_next(
                z_next,
                ok,
                sar["advanced"],
                lambda rows: self._z(rows, [self.stage.target(i) for i in rows], read_next),
            )
        r_prog = np.zeros(n)
        out["progress_gate"] = np.full(n, np.nan)
        if self.progress is not None:
            mem = self.progress.step(sar["embedding"], r_base, sar["window_sum"])
            r_prog = mem["r_prog"]
            out["progress_gate"] = mem["progress_gate"]
            out["memory"], out["memory_mask"] = mem["context"], mem["mask"]
        if self.curiosity is not None:
            self.curiosity.launch()  # its gradient step overlaps the env step
        r_budget = np.zeros(n)
        if self.budget is not None:
            r_budget = self.budget.step(np.asarray(r_cur) + r_prog, sar["advanced"])
        shaped, intrinsic = combine(
            out["reward_extrinsic"], sar["r_stage"], r_cur, r_prog, self.config.rho, r_budget
        )
        out.update(
            reward_curiosity=np.asarray(r_cur, np.float64),
            reward_progress_base=np.asarray(r_base, np.float64),
            reward_progress=r_prog,
            reward_budget=r_budget,
            reward_intrinsic=intrinsic,
            reward=shaped,
        )
        return out
