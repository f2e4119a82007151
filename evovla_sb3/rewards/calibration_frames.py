"""The calibration's frames: demonstration frames labelled by the discovered segmentation, and
near misses labelled as hard negatives of a stage (the labelling rules: :mod:`.calibration`).

Example::

    frames, unsegmented = demo_frames(demos, dictionary, "stack", size=64)
    near = near_miss_frames("stack", dictionary, 4, 16, seed=0, image_size=128, size=64)
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from evovla_sb3.data.collect import expert_demo
from evovla_sb3.data.demos import Demo
from evovla_sb3.envs import make_env, task_class
from evovla_sb3.envs.perturbations import NEAR_MISS_POLICIES
from evovla_sb3.rewards.compact import area_resize
from evovla_sb3.stages.offline import segment
from evovla_sb3.stages.pipeline import discovered_ends

__all__ = [
    "NEAR_MISS_SEED_OFFSET",
    "FrameSet",
    "demo_frames",
    "near_miss_frames",
    "resize_views",
    "segment_labels",
    "state_stage_map",
]

NEAR_MISS_SEED_OFFSET = 7_000_000  # near-miss episode seeds start here (+ 1000 * seed)


@dataclass
class FrameSet:
    """Frames at the evaluator's resolution with their stage labels.

    ``images`` is uint8 ``(n, 2, S, S, 3)``; ``stage`` the segment (demonstrations) or the stage
    whose hard negative the frame is (near misses); ``completion`` marks completion frames;
    ``group`` the demonstration or near-miss episode the frame comes from.
    """

    images: np.ndarray
    stage: np.ndarray
    completion: np.ndarray
    group: np.ndarray

    def __len__(self) -> int:
        return len(self.stage)

    def subset(self, mask: np.ndarray) -> FrameSet:
        return FrameSet(
            self.images[mask], self.stage[mask], self.completion[mask], self.group[mask]
        )

    @staticmethod
    def empty(size: int, views: int = 2) -> FrameSet:
        return FrameSet(
            np.zeros((0, views, size, size, 3), np.uint8),
            np.zeros(0, np.int64),
            np.zeros(0, bool),
            np.zeros(0, np.int64),
        )


def resize_views(images: np.ndarray, size: int) -> np.ndarray:
    """:func:`~evovla_sb3.rewards.compact.area_resize` of uint8 ``(n, V, H, W, 3)`` views."""
    arr = np.asarray(images)
    n, v, h, w, _ = arr.shape
    return area_resize(arr.reshape(n * v, h, w, 3), size).reshape(n, v, size, size, 3)


def segment_labels(ends: Sequence[int], num_obs: int) -> tuple[np.ndarray, np.ndarray]:
    """Per observation ``0..num_obs-1``: the latest stage completed (-1: none yet), and whether
    it is that stage's completion frame (module docstring)."""
    ends = np.asarray(ends, dtype=np.int64)
    actions = np.arange(num_obs) - 1  # observation i follows action i - 1
    stage = np.searchsorted(ends, actions, side="right") - 1
    return stage, np.isin(actions, ends)


def demo_frames(
    demos: Sequence[Demo], dictionary, task: str, size: int
) -> tuple[FrameSet, list[int]]:
    """Frames of the demonstrations labelled by the discovered segmentation; and the indices of
    demonstrations the dictionary could not segment (left out)."""
    ends_all = discovered_ends(dictionary, list(demos), task_class(task).object_names)
    parts, skipped = [], []
    for demo, ends in zip(demos, ends_all, strict=True):
        if ends is None:
            skipped.append(demo.index)
            continue
        obs = demo.observations
        images = np.stack([obs["image"], obs["wrist_image"]], axis=1)
        stage, completion = segment_labels(ends, len(images))
        group = np.full(len(images), demo.index, dtype=np.int64)
        parts.append(FrameSet(resize_views(images, size), stage, completion, group))
    if not parts:
        return FrameSet.empty(size), skipped
    return _concat(parts), skipped


def _concat(parts: list[FrameSet]) -> FrameSet:
    return FrameSet(
        *(np.concatenate([getattr(p, f) for p in parts]) for f in FrameSet.__annotations__)
    )


def state_stage_map(task: str, dictionary, seed: int) -> dict[str, int]:
    """Expert state name -> discovered stage, from a clean expert rollout of episode ``seed``.

    The rollout is segmented with the dictionary exactly as a demonstration is (proprio, object
    poses, actions; no ground truth); each state maps to the segment overlapping its steps most.
    Returns ``{}`` if the rollout cannot be segmented.
    """
    env = make_env(task, obs_mode="state")
    try:
        demo, names = expert_demo(env, seed)
    finally:
        env.close()
    ends = (
        segment(demo, dictionary.events, task_class(task).object_names)
        if dictionary.events
        else None
    )
    if ends is None:
        return {}
    seg = np.minimum(
        np.searchsorted(np.asarray(ends), np.arange(len(names)), side="left"), len(ends) - 1
    )
    out = {}
    for name in dict.fromkeys(names):
        steps = seg[np.asarray(names) == name]
        out[name] = int(np.bincount(steps).argmax())
    return out


def near_miss_frames(
    task: str,
    dictionary,
    episodes: int,
    frames_per_episode: int,
    seed: int,
    image_size: int,
    size: int,
    on_episode: Callable[[], None] | None = None,
    scene_edits: tuple = (),
) -> FrameSet:
    """Hard-negative frames from ``episodes`` episodes of each near-miss policy.

    Episode ``e`` of kind ``j`` uses seed ``NEAR_MISS_SEED_OFFSET + 1000 * seed + 3 * e + j``;
    frames are rendered at ``image_size`` (the demonstrations' size) and resized to ``size``,
    in a scene with the demonstrations' ``scene_edits`` (positives and negatives must differ
    in what happens, never in how the scene looks).
    """
    parts = []
    env = make_env(task, obs_mode="state", image_size=image_size, scene_edits=list(scene_edits))
    try:
        for e in range(episodes):
            for j, policy_cls in enumerate(NEAR_MISS_POLICIES.values()):
                ep_seed = NEAR_MISS_SEED_OFFSET + 1000 * seed + 3 * e + j
                mapping = state_stage_map(task, dictionary, ep_seed)
                obs, _ = env.reset(seed=ep_seed)
                policy = policy_cls()
                policy.reset(env, ep_seed)
                images, stages, seen = [], [], 0
                for _ in range(env.unwrapped.max_episode_steps):
                    obs, _, term, trunc, _ = env.step(policy.act(obs))
                    if trunc or term:
                        break
                    label = policy.near_miss
                    if label is None or label not in mapping:
                        continue
                    seen += 1
                    if seen % 2:  # every other labelled step: more variety per rendered frame
                        continue
                    base = env.unwrapped
                    images.append([base.render_camera("third_person"), base.render_camera("wrist")])
                    stages.append(mapping[label])
                    if len(images) >= frames_per_episode:
                        break
                if images:
                    n = len(images)
                    group = np.full(n, 3 * e + j, dtype=np.int64)
                    parts.append(
                        FrameSet(
                            resize_views(np.asarray(images), size),
                            np.asarray(stages),
                            np.zeros(n, bool),
                            group,
                        )
                    )
                if on_episode is not None:
                    on_episode()
    finally:
        env.close()
    return _concat(parts) if parts else FrameSet.empty(size)
