"""Calibrate a compact evaluator for any env from its demonstrations (no task, no near misses).

The same loss, split and held-out figures as the built-in tasks' calibration
(:mod:`evovla_sb3.rewards.calibration`): frames labelled by the discovered segmentation with
completion semantics (:func:`~evovla_sb3.rewards.calibration_frames.segment_labels`), here from an
env's recorded frames (:class:`~evovla_sb3.data.env_demos.EnvDemo`, any number of views) and
segmented by :func:`evovla_sb3.stages.pose_events.segment_env`. Near-miss frames are not
rendered (we cannot script near misses of an env we do not know): the hard-negative texts stay
in the cross-entropy, so the evaluator still learns to rank each stage's positive over its hard
negative on the demonstrations' frames, but nothing shows it a real near miss, and the held-out
``near_miss_*`` figures are absent.

Example::

    from evovla_sb3.rewards.env_calibration import calibrate_env
    evaluator, report = calibrate_env(load_env_demos("demos/pusher"), dictionary)
    evaluator.save("pusher_evaluator.pt")
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from evovla_sb3.rewards.calibration import CalibrationConfig, fit_evaluator
from evovla_sb3.rewards.calibration_frames import FrameSet, resize_views, segment_labels
from evovla_sb3.stages.pose_events import segment_env

__all__ = ["MIN_OPTIMIZER_STEPS", "calibrate_env", "env_demo_frames", "env_discovered_ends"]

#: fewest optimizer steps of a calibration: ``epochs`` is raised to reach them. Measured on 20
#: Pusher demonstrations (1,400 training frames, 11 steps per epoch): the default 12 epochs
#: (132 steps) left the evaluator constant (``u = (0.40, 0.83, 0.04)`` on every frame, loss
#: 1.03); 60 epochs (660 steps) separated the stages (loss 0.28, held-out ``own_above`` 0.68,
#: ``none_above`` 0.04). The tasks' folders have ~10x the frames, so 12 epochs reach it there.
MIN_OPTIMIZER_STEPS = 600


def env_discovered_ends(dictionary, demos: Sequence) -> list[list[int] | None]:
    """Per demonstration, the last step of each stage (None where it cannot be segmented)."""
    if dictionary.events is None:
        keys = [f"episode_{d.index:04d}" for d in demos]
        return [dictionary.boundaries.get(k) for k in keys]
    return [segment_env(demo, dictionary.events) for demo in demos]


def env_demo_frames(demos: Sequence, dictionary, size: int) -> tuple[FrameSet, list[int]]:
    """The demonstrations' frames labelled by the discovered segmentation, and the indices of
    those left out: the dictionary could not segment them, or they never succeed."""
    parts, skipped = [], []
    for demo, ends in zip(demos, env_discovered_ends(dictionary, demos), strict=True):
        if ends is None or not demo.success.any():  # a failed demo's end is not "done"
            skipped.append(demo.index)
            continue
        stage, completion = segment_labels(ends, len(demo.frames))
        group = np.full(len(demo.frames), demo.index, dtype=np.int64)
        parts.append(FrameSet(resize_views(demo.frames, size), stage, completion, group))
    if not parts:
        views = demos[0].frames.shape[1] if demos else 1
        return FrameSet.empty(size, views), skipped
    return (
        FrameSet(
            *(np.concatenate([getattr(p, f) for p in parts]) for f in FrameSet.__annotations__)
        ),
        skipped,
    )


NEGATIVE_GROUP = 1_000_000  # group ids of negative episodes start here (apart from demos')


def _with_negatives(frames: FrameSet, negatives: Sequence, size: int) -> FrameSet:
    """``frames`` plus every frame of ``negatives`` labelled -1 (nothing completed)."""
    parts = [frames]
    for i, demo in enumerate(negatives):
        n = len(demo.frames)
        parts.append(
            FrameSet(
                resize_views(demo.frames, size),
                np.full(n, -1, np.int64),
                np.zeros(n, bool),
                np.full(n, NEGATIVE_GROUP + i, np.int64),
            )
        )
    return FrameSet(
        *(np.concatenate([getattr(p, f) for p in parts]) for f in FrameSet.__annotations__)
    )


def calibrate_env(
    demos: Sequence,
    dictionary,
    config: CalibrationConfig | None = None,
    progress=None,
    min_steps: int = MIN_OPTIMIZER_STEPS,
    negatives: Sequence = (),
    epoch_state=None,
):
    """Train a compact evaluator for ``dictionary`` on an env's demonstrations.

    Args:
        demos: :func:`evovla_sb3.data.env_demos.load_env_demos` output.
        dictionary: the stage dictionary (from :func:`~evovla_sb3.stages.pose_events.
            discover_env`, or one with ``boundaries`` for these demonstrations).
        config: hyper-parameters (``model.num_views`` is set from the frames; near-miss
            settings are ignored).
        negatives: demonstrations of behaviour that completes no stage (e.g. uniform random
            actions, :func:`~evovla_sb3.data.env_demos.uniform_random`): every frame is labelled
            "nothing completed yet", so each stage's score is trained low on it. Measured on
            Pusher (``bench/pusher_reward_probe.py``, 6 held-out episodes each): without them
            uniform random torques advanced the tracker past the approach in 5 of 6 episodes
            without moving the cylinder; with 10 uniform-random episodes, in 1 of 6 (Gaussian
            torques: 5 -> 0; docs/any_env.md).
        min_steps: ``config.epochs`` is raised until training takes this many optimizer
            steps (default :data:`MIN_OPTIMIZER_STEPS`; 0 keeps the epochs as given); the
            report's ``config.epochs`` says how many ran.
        progress: optional ``rich.progress.Progress``.
        epoch_state: a file the training state is committed to after each epoch, continued by
            a rerun on the same inputs (:func:`~evovla_sb3.rewards.calibration.calibrate`).

    Returns the evaluator (task name = the dictionary's) and its report.

    Raises:
        ValueError: no demonstration could be segmented by the dictionary.
    """
    if not demos:
        raise ValueError("calibrate_env needs at least one demonstration")
    config = config or CalibrationConfig()
    views = int(demos[0].frames.shape[1])
    config = replace(config, model=replace(config.model, num_views=views), near_miss_episodes=0)
    start = time.perf_counter()
    frames, skipped = env_demo_frames(demos, dictionary, config.model.image_size)
    if len(negatives):
        frames = _with_negatives(frames, negatives, config.model.image_size)
    if not len(frames):
        raise ValueError(
            f"the dictionary segments none of the {len(demos)} demonstrations; rediscover it "
            "from these demonstrations (`evovla stages discover --env ...`)"
        )
    timing = {"demo_frames": round(time.perf_counter() - start, 1)}
    steps_per_epoch = math.ceil(len(frames) * (1 - config.holdout) / config.batch_size)
    config = replace(
        config, epochs=max(config.epochs, math.ceil(min_steps / max(steps_per_epoch, 1)))
    )
    near_miss = FrameSet.empty(config.model.image_size, views)
    evaluator, report = fit_evaluator(
        dictionary.task_name,
        dictionary,
        frames,
        near_miss,
        config,
        progress,
        timing,
        start,
        epoch_state,
    )
    report.update(
        demos=len(demos),
        demos_unsegmented=skipped,
        negative_episodes=len(negatives),
        near_misses="none (any env)",
    )
    return evaluator, report
