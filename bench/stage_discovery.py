"""Data-engine figures: demo collection time and size, offline discovery, stage recall.

For each task and pacing (the regular expert, and ``--pacing random``), in one run: collect N
scripted demonstrations (or reuse a complete folder), report the wall time of the collection
and the folder's size on disk, discover a dictionary offline from them, and measure recall and
precision against the folder's evaluation-only ground truth (one-to-one Hungarian matching at
temporal IoU >= 0.5, pooled). The shipped dictionary's recall on the same folder is measured
beside it.

    python bench/stage_discovery.py --root /tmp/demos --episodes 50 [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from evovla_sb3.data.collect import collect_demos
from evovla_sb3.data.demos import Manifest
from evovla_sb3.envs import DISCOVERSE_L
from evovla_sb3.stages.pipeline import discover_folder, load_shipped_dictionary, recall_folder
from evovla_sb3.stages.qc import check_dictionary


def folder_size_mb(path: Path) -> float:
    out = subprocess.run(["du", "-sk", str(path)], capture_output=True, text=True, check=True)
    return int(out.stdout.split()[0]) / 1024


def measure(task: str, pacing: str, root: Path, episodes: int, console: Console) -> dict:
    folder = root / (task if pacing == "fixed" else f"{task}_{pacing}")
    existing = Manifest.read(folder) if folder.exists() else None
    start = time.perf_counter()
    collect_demos(task, episodes, folder, seed=0, pacing=pacing, console=console)
    seconds = time.perf_counter() - start
    reused = existing is not None and existing.complete
    dictionary = discover_folder(task, folder)
    own = recall_folder(task, dictionary, folder)
    shipped = recall_folder(task, load_shipped_dictionary(task), folder)
    return {
        "task": task,
        "pacing": pacing,
        "episodes": episodes,
        "collect_seconds": None if reused else round(seconds, 1),
        "size_mb": round(folder_size_mb(folder), 1),
        "discovered_stages": dictionary.num_stages,
        "gt_stages": own.num_gt_stages,
        "qc_clean": not check_dictionary(dictionary),
        "recall": own.recall,
        "precision": own.precision,
        "matched": own.matched,
        "gt_segments": own.gt_segments,
        "shipped_recall": shipped.recall,
        "shipped_precision": shipped.precision,
        "unmatched": own.unmatched_gt,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=Path("demos"))
    parser.add_argument("--episodes", type=int, default=50)
    tasks = list(DISCOVERSE_L)
    parser.add_argument("--tasks", nargs="+", default=tasks, choices=tasks)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    console = Console(stderr=True)
    rows = [
        measure(t, p, args.root, args.episodes, console)
        for t in args.tasks
        for p in ("fixed", "random")
    ]
    table = Table(title=f"Data engine: {args.episodes} demonstrations per task and pacing")
    for column in (
        "task",
        "pacing",
        "collect s",
        "size MB",
        "stages (GT)",
        "QC",
        "recall",
        "precision",
        "shipped recall",
    ):
        table.add_column(column, justify="right")
    for r in rows:
        table.add_row(
            r["task"],
            r["pacing"],
            "reused" if r["collect_seconds"] is None else f"{r['collect_seconds']:.0f}",
            f"{r['size_mb']:.0f}",
            f"{r['discovered_stages']} ({r['gt_stages']})",
            "clean" if r["qc_clean"] else "FAIL",
            f"{r['recall']:.3f} ({r['matched']}/{r['gt_segments']})",
            f"{r['precision']:.3f}",
            f"{r['shipped_recall']:.3f}",
        )
    Console().print(table)
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
