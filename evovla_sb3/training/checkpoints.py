"""The checkpoints folder of a run, and whether a bundle fits a run: the side of bundles that
``--resume``, pruning and ``init_from`` use (:mod:`~evovla_sb3.training.bundle` writes and
loads one bundle).

Example::

    from evovla_sb3.training.checkpoints import check_compatible, latest_bundle
    latest = latest_bundle("runs/evovla/checkpoints")     # runs/.../step_00024576 or None
    check_compatible(load_bundle(latest), config)         # BundleError if it does not fit
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

from evovla_sb3.training.bundle import META, Bundle, BundleError
from evovla_sb3.training.config import TrainConfig

__all__ = [
    "POLICY_FIELDS",
    "SHAPE_FIELDS",
    "check_compatible",
    "clean_partial",
    "latest_bundle",
    "prune_bundles",
    "shape_diff",
]

STEP_DIR = re.compile(r"^step_(\d+)$")


def latest_bundle(checkpoints: str | Path) -> Path | None:
    """The complete bundle with the highest step under ``checkpoints`` (None if none)."""
    folder = Path(checkpoints)
    if not folder.is_dir():
        return None
    best, best_step = None, -1
    for child in folder.iterdir():
        match = STEP_DIR.match(child.name)
        if match and (child / META).is_file() and int(match.group(1)) > best_step:
            best, best_step = child, int(match.group(1))
    return best


def prune_bundles(checkpoints: str | Path, keep: int = 3) -> list[Path]:
    """Delete all but the ``keep`` highest-step complete bundles under ``checkpoints``, and
    the step-0 bundle: the BC clone PPO started from (``init_from`` of later studies)."""
    folder = Path(checkpoints)
    steps = []
    for child in folder.iterdir() if folder.is_dir() else []:
        match = STEP_DIR.match(child.name)
        if match and (child / META).is_file():
            steps.append((int(match.group(1)), child))
    doomed = [path for step, path in sorted(steps)[:-keep] if step > 0] if keep > 0 else []
    for path in doomed:
        shutil.rmtree(path, ignore_errors=True)
    return doomed


def clean_partial(checkpoints: str | Path) -> list[Path]:
    """Remove the temporary folders a killed :func:`save_bundle` left; returns them."""
    folder = Path(checkpoints)
    removed = []
    if folder.is_dir():
        for child in folder.iterdir():
            if child.name.startswith((".tmp-", ".old-")):
                shutil.rmtree(child, ignore_errors=True)
                removed.append(child)
    return removed


# the config fields that change what the policy sees or how it is built
SHAPE_FIELDS = (
    "task",
    "baseline",
    "image_size",
    "backbone",
    "features_dim",
    "ablations",
    "privileged",
    "policy_velocities",
)


#: the fields that fix the policy's architecture (its observation keys and sizes)
POLICY_FIELDS = tuple(k for k in SHAPE_FIELDS if k != "task")


def _shape_view(config: TrainConfig) -> dict:
    # the velocities field compares by its effect (unset resolves per mode)
    return {**config.to_dict(), "policy_velocities": config.reads_velocities}


def shape_diff(bundle: Bundle, config: TrainConfig, fields=SHAPE_FIELDS) -> dict[str, tuple]:
    """``{field: (bundle's value, config's value)}`` for the ``fields`` where they differ."""
    theirs, ours = _shape_view(bundle.config), _shape_view(config)
    return {k: (theirs.get(k), ours.get(k)) for k in fields if theirs.get(k) != ours.get(k)}


def check_compatible(bundle: Bundle, config: TrainConfig, where: str = "--resume") -> None:
    """Raise :class:`BundleError` if ``bundle`` cannot continue / serve ``config``."""
    theirs = bundle.config.to_dict()
    ours = config.to_dict()
    diff = shape_diff(bundle, config)
    if diff:
        detail = ", ".join(f"{k}: bundle {a!r} vs requested {b!r}" for k, (a, b) in diff.items())
        raise BundleError(
            f"{where}: checkpoint {bundle.path} does not fit this run ({detail}); use the "
            "same settings, or another --out folder for a new run"
        )
    if theirs["n_envs"] != ours["n_envs"]:
        raise BundleError(
            f"{where}: checkpoint {bundle.path} was trained with n_envs={theirs['n_envs']}, "
            f"this run asks n_envs={ours['n_envs']}; resume with the same n_envs"
        )
