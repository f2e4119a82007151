"""The three shaping terms as batched, stateful objects: what every wrapper adapts.

Each term owns the per-env state its equation needs and exposes ``step`` (one env step for all
``n`` envs) and ``reset(mask)`` (episode starts). The gymnasium wrappers build each term with
``n_envs=1``; :class:`~evovla_sb3.wrappers.vec.VecEvoVLAReward` builds them with the VecEnv's
``n`` through :class:`~evovla_sb3.rewards.shaping.EvoVLAShaping`. The equations themselves live
in :mod:`~evovla_sb3.rewards.sar`, :mod:`~evovla_sb3.rewards.poe` and
:mod:`~evovla_sb3.rewards.memory`; nothing here re-derives them.

* :class:`StageTerm` (SAR): frames -> one scorer call -> ``(n, K, 3)`` similarities -> ``u`` ->
  :class:`~evovla_sb3.rewards.sar.StageTracker` -> ``r_stage``, ``kappa``; the image embeddings
  are returned as the memory's latent.
* :class:`CuriosityTerm` (POE): end-effector and target poses -> relative pose ``z`` ->
  :class:`~evovla_sb3.rewards.poe.PoseCuriosity` -> ``r_cur``, ``r_base``. It keeps each env's
  previous ``z`` (the pose before the action), measured for the stage active *after* the last
  step, so a stage advance switches the target object cleanly between two transitions.
* :class:`ProgressTerm` (LHM): latent + ``r_base`` ->
  :class:`~evovla_sb3.rewards.memory.LongHorizonMemory` -> ``r_prog = p * r_base`` and the
  context tokens; it also trains the memory on the documented target (the SAR window sum of the
  same frame above ``progress_epsilon``).
"""

from __future__ import annotations

import numpy as np
import torch

from evovla_sb3.rewards.memory import LongHorizonMemory, MemoryConfig
from evovla_sb3.rewards.poe import POEConfig, PoseCuriosity
from evovla_sb3.rewards.pose import relative_pose
from evovla_sb3.rewards.sar import SARConfig, StageCountMismatchError, StageTracker
from evovla_sb3.rewards.threads import REWARD_THREADS, check_threads, intra_op_threads

__all__ = ["CuriosityTerm", "ProgressTerm", "StageTerm", "relative_pose_batch"]


class StageTerm:
    """Stage-Aligned Reward for ``n`` envs: scorer similarities -> stage scores -> tracker.

    Args:
        scorer: an :class:`~evovla_sb3.rewards.scorer.ImageTextScorer` (frozen).
        dictionary: the :class:`~evovla_sb3.stages.dictionary.StageDictionary` scored against.
        n_envs: number of envs, int >= 1.
        config: :class:`~evovla_sb3.rewards.sar.SARConfig` (defaults when None).
        tracker: an existing tracker to continue (e.g. restored from a checkpoint); its stage
            count must match the dictionary's.
        threads: torch intra-op threads of the scorer call, int >= 1 or None for torch's
            setting (:mod:`~evovla_sb3.rewards.threads`: why 1).
    """

    def __init__(
        self,
        scorer,
        dictionary,
        n_envs: int,
        config: SARConfig | None = None,
        tracker: StageTracker | None = None,
        threads: int | None = REWARD_THREADS,
    ) -> None:
        self.scorer, self.dictionary = scorer, dictionary
        self.threads = check_threads(threads)
        self.config = config if config is not None else SARConfig()
        if tracker is not None and tracker.num_stages != dictionary.num_stages:
            source = f" ({dictionary.source})" if dictionary.source else ""
            raise StageCountMismatchError(
                f"the tracker was built for {tracker.num_stages} stages but the dictionary"
                f"{source} has {dictionary.num_stages}; use the dictionary the tracker (or "
                "checkpoint) was made with, or build a new tracker for this dictionary"
            )
        self.tracker = tracker or StageTracker(n_envs, dictionary.num_stages, self.config)
        self.n_envs = self.tracker.n_envs
        self.targets = list(dictionary.targets or [None] * dictionary.num_stages)
        scorer.stage_texts(dictionary)  # encode the texts now, once, not on the first step

    @property
    def kappa(self) -> np.ndarray:
        """Active stage of every env, ``(n,)`` int."""
        return self.tracker.kappa

    def target(self, env: int) -> str | None:
        """Target object of env ``env``'s active stage (``None`` when the dictionary has none)."""
        return self.targets[int(self.tracker.kappa[env])]

    def step(self, images) -> dict[str, np.ndarray]:
        """Score a batch of frames ``(n, V, H, W, 3)`` (after the action) and update the tracker.

        Returns the tracker's dict (``r_stage``, ``u_kappa``, ``kappa_scored``, ``kappa``,
        ``advanced``) plus ``u`` ``(n, K)`` and ``embedding`` ``(n, D)``.
        """
        with intra_op_threads(self.threads):
            sims, embedding = self.scorer.similarities(images, self.dictionary)
        u = self.config.scores(sims)
        out = self.tracker.step(u)
        out["u"], out["embedding"] = u, embedding
        return out

    def reset(self, mask: np.ndarray | None = None) -> None:
        self.tracker.reset(mask)


