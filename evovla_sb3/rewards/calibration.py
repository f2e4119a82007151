"""Calibration of the compact evaluator: frames, near misses, the loss, the held-out figures.

Training frames (no ground truth is read anywhere here; deleting a folder's ``eval_only/``
changes nothing, a test checks it):

* demonstration frames, both cameras, labelled by the **discovered** segmentation with
  *completion* semantics (:func:`evovla_sb3.stages.pipeline.discovered_ends`): observation ``i``
  (the frame after action ``i - 1``; 0 is the reset frame) is labelled with the latest stage
  completed by then, ``k = #{j : ends[j] <= i - 1} - 1``, so stage ``k``'s positive text ("the
  cube held between the pads", the state its completion leaves) is paired with the frames from
  its completion until the next stage's completion, and ``k = -1`` (nothing completed yet)
  before the first. Observation ``i`` is the *completion frame* of stage ``k`` when
  ``i - 1 == ends[k]``. This is what the tracker needs: ``u_kappa`` rises when the active stage
  is done, and a high ``u_kappa`` on an unfinished stage is exactly a hallucination (HR);
* near-miss frames from :mod:`evovla_sb3.envs.perturbations`, each a hard negative of one
  dictionary stage. The policy names the expert state it perturbs;
  :func:`~.calibration_frames.state_stage_map` maps expert states to discovered stages by
  replaying the *unperturbed* expert from the same seed, segmenting that clean rollout with the
  dictionary (as a demonstration would be) and taking, for each expert state, the discovered
  segment that overlaps its steps most. The frames are built in :mod:`.calibration_frames`.

Loss, per batch (``s`` the cosine similarities of the image embeddings with the transformed,
frozen text embeddings of the dictionary's distinct texts; identical texts are one class):

* demonstration frame with nothing completed (``k = -1``): every stage's margin hinged to
  ``<= -0.02`` (no cross-entropy);
* demonstration frame of stage ``k``: cross-entropy at temperature 0.05 over the positives of
  all stages plus ``k``'s negative and hard negative, target ``k``'s positive; and the SAR margin
  ``m_j = s+_j - max(s-_j, s_h_j)`` (the margin of ``u_j``, see
  :func:`evovla_sb3.rewards.sar.stage_scores`) hinged to ``m_k >= 0.08`` (u_k >= 0.83; the
  figure asks u_k > 0.7, i.e. m_k > 0.042) and ``m_j <= -0.02`` for every stage ``j`` whose triplet
  differs from ``k``'s (so the tracker's next stage stays low until it is completed);
* near-miss frame of stage ``k``: cross-entropy over ``k``'s three texts with the hard negative as
  target, and ``m_k <= -0.05`` (u_k <= 0.27; the figure asks u_k < 0.5).

``hard_negatives=False`` is the paper's ablation: no near-miss frames, no hard-negative text in
the cross-entropy, and margins ``s+ - s-``.

Crash safety: with ``epoch_state`` (``evovla calibrate`` passes ``CKPT.partial``) the training
state (weights, optimizer, schedule, batch generator, losses) is committed atomically after every
epoch; a rerun on the same inputs and settings continues after the last committed epoch and
trains the same weights as an uninterrupted run (any other inputs start afresh).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from evovla_sb3.data.augment import random_shift
from evovla_sb3.data.demos import Demo
from evovla_sb3.rewards.calibration_frames import (
    FrameSet,
    demo_frames,
    near_miss_frames,
)
from evovla_sb3.rewards.calibration_state import EpochState, inputs_key
from evovla_sb3.rewards.compact import (
    CompactConfig,
    CompactEvaluator,
    dictionary_fingerprint,
)

OWN_MARGIN, OTHER_MARGIN, NEAR_MISS_MARGIN = 0.08, 0.02, 0.05
U_HIGH, U_LOW = 0.7, 0.5  # the tracker's theta, and the near-miss bound of the figures
SAR_TAU = 0.05


@dataclass
class CalibrationConfig:
    """Hyper-parameters of :func:`calibrate`.

    Args:
        epochs: passes over the training frames (>= 1).
        batch_size: frames per optimizer step (>= 2).
        lr: AdamW learning rate (cosine-decayed to 5% over training).
        weight_decay: AdamW weight decay.
        seed: seeds the split, the initialization, the batches, the augmentation and the
            near-miss episodes.
        hard_negatives: ``False`` for the ablation (see the module docstring).
        holdout: fraction of demonstrations (and of near-miss episodes) held out, in [0, 1).
        near_miss_episodes: episodes per perturbation kind (hover, open early, wrong object).
        near_miss_frames: labelled frames kept per near-miss episode (every other labelled step).
        margin_weight: weight of the SAR-margin hinges against the cross-entropies.
        shift: random translation (px, at the evaluator's resolution) of training frames.
        model: the evaluator's architecture.
    """

    epochs: int = 12
    batch_size: int = 128
    lr: float = 2e-3
    weight_decay: float = 1e-4
    seed: int = 0
    hard_negatives: bool = True
    holdout: float = 0.2
    near_miss_episodes: int = 16
    near_miss_frames: int = 16
    margin_weight: float = 10.0
    shift: int = 3
    model: CompactConfig = field(default_factory=CompactConfig)


# -- the loss ------------------------------------------------------------------------------------
@dataclass
class TextIndex:
    """The dictionary's distinct texts and, per stage, the index of its three texts among them."""

    texts: list[str]
    idx: np.ndarray  # (K, 3)
    same: np.ndarray  # (K, K) bool: identical triplets

    @classmethod
    def of(cls, dictionary) -> TextIndex:
        texts = list(dict.fromkeys(t for tr in dictionary.triplets for t in tr.texts()))
        pos = {t: i for i, t in enumerate(texts)}
        idx = np.array([[pos[t] for t in tr.texts()] for tr in dictionary.triplets])
        same = (idx[:, None, :] == idx[None, :, :]).all(-1)
        return cls(texts, idx, same)


def margins(sims: torch.Tensor, idx: torch.Tensor, hard_negatives: bool) -> torch.Tensor:
    """SAR margins ``(n, K)`` from similarities ``(n, U)`` with the distinct texts."""
    s = sims[:, idx]  # (n, K, 3)
    rival = torch.maximum(s[..., 1], s[..., 2]) if hard_negatives else s[..., 1]
    return s[..., 0] - rival


def calibration_loss(
    emb: torch.Tensor,
    texts: torch.Tensor,
    index: TextIndex,
    stage: torch.Tensor,
    near_miss: torch.Tensor,
    hard_negatives: bool = True,
    margin_weight: float = 10.0,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The calibration loss (module docstring) of unit image embeddings ``emb (n, D)``.

    Args:
        texts: unit text embeddings ``(U, D)`` of ``index.texts``.
        stage: ``(n,)`` segment (demonstration frames) or hard-negative stage (near misses).
        near_miss: ``(n,)`` bool, which frames are near misses.
    """
    idx = torch.as_tensor(index.idx)
    sims = emb @ texts.T  # (n, U)
    logits = sims / SAR_TAU
    none = (stage < 0) & ~near_miss  # demonstration frames before any completion
    stage = stage.clamp(min=0)
    k_idx = idx[stage]  # (n, 3)
    num_texts = texts.shape[0]
    rows = torch.arange(len(stage))
    allowed = torch.zeros(len(stage), num_texts, dtype=torch.bool)
    pos_frame = ~near_miss
    allowed[pos_frame] = torch.zeros(num_texts, dtype=torch.bool).index_fill(0, idx[:, 0], True)
    allowed[rows, k_idx[:, 0]] = True
    allowed[rows, k_idx[:, 1]] = True
    if hard_negatives:
        allowed[rows, k_idx[:, 2]] = True
    target = torch.where(near_miss, k_idx[:, 2], k_idx[:, 0])
    ce = F.cross_entropy(logits.masked_fill(~allowed, -1e4), target, reduction="none")
    m = margins(sims, idx, hard_negatives)
    m_own = m[rows, stage]
    other = ~torch.as_tensor(index.same)[stage]  # (n, K): stages with a different triplet
    hinge_other = (F.relu(m + OTHER_MARGIN) * other).sum(1) / other.sum(1).clamp(min=1)
    # the next stage once more on its own: the tracker scores it right after an advance
    nxt = (stage + 1).clamp(max=m.shape[1] - 1)
    has_next = (stage + 1 < m.shape[1]) & other[rows, nxt]
    hinge_other = hinge_other + F.relu(m[rows, nxt] + OTHER_MARGIN) * has_next
    hinge = torch.where(
        near_miss, F.relu(m_own + NEAR_MISS_MARGIN), F.relu(OWN_MARGIN - m_own) + hinge_other
    )
    # nothing completed yet: every stage low, stage 0 (the tracker's first) once more
    hinge_none = F.relu(m + OTHER_MARGIN).mean(1) + F.relu(m[:, 0] + OTHER_MARGIN)
    hinge = torch.where(none, hinge_none, hinge)
    ce = ce * ~none
    loss = (ce + margin_weight * hinge).mean()
    return loss, {"ce": float(ce.detach().mean()), "hinge": float(hinge.detach().mean())}


def train_evaluator(
    evaluator: CompactEvaluator,
    dictionary,
    train: FrameSet,
    near_miss: FrameSet,
    config: CalibrationConfig,
    on_step: Callable[[int, float], None] | None = None,
    epoch_state: EpochState | None = None,
) -> list[float]:
    """Train ``evaluator.tower`` in place; returns the mean loss of each epoch.

    ``epoch_state``: commit the training state there after every epoch, and continue from a
    state committed for the same inputs (the module docstring).
    """
    index = TextIndex.of(dictionary)
    texts = torch.from_numpy(evaluator.encode_texts(index.texts))
    if not config.hard_negatives:
        near_miss = near_miss.subset(np.zeros(len(near_miss), bool))
    images = np.concatenate([train.images, near_miss.images])
    stage = torch.from_numpy(np.concatenate([train.stage, near_miss.stage]).astype(np.int64))
    is_nm = torch.from_numpy(np.r_[np.zeros(len(train), bool), np.ones(len(near_miss), bool)])
    gen = torch.Generator().manual_seed(config.seed)
    tower = evaluator.tower.train()
    opt = torch.optim.AdamW(tower.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    n = len(stage)
    steps_per_epoch = max(1, math.ceil(n / config.batch_size))
    total = config.epochs * steps_per_epoch
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(s, total) / total))
    )
    history: list[float] = []
    parts = {"tower": tower, "optimizer": opt, "scheduler": sched, "generator": gen}
    if epoch_state is not None:
        epoch_state.key = inputs_key(asdict(config), texts.numpy(), images, stage, is_nm)
        history = epoch_state.restore(parts)
        if history and on_step is not None:
            on_step(len(history) * steps_per_epoch, history[-1])
    for _ in range(len(history), config.epochs):
        order = torch.randperm(n, generator=gen)
        losses = []
        for b in range(steps_per_epoch):
            batch = order[b * config.batch_size : (b + 1) * config.batch_size]
            x = tower.preprocess(torch.from_numpy(images[batch.numpy()]))
            x = random_shift(x, config.shift, gen)
            emb = F.normalize(tower.forward_preprocessed(x), dim=-1)
            loss, _ = calibration_loss(
                emb,
                texts,
                index,
                stage[batch],
                is_nm[batch],
                config.hard_negatives,
                config.margin_weight,
            )
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            losses.append(float(loss.detach()))
            if on_step is not None:
                on_step(1, losses[-1])
        history.append(float(np.mean(losses)))
        if epoch_state is not None:
            epoch_state.commit(parts, history)
    tower.eval()
    return history


# -- figures -------------------------------------------------------------------------------------
def frame_scores(evaluator: CompactEvaluator, dictionary, frames: FrameSet, hard_negatives=True):
    """Similarities ``(n, K, 3)`` and stage scores ``u (n, K)`` of a frame set (batched)."""
    from evovla_sb3.rewards.sar import stage_scores

    sims = [
        evaluator.similarities(frames.images[i : i + 256], dictionary)[0]
        for i in range(0, len(frames), 256)
    ]
    sims = np.concatenate(sims) if sims else np.zeros((0, dictionary.num_stages, 3))
    return sims, stage_scores(sims, SAR_TAU, use_hard_negatives=hard_negatives)


def heldout_figures(
    evaluator: CompactEvaluator,
    dictionary,
    frames: FrameSet,
    near_miss: FrameSet,
    hard_negatives: bool = True,
) -> dict[str, float]:
    """The evaluator's held-out figures (all fractions in [0, 1]; NaN where there are no frames).

    * ``top1_completion``: on completion frames (the first frame after a stage's completion),
      ``argmax_k u_k`` names the frame's stage (a stage with an identical triplet counts as the
      same); ``chance`` is ``1 / K``;
    * ``top1_completed``: the same over every frame after the first completion (labelled with
      its latest completed stage);
    * ``own_above``: frames whose latest completed stage is ``k`` with ``u_k > 0.7``;
    * ``next_above``: those frames with ``u_{k+1} > 0.7`` (the tracker's next stage);
    * ``none_above``: (frame, stage) pairs of frames before any completion with ``u_j > 0.7``;
    * ``other_above``: (frame, stage) pairs, stage ``j`` not the frame's label (nor one with an
      identical triplet), with ``u_j > 0.7``;
    * ``near_miss_pos_vs_hn``: near-miss frames with ``s_h_k > s+_k`` (hard negative wins);
    * ``near_miss_below``: near-miss frames with ``u_k < 0.5``.
    """
    index = TextIndex.of(dictionary)
    K = dictionary.num_stages
    out: dict[str, float] = {"chance": 1.0 / K, "frames": int(len(frames))}
    nan = float("nan")
    if len(frames):
        sims, u = frame_scores(evaluator, dictionary, frames, hard_negatives)
        done = frames.stage >= 0  # frames before the first completion: "none" below
        out["none_above"] = float((u[~done] > U_HIGH).mean()) if (~done).any() else nan
        sims, u, k = sims[done], u[done], frames.stage[done]
        rows = np.arange(len(k))
        comp = frames.completion[done]
        pred = u[comp].argmax(1)
        out["top1_completion"] = float(index.same[pred, k[comp]].mean()) if comp.any() else nan
        # every frame after a completion shows its latest completed stage: top-1 over all of them
        out["top1_completed"] = float(index.same[u.argmax(1), k].mean())
        out["own_above"] = float((u[rows, k] > U_HIGH).mean())
        has_next = k + 1 < K
        nxt = np.minimum(k + 1, K - 1)
        out["next_above"] = float((u[rows, nxt] > U_HIGH)[has_next & ~index.same[k, nxt]].mean())
        other = ~index.same[k]
        out["other_above"] = float(((u > U_HIGH) & other).sum() / max(other.sum(), 1))
    out["near_miss_frames"] = int(len(near_miss))
    if len(near_miss):
        sims, u = frame_scores(evaluator, dictionary, near_miss, hard_negatives)
        rows, k = np.arange(len(near_miss)), near_miss.stage
        out["near_miss_pos_vs_hn"] = float((sims[rows, k, 2] > sims[rows, k, 0]).mean())
        out["near_miss_below"] = float((u[rows, k] < U_LOW).mean())
    return out


# -- the whole calibration -------------------------------------------------------------------
def split_groups(groups: Sequence[int], holdout: float, seed: int) -> set[int]:
    """The held-out groups: ``round(holdout * n)`` of them (at least 1 when n >= 2 and
    ``holdout > 0``), drawn with ``default_rng(seed)``."""
    groups = sorted(set(int(g) for g in groups))
    n_hold = round(holdout * len(groups))
    if holdout > 0 and len(groups) >= 2:
        n_hold = min(max(1, n_hold), len(groups) - 1)
    rng = np.random.default_rng(seed)
    return set(rng.permutation(groups)[:n_hold].tolist()) if n_hold else set()


def calibrate(
    task: str,
    demos: Sequence[Demo],
    dictionary,
    config: CalibrationConfig | None = None,
    image_size: int = 128,
    progress=None,
    scene_edits: tuple = (),
    epoch_state: str | Path | None = None,
) -> tuple[CompactEvaluator, dict]:
    """Train a compact evaluator for ``task`` and ``dictionary`` from training-view ``demos``.

    Args:
        task: CLI task name.
        demos: :func:`evovla_sb3.data.demos.load_demos` output (no ground truth).
        dictionary: the stage dictionary the evaluator will score (its texts are stored).
        config: hyper-parameters; defaults if ``None``.
        image_size: side of the demonstrations' images (near misses are rendered at it).
        progress: optional ``rich.progress.Progress`` to report to (stderr).
        scene_edits: the demonstrations' scene edits (near misses are rendered with them).
        epoch_state: a file to commit the training state to after each epoch, continued by a
            rerun on the same inputs (:func:`train_evaluator`); the caller deletes it once the
            evaluator is saved.

    Returns the evaluator and a report: held-out figures, split, counts, loss history, seconds.
    """
    config = config or CalibrationConfig()
    start = time.perf_counter()
    size = config.model.image_size
    frames, skipped = demo_frames(demos, dictionary, task, size)
    timing = {"demo_frames": round(time.perf_counter() - start, 1)}
    nm = FrameSet.empty(size)
    episodes = config.near_miss_episodes if config.hard_negatives else 0
    if episodes:
        task_id = progress.add_task("near-miss episodes", total=3 * episodes) if progress else None
        t0 = time.perf_counter()
        nm = near_miss_frames(
            task,
            dictionary,
            episodes,
            config.near_miss_frames,
            config.seed,
            image_size,
            size,
            (lambda: progress.advance(task_id)) if progress else None,
            scene_edits,
        )
        timing["near_miss"] = round(time.perf_counter() - t0, 1)
    evaluator, report = fit_evaluator(
        task, dictionary, frames, nm, config, progress, timing, start, epoch_state
    )
    report.update(demos=len(demos), demos_unsegmented=skipped)
    return evaluator, report


def fit_evaluator(
    task: str,
    dictionary,
    frames: FrameSet,
    near_miss: FrameSet,
    config: CalibrationConfig,
    progress=None,
    timing: dict | None = None,
    start: float | None = None,
    epoch_state: str | Path | None = None,
) -> tuple[CompactEvaluator, dict]:
    """Train a compact evaluator on labelled frames (any env's) and measure it held out.

    Demonstrations (``frames.group``) and near-miss episodes are split by group with
    :func:`split_groups`; ``config.model.num_views`` must match the frames' views.
    ``epoch_state``: see :func:`calibrate`. Returns the evaluator (its ``metadata`` is the
    report, ``resumed_at_epoch`` the epochs a rerun found committed) and the report.
    """
    start = time.perf_counter() if start is None else start
    timing = dict(timing or {})
    nm = near_miss
    if frames.images.shape[1] != config.model.num_views:
        raise ValueError(
            f"the frames have {frames.images.shape[1]} views but the evaluator reads "
            f"{config.model.num_views} (CompactConfig.num_views)"
        )
    texts = TextIndex.of(dictionary).texts
    held = split_groups(frames.group, config.holdout, config.seed)
    test_mask = np.isin(frames.group, list(held))
    nm_held = split_groups(nm.group, config.holdout, config.seed + 1)
    nm_test = np.isin(nm.group, list(nm_held))
    with torch.random.fork_rng():
        torch.manual_seed(config.seed)
        evaluator = CompactEvaluator(
            config.model,
            basis_texts=texts,
            task=task,
            fingerprint=dictionary_fingerprint(dictionary),
            instruction=dictionary.task_description,
        )
    evaluator.raw_text_embeddings([dictionary.task_description])
    train, nm_train = frames.subset(~test_mask), nm.subset(~nm_test)
    steps = config.epochs * max(1, math.ceil((len(train) + len(nm_train)) / config.batch_size))
    train_id = progress.add_task("training", total=steps) if progress else None
    t0 = time.perf_counter()
    commits = EpochState(Path(epoch_state)) if epoch_state is not None else None
    history = train_evaluator(
        evaluator,
        dictionary,
        train,
        nm_train,
        config,
        (lambda n, loss: progress.advance(train_id, n)) if progress else None,
        commits,
    )
    timing["train"] = round(time.perf_counter() - t0, 1)
    figures = heldout_figures(
        evaluator, dictionary, frames.subset(test_mask), nm.subset(nm_test), config.hard_negatives
    )
    report = {
        "task": task,
        "num_stages": dictionary.num_stages,
        "heldout_demos": sorted(held),
        "train_frames": int(len(train)),
        "near_miss_train_frames": int(len(nm_train)),
        "heldout": figures,
        "loss_history": history,
        "resumed_at_epoch": commits.resumed_at if commits is not None else 0,
        "seconds": round(time.perf_counter() - start, 1),
        "seconds_by_phase": timing,
        "config": {**asdict(config), "model": asdict(config.model)},
    }
    evaluator.metadata = report
    return evaluator, report
