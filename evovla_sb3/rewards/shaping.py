"""The combined EvoVLA reward: configuration, combination, and the one order of its terms.

Paper eq. 1 (DESIGN section 5)::

    reward_intrinsic = r_stage + r_cur + r_prog            # unweighted, what V_i learns
    reward           = r_e + rho * reward_intrinsic        # for single-critic baselines

plus, with ``ShapingConfig.exploration_budget`` set, ``r_budget`` <= 0 in the intrinsic sum: what
``r_cur + r_prog`` paid beyond the budget of the active stage (:mod:`~evovla_sb3.rewards.budget`).

:class:`ShapingConfig` gathers every term's config and the paper's ablation switches.
:class:`ShapingStep` is the one place that orders the terms of :mod:`evovla_sb3.rewards.terms`
for ``n`` envs, and every entry point runs it: :class:`EvoVLAShaping` (a ShapingStep with every
term a ShapingConfig asks for) inside :class:`~evovla_sb3.wrappers.vec.VecEvoVLAReward` and the
BC replay, and one ``ShapingStep(1)`` shared by the gymnasium wrapper stack, to which each
per-term wrapper adds its term (:mod:`evovla_sb3.wrappers.shaping`). The order:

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

from evovla_sb3.errors import EvoVLAError, InvalidConfigError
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
    "STEP_INFO",
    "TERM_KEYS",
    "EvoVLAShaping",
    "ShapingConfig",
    "ShapingStackError",
    "ShapingStep",
    "check_rho",
    "combine",
    "step_info",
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
#: the per-env ``info`` keys of a :meth:`ShapingStep.step` output, with their Python type, by
#: the term that reports them (``combined``: every term, for the wrapper that combines them)
STEP_INFO = {
    "stage": {
        "reward_stage": float,
        "stage": int,
        "stage_scored": int,
        "stage_score": float,
        "stage_advanced": bool,
        "stage_window_sum": float,
    },
    "curiosity": {"reward_curiosity": float, "reward_progress_base": float},
    "progress": {"reward_progress": float, "progress_gate": float},
    "budget": {"reward_budget": float},
    "combined": dict.fromkeys(TERM_KEYS, float),
}
ABLATIONS = ("no_hard_negatives", "no_smoothing", "no_memory", "no_poe")

# A pose reader: env index and target object -> ((ee_pos, ee_quat), (obj_pos, obj_quat), yaw
# symmetry), or None when the provider cannot see that env's state (no POE for it this step).
PoseReader = Callable[[int, "str | None"], "tuple | None"]


def step_info(out: dict, env: int, *terms: str) -> dict:
    """Env ``env``'s ``info`` entries of a step output ``out`` for ``terms`` (:data:`STEP_INFO`).

    >>> step_info({"reward_budget": [0.0, -0.25]}, 1, "budget")
    {'reward_budget': -0.25}
    """
    return {key: cast(out[key][env]) for term in terms for key, cast in STEP_INFO[term].items()}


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


class ShapingStackError(EvoVLAError, TypeError, ValueError):
    """Shaping terms put together wrongly: one added twice, or LHM without the SAR it reads."""


def _no_stage(n: int) -> dict[str, np.ndarray]:
    """What SAR's step would report for ``n`` envs without a stage term: nothing scored, no
    advance (the curiosity then reads its pose provider's default object)."""
    return {
        "r_stage": np.zeros(n),
        "kappa": np.zeros(n, np.int64),
        "kappa_scored": np.zeros(n, np.int64),
        "u_kappa": np.full(n, np.nan),
        "advanced": np.zeros(n, bool),
        "window_sum": np.zeros(n),
        "embedding": None,
    }


class ShapingStep:
    """The one step order of the EvoVLA reward (module doc) for ``n`` envs, over the terms held.

    Every entry point runs this class's :meth:`observe_reset` and :meth:`step`:
    :class:`EvoVLAShaping` fills all terms from a :class:`ShapingConfig`; the gymnasium wrappers
    (:mod:`evovla_sb3.wrappers.shaping`) each :meth:`add` their term to one shared
    ``ShapingStep(1)``. A term left out reports 0 (``stage_score`` NaN without SAR,
    ``progress_gate`` NaN without LHM), like an ablation.

    Args:
        n_envs: number of envs, int >= 1.
        rho: weight of the intrinsic reward in the combined ``reward`` (:func:`check_rho`).
        **terms: any of ``stage`` (:class:`~evovla_sb3.rewards.terms.StageTerm`), ``curiosity``
            (:class:`~evovla_sb3.rewards.terms.CuriosityTerm`), ``progress``
            (:class:`~evovla_sb3.rewards.terms.ProgressTerm`) and ``budget``
            (:class:`~evovla_sb3.rewards.budget.ExplorationBudget`), built for ``n_envs``.

    Example:
        >>> from evovla_sb3.rewards.budget import ExplorationBudget
        >>> step = ShapingStep(1, rho=0.5, budget=ExplorationBudget(1, 0.1))
        >>> out = step.step(None, [[0.0]], [1.0], None)  # no SAR/POE/LHM: r_e alone
        >>> float(out["reward"][0]), float(out["reward_intrinsic"][0])
        (1.0, 0.0)
    """

    TERMS = ("stage", "curiosity", "progress", "budget")

    def __init__(self, n_envs: int, rho: float = 0.6, **terms) -> None:
        if isinstance(n_envs, bool) or not isinstance(n_envs, numbers.Integral) or n_envs < 1:
            raise InvalidConfigError(f"n_envs={n_envs!r}: must be an int >= 1")
        self.n_envs = int(n_envs)
        self.rho = check_rho(rho)
        self.stage: StageTerm | None = None
        self.curiosity: CuriosityTerm | None = None
        self.progress: ProgressTerm | None = None
        self.budget: ExplorationBudget | None = None
        self.add(**terms)

    def add(self, **terms) -> None:
        """Hold the given terms from now on (None: leave that term out).

        Raises :class:`ShapingStackError` for a term already held, one built for another env
        count, or a ``progress`` term without a ``stage`` term (LHM's latent is SAR's image
        embedding); TypeError for an unknown name.
        """
        for name, term in terms.items():
            if name not in self.TERMS:
                raise TypeError(f"unknown shaping term {name!r}; the terms are {self.TERMS}")
            if term is None:
                continue
            if getattr(self, name) is not None:
                raise ShapingStackError(
                    f"the shaping already has a {name} term: apply each shaping wrapper once"
                )
            if term.n_envs != self.n_envs:
                raise ShapingStackError(
                    f"the {name} term is built for {term.n_envs} envs, the shaping for "
                    f"{self.n_envs}: build them with the same n_envs"
                )
            setattr(self, name, term)
        if self.progress is not None and self.stage is None:
            raise ShapingStackError(
                "the memory (LHM) reads SAR's image embedding, and this shaping has no stage "
                "term: wrap the env with StageAlignedReward before MemoryGatedProgress"
            )

    # ------------------------------------------------------------------ poses
    def target(self, env: int) -> str | None:
        """Target object of env ``env``'s active stage (None: the pose provider's default)."""
        return None if self.stage is None else self.stage.target(env)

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

    def _z_now(self, rows: Sequence[int], read: PoseReader):
        """Relative poses of ``rows`` for the target of the stage each has active now."""
        return self._z(rows, [self.target(i) for i in rows], read)

    # ------------------------------------------------------------------ episodes
    def observe_reset(self, mask: np.ndarray, read: PoseReader | None) -> None:
        """Episode starts of envs in ``mask``: clear their state, record their first pose."""
        mask = np.asarray(mask, dtype=bool)
        for term in (self.stage, self.progress, self.budget, self.curiosity):
            if term is not None:
                term.reset(mask)
        if self.curiosity is not None and read is not None:
            self.curiosity.observe(*self._z_now(np.flatnonzero(mask), read))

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
                (its terminal observation where the episode ended); None without a stage term.
            actions: ``(n, action_dim)`` actions taken.
            rewards: ``(n,)`` extrinsic rewards.
            read_next: pose reader for the same observations (None: no POE this step).

        Returns:
            dict of ``(n,)`` arrays keyed by :data:`TERM_KEYS`, ``reward`` (combined), plus
            ``stage`` (kappa after the step), ``stage_scored``, ``stage_score`` (u of the stage
            scored), ``stage_advanced``, ``stage_window_sum``, ``progress_gate``, ``memory``
            ``(n, K, d)`` and ``memory_mask`` ``(n, K)`` (absent without memory), ``embedding``
            ``(n, D)`` (None without SAR) and the POE losses ``loss_forward``,
            ``loss_forward_bar`` (floats, NaN when nothing trained).
        """
        n = self.n_envs
        target_before = [self.target(i) for i in range(n)]
        # 1. SAR: the frames -> r_stage, the new kappa, the window sums, the embeddings
        sar = self.stage.step(images) if self.stage is not None else _no_stage(n)
        out = {
            "reward_extrinsic": np.asarray(rewards, np.float64).reshape(n),
            "reward_stage": sar["r_stage"],
            "stage": sar["kappa"],
            "stage_score": sar["u_kappa"],
            "stage_scored": sar["kappa_scored"],
            "stage_advanced": sar["advanced"],
            "stage_window_sum": sar["window_sum"],
            "embedding": sar["embedding"],
            "loss_forward": math.nan,
            "loss_forward_bar": math.nan,
        }
        # 2. POE: the transition of the target of the stage active *before* the step
        r_cur = r_base = np.zeros(n)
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
                z_next, ok, sar["advanced"], lambda rows: self._z_now(rows, read_next)
            )
        # 3. LHM: SAR's embeddings and POE's r_base -> r_prog; trained on SAR's window sums
        r_prog = np.zeros(n)
        out["progress_gate"] = np.full(n, np.nan)
        if self.progress is not None:
            mem = self.progress.step(sar["embedding"], r_base, sar["window_sum"])
            r_prog = mem["r_prog"]
            out["progress_gate"] = mem["progress_gate"]
            out["memory"], out["memory_mask"] = mem["context"], mem["mask"]
        if self.curiosity is not None:
            self.curiosity.launch()  # its gradient step overlaps the env step
        # 4. the budget charges the exploration terms to the stage the step ends
        r_budget = np.zeros(n)
        if self.budget is not None:
            r_budget = self.budget.step(np.asarray(r_cur) + r_prog, sar["advanced"])
        # 5. paper eq. 1
        shaped, intrinsic = combine(
            out["reward_extrinsic"], sar["r_stage"], r_cur, r_prog, self.rho, r_budget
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


class EvoVLAShaping(ShapingStep):
    """All three terms (and the budget) for ``n`` envs, built from a :class:`ShapingConfig`.

    A :class:`ShapingStep` holding every term the config asks for: what
    :class:`~evovla_sb3.wrappers.vec.VecEvoVLAReward` and the BC replay run.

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
        super().__init__(n_envs, cfg.rho)
        n, threads = self.n_envs, cfg.torch_threads
        self.scorer = scorer
        terms = {"stage": StageTerm(scorer, dictionary, n, cfg.sar, threads=threads)}
        if cfg.poe is not None:
            terms["curiosity"] = CuriosityTerm(
                n, cfg.poe, seed=cfg.seed, device=cfg.device, threads=threads
            )
        if cfg.memory is not None:
            mem = cfg.memory.replace(input_dim=int(scorer.embed_dim))
            terms["progress"] = ProgressTerm(
                n, mem, seed=cfg.seed, device=cfg.device, threads=threads
            )
        if cfg.exploration_budget is not None:
            terms["budget"] = ExplorationBudget(n, cfg.exploration_budget)
        self.add(**terms)
        text = instruction if instruction is not None else dictionary.task_description
        self.instruction = scorer.encode_texts([text])[0]