def relative_pose_batch(ee_pos, ee_quat, obj_pos, obj_quat, symmetry) -> np.ndarray:
    """:func:`~evovla_sb3.rewards.pose.relative_pose` with a per-row yaw symmetry ``(n,)``."""
    symmetry = np.asarray(symmetry, dtype=np.int64)
    z = np.zeros((len(symmetry), 6))
    for order in np.unique(symmetry):
        rows = symmetry == order
        z[rows] = relative_pose(
            np.asarray(ee_pos)[rows],
            np.asarray(ee_quat)[rows],
            np.asarray(obj_pos)[rows],
            np.asarray(obj_quat)[rows],
            int(order),
        )
    return z


class CuriosityTerm:
    """Pose-Based Object Exploration for ``n`` envs, with each env's previous relative pose.

    Args:
        n_envs: number of envs, int >= 1.
        config: :class:`~evovla_sb3.rewards.poe.POEConfig` (defaults when None).
        seed: seeds the world models and their replay.
        device: torch device of the world models.
        threads: torch intra-op threads of the world models, int >= 1 or None for torch's
            setting (:mod:`~evovla_sb3.rewards.threads`: why 1).
    """

    def __init__(
        self,
        n_envs: int,
        config: POEConfig | None = None,
        seed: int = 0,
        device: str | torch.device = "cpu",
        threads: int | None = REWARD_THREADS,
    ) -> None:
        self.n_envs = int(n_envs)
        self.threads = check_threads(threads)
        self.model = PoseCuriosity(config, seed=seed, device=device, threads=self.threads)
        self.config = self.model.config
        self.z_prev = np.zeros((self.n_envs, 6))
        self.has_prev = np.zeros(self.n_envs, dtype=bool)

    def observe(self, z: np.ndarray, mask: np.ndarray | None = None) -> None:
        """Record ``z`` ``(n, 6)`` as the pose before the next action for envs in ``mask``."""
        mask = np.ones(self.n_envs, bool) if mask is None else np.asarray(mask, bool)
        self.z_prev[mask] = np.asarray(z, dtype=np.float64)[mask]
        self.has_prev |= mask

    def step(self, actions, z_next, valid: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Transitions ``z_prev -> z_next`` under ``actions`` for envs that are ``valid``.

        Envs without a previous pose or marked invalid (e.g. a terminal state the provider could
        not see) get ``r_cur = r_base = 0`` and add no transition. Returns ``r_cur``,
        ``r_cur_raw``, ``r_base`` ``(n,)`` and the scalars ``loss_forward``,
        ``loss_forward_bar``, ``loss_inverse`` (NaN when nothing was trained).
        """
        ok = self.has_prev.copy()
        if valid is not None:
            ok &= np.asarray(valid, dtype=bool)
        out = {k: np.zeros(self.n_envs) for k in ("r_cur", "r_cur_raw", "r_base")}
        out.update(loss_forward=np.nan, loss_forward_bar=np.nan, loss_inverse=np.nan)
        if ok.any():
            actions = np.asarray(actions, dtype=np.float32).reshape(self.n_envs, -1)
            with intra_op_threads(self.threads):
                res = self.model.step(self.z_prev[ok], actions[ok], np.asarray(z_next)[ok])
            for k in ("r_cur", "r_cur_raw", "r_base"):
                out[k][ok] = res[k]
            for k in ("loss_forward", "loss_forward_bar", "loss_inverse"):
                out[k] = res[k]
        return out

    def begin_next(self, z_next, ok, advanced, reread) -> None:
        """Start each env's next transition, after :meth:`step`: at ``z_next`` ``(n, 6)``, or,
        where the tracker advanced and the pose was seen, at the pose relative to the new
        stage's target, ``reread(rows) -> (z (n, 6), ok (n,))`` (only ``rows`` are read). An env
        whose pose was not seen (``ok`` False) has no previous pose for the next step.

        The one place of this order: the batched shaping and the gymnasium wrapper both call it.
        """
        z_next, ok = np.array(z_next, np.float64), np.array(ok, bool)
        moved = np.asarray(advanced, bool) & ok
        if moved.any():
            z_new, ok_new = reread(np.flatnonzero(moved))
            z_next[moved] = np.asarray(z_new)[moved]
            ok[moved] &= np.asarray(ok_new, bool)[moved]  # the new target may be out of sight
        self.observe(z_next, ok)
        self.has_prev &= ok

    def launch(self) -> None:
        """Start the world models' gradient step in the background (overlapping the env step)."""
        self.model.launch()

    def wait(self) -> None:
        """Finish the world models' gradient step still running in the background."""
        self.model.wait()

    def reset(self, mask: np.ndarray | None = None) -> None:
        """Forget the previous pose of envs in ``mask`` (the world models are shared)."""
        mask = np.ones(self.n_envs, bool) if mask is None else np.asarray(mask, bool)
        self.has_prev[mask] = False


class ProgressTerm:
    """Long-Horizon Memory for ``n`` envs: the gated progress reward and the context tokens.

    Args:
        n_envs: number of envs, int >= 1.
        config: :class:`~evovla_sb3.rewards.memory.MemoryConfig`; its ``input_dim`` must equal
            the scorer's embedding size (checked by the shaping that builds this term).
        seed: seeds the memory's weights.
        device: torch device of the memory.
        threads: torch intra-op threads of the memory, int >= 1 or None for torch's setting
            (:mod:`~evovla_sb3.rewards.threads`: why 1).
    """

    def __init__(
        self,
        n_envs: int,
        config: MemoryConfig | None = None,
        seed: int = 0,
        device: str | torch.device = "cpu",
        threads: int | None = REWARD_THREADS,
    ) -> None:
        self.threads = check_threads(threads)
        self.memory = LongHorizonMemory(
            n_envs, config, seed=seed, device=device, threads=self.threads
        )
        self.config = self.memory.config
        self.n_envs = int(n_envs)
        self.last_loss = float("nan")
        #: whether :meth:`step` trains the memory; False holds its weights (the context tokens
        #: the policy reads then stop drifting: ``TrainConfig.freeze_memory``)
        self.learning = True

    def step(self, latent, r_base, progress=None) -> dict[str, np.ndarray]:
        """One memory step on ``latent`` ``(n, D)`` with ``r_base`` ``(n,)``, then training on
        ``progress`` ``(n,)``, the SAR window sum of the same frames (None, or ``learning``
        False: no training); a
        closed BPTT window's gradient step then runs in the background, over the env step.

        Returns ``r_prog``, ``progress_gate``, ``gate`` ``(n,)``, ``context`` ``(n, K, d)``
        float32 and ``mask`` ``(n, K)`` bool, as numpy arrays.
        """
        with intra_op_threads(self.threads):
            res = self.memory.step(np.asarray(latent, np.float32), np.asarray(r_base, np.float32))
            if progress is not None and self.learning:
                self.last_loss = self.memory.learn(np.asarray(progress, np.float32))
        return {
            "r_prog": res["r_prog"].cpu().numpy().astype(np.float64),
            "progress_gate": res["progress_gate"].cpu().numpy().astype(np.float64),
            "gate": res["gate"].cpu().numpy().astype(np.float64),
            "context": res["context"].cpu().numpy().astype(np.float32),
            "mask": res["mask"].cpu().numpy(),
        }

    def wait(self) -> None:
        """Finish the memory's gradient step still running in the background."""
        self.memory.wait()

    def empty_context(self) -> tuple[np.ndarray, np.ndarray]:
        """The ``(context, mask)`` of an env at its episode start: zeros, all False."""
        k, d = self.config.top_k, self.config.dim
        return np.zeros((self.n_envs, k, d), np.float32), np.zeros((self.n_envs, k), bool)

    def reset(self, mask: np.ndarray | None = None) -> None:
        self.memory.reset(None if mask is None else torch.as_tensor(np.asarray(mask, bool)))
