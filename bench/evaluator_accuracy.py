"""Held-out accuracy of the shipped compact evaluators, at 128 px (downsampled) and native 64 px.

For each task: fresh expert episodes (seeds never used in calibration) are rendered twice per
step, both cameras at 128x128 (the demonstrations' size, area-downsampled to 64 inside the
evaluator) and natively at 64x64 (what RL sees); the physics is the same, so the two rows score
the same frames. Frames are labelled by the discovered segmentation of the shipped dictionary
(never by ground truth). Near-miss frames come from the perturbation policies with fresh seeds.

Figures (see :func:`evovla_sb3.rewards.calibration.heldout_figures`): top-1 stage on completion
frames (argmax_k u_k; stages with identical triplets count as one) vs chance 1/K; u_k > 0.7 on
frames of segment k, u_(k+1) > 0.7 on frames of segment k, u_j > 0.7 on frames of other
segments; near misses where the hard negative beats the positive, and where u_k < 0.5.

Usage: ``python bench/evaluator_accuracy.py [--tasks stack jujube_cup] [--episodes 4]``; prints a
table to stderr and one JSON line per task to stdout.
"""

from __future__ import annotations

import os

# before torch loads (stable-baselines3 imports it): MUJOCO_GL for offscreen rendering, and
# passive OpenMP waiting, without which the reward models' small ops spin ~10x slower here
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from evovla_sb3.data.collect import expert_demo  # noqa: E402
from evovla_sb3.envs import make_env, task_class  # noqa: E402
from evovla_sb3.envs.perturbations import NEAR_MISS_POLICIES  # noqa: E402
from evovla_sb3.rewards.calibration import frame_scores, heldout_figures  # noqa: E402
from evovla_sb3.rewards.calibration_frames import (  # noqa: E402
    FrameSet,
    near_miss_frames,
    segment_labels,
)
from evovla_sb3.rewards.compact import CompactEvaluator, load_default_evaluator  # noqa: E402
from evovla_sb3.stages.offline import segment  # noqa: E402
from evovla_sb3.stages.pipeline import load_shipped_dictionary  # noqa: E402

BENCH_SEED = 900_000  # episode seeds of the held-out expert rollouts
NEAR_MISS_SEED = 77  # calibration seed slot of the held-out near misses (calibration uses 0)
FIGURES = (
    "top1_completion",
    "top1_completed",
    "none_above",
    "chance",
    "own_above",
    "next_above",
    "other_above",
    "near_miss_pos_vs_hn",
    "near_miss_below",
)


def expert_frames(task: str, dictionary, episodes: int) -> tuple[FrameSet, FrameSet, int]:
    """Held-out expert frames at 128 px and natively at 64 px (same steps); unsegmentable count."""
    env = make_env(task, obs_mode="state")
    names = task_class(task).object_names
    big, small, skipped = [], [], 0
    try:
        for e in range(episodes):
            seed = BENCH_SEED + e
            base = env.unwrapped
            views = {128: [], 64: []}

            def render(views=views, base=base):
                for size in views:
                    views[size].append(
                        [base.render_camera(c, (size, size)) for c in ("third_person", "wrist")]
                    )

            demo, _ = expert_demo(env, seed, index=e, after_step=render)
            n = len(demo.actions)
            ends = segment(demo, dictionary.events, names)
            if ends is None:
                skipped += 1
                continue
            stage, completion = segment_labels(ends, n + 1)
            group = np.full(n + 1, e)
            big.append(FrameSet(np.asarray(views[128]), stage, completion, group))
            small.append(FrameSet(np.asarray(views[64]), stage, completion, group))
    finally:
        env.close()

    def cat(parts):
        return FrameSet(
            *(np.concatenate([getattr(p, f) for p in parts]) for f in FrameSet.__annotations__)
        )

    return cat(big), cat(small), skipped


def near_miss_by_kind(evaluator, dictionary, nm: FrameSet) -> dict[str, float]:
    """Near-miss frames with u_k < 0.5, per perturbation (group = 3 * episode + kind)."""
    _, u = frame_scores(evaluator, dictionary, nm)
    below = u[np.arange(len(nm)), nm.stage] < 0.5
    kinds = nm.group % len(NEAR_MISS_POLICIES)
    return {
        name: float(below[kinds == j].mean()) if (kinds == j).any() else float("nan")
        for j, name in enumerate(NEAR_MISS_POLICIES)
    }


def bench_task(task: str, episodes: int, near_miss_episodes: int, evaluator=None) -> dict:
    start = time.perf_counter()
    evaluator = evaluator or load_default_evaluator(task)
    dictionary = load_shipped_dictionary(task)
    big, small, skipped = expert_frames(task, dictionary, episodes)
    # near misses rendered at 128 (kept at 128: the evaluator downsamples) and natively at 64
    nm_big = near_miss_frames(task, dictionary, near_miss_episodes, 24, NEAR_MISS_SEED, 128, 128)
    nm_small = near_miss_frames(task, dictionary, near_miss_episodes, 24, NEAR_MISS_SEED, 64, 64)
    return {
        "task": task,
        "num_stages": dictionary.num_stages,
        "episodes": episodes,
        "unsegmented": skipped,
        "frames": len(big),
        "near_miss_frames": len(nm_big),
        "downsampled_128": heldout_figures(evaluator, dictionary, big, nm_big),
        "native_64": heldout_figures(evaluator, dictionary, small, nm_small),
        "near_miss_below_by_kind_native_64": near_miss_by_kind(evaluator, dictionary, nm_small),
        "calibration_heldout": evaluator.metadata.get("heldout", {}),
        "seconds": round(time.perf_counter() - start, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["stack", "jujube_cup", "block_bridge"])
    parser.add_argument("--episodes", type=int, default=4, help="held-out expert episodes")
    parser.add_argument("--near-miss-episodes", type=int, default=2, help="per perturbation kind")
    parser.add_argument("--checkpoint", default=None, help="evaluate this file (one task) instead")
    args = parser.parse_args()
    console = Console(stderr=True)
    for task in args.tasks:
        evaluator = CompactEvaluator.load(args.checkpoint) if args.checkpoint else None
        episodes = max(1, args.episodes // 2) if task == "block_bridge" else args.episodes
        result = bench_task(task, episodes, args.near_miss_episodes, evaluator)
        table = Table(
            title=f"{task}: {result['num_stages']} stages, {result['frames']} held-out "
            f"frames, {result['near_miss_frames']} near misses"
        )
        table.add_column("figure")
        for column in ("128 -> 64", "native 64", "calibration held-out"):
            table.add_column(column, justify="right")
        for name in FIGURES:
            cells = [
                result[k].get(name, float("nan"))
                for k in ("downsampled_128", "native_64", "calibration_heldout")
            ]
            table.add_row(name, *(f"{c:.3f}" for c in cells))
        console.print(table)
        by_kind = result["near_miss_below_by_kind_native_64"]
        console.print(
            "near misses with u_k < 0.5 (native 64): "
            + ", ".join(f"{k} {v:.3f}" for k, v in by_kind.items())
        )
        print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
