"""Optional experiment tracking next to TensorBoard: ``evovla train --track wandb``.

Weights & Biases (the ``[track]`` extra) mirrors the run's TensorBoard logs (SB3's ``rollout/``
and ``train/`` scalars and ours) and records the resolved config and the report's figures as
the run's summary. It runs offline by default (``WANDB_MODE=offline``: the run is written to
``OUT/wandb/`` and ``wandb sync OUT/wandb/offline-run-*`` uploads it later); set
``WANDB_MODE=online`` (after ``wandb login``) to stream it.

Example::

    with tracking("wandb", config, out) as run:
        report = run_training(config, out)
        record_report(run, report)
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from evovla_sb3.extras import require

__all__ = ["PROJECT", "TRACKERS", "check_tracker", "record_report", "tracking"]

TRACKERS = ("none", "wandb")
#: the W&B project runs go to (``WANDB_PROJECT`` overrides it)
PROJECT = "evovla-sb3"


def check_tracker(kind: str | None):
    """The tracker's module (None for ``"none"``), or MissingExtraError naming the install."""
    if kind in (None, "none"):
        return None
    if kind not in TRACKERS:
        raise ValueError(f"--track {kind!r}; choose one of {', '.join(TRACKERS)}")
    return require("wandb", extra="track", feature="--track wandb")


@contextlib.contextmanager
def tracking(kind: str | None, config, out: str | Path) -> Iterator[Any]:
    """A tracker run around the training (None for ``"none"``), finished on the way out."""
    wandb = check_tracker(kind)
    if wandb is None:
        yield None
        return
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    run = wandb.init(
        project=os.environ.get("WANDB_PROJECT", PROJECT),
        name=out.name,
        dir=str(out),
        config=config.to_dict(),
        mode=os.environ.get("WANDB_MODE", "offline"),
        sync_tensorboard=True,  # before SB3 opens its SummaryWriter
    )
    try:
        yield run
    finally:
        run.finish()


def record_report(run, report: dict) -> None:
    """The report's headline figures as the tracker run's summary (nothing without a run)."""
    if run is None:
        return
    final, bc = report["final"], report.get("bc_only") or {}
    summary = {
        "final/success_rate": final["success_rate"],
        "final/hr": final["hr"],
        "bc_only/success_rate": bc.get("success_rate"),
        "steps": report["steps"],
        **{f"time/{k}": v for k, v in report["wall_time_s"].items()},
    }
    run.summary.update({k: v for k, v in summary.items() if v is not None})
