"""The checkpoints folder of a run, and whether a bundle fits a run: the side of bundles that
``--resume``, pruning and ``init_from`` use (:mod:`~evovla_sb3.training.bundle` writes and
loads one bundle).

Example::

    from evovla_sb3.training.checkpoints import check_compatible, latest_bundle
    latest = latest_bundle("runs/evovla/checkpoints")     # runs/.../step_00024576 or None
    check_compatible(load_bundle(latest), config)         # BundleError if it does not fit
"""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

from evovla_sb3.fileio import other_process_alive
from evovla_sb3.training.bundle import META, Bundle, BundleError
from evovla_sb3.training.config import TrainConfig

__all__ = [
    "POLICY_FIELDS",
    "SHAPE_FIELDS",
    "check_compatible",
    "latest_bundle",
    "prune_bundles",
    "recover_partial",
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
        # renamed first: a kill during the deletion leaves no half-deleted bundle that still
        # has its bundle.json (recover_partial finishes the deletion)
        trash = path.with_name(f"{DELETING}{path.name}-{os.getpid()}")
        os.replace(path, trash)
        shutil.rmtree(trash, ignore_errors=True)
    return doomed


# the folders a bundle's commit (bundle._finish) and pruning leave while they work:
# .tmp-NAME-PID the new bundle (complete once it holds bundle.json), .old-NAME-PID the bundle it
# replaces, .del-NAME-PID a pruned one
NEW, OLD, DELETING = ".tmp-", ".old-", ".del-"


def _writer_alive(child: Path) -> bool:
    """Whether the process that named ``child`` (``...-PID``) is another live one."""
    return other_process_alive(child.name.rsplit("-", 1)[-1])


def recover_partial(folder: str | Path) -> list[Path]:
    """Settle what a killed bundle commit or pruning left in ``folder``; returns the folders
    it removed.

    A commit renames the old bundle aside (``.old-``) and the complete new one into place
    (``.tmp-``, complete once it holds ``bundle.json``): killed between the two renames, the
    bundle's name is missing and the new one is moved into place (else the old one back), so a
    kill leaves the previous bundle or the new one, never neither. Everything else of the kind
    (an unfinished ``.tmp-``, a replaced ``.old-``, a pruned ``.del-``) is deleted. Folders of a
    live process are left alone.
    """
    folder = Path(folder)
    if not folder.is_dir():
        return []
    removed = []
    for prefix in (NEW, OLD):  # the new bundle first, then the old one where none came
        for child in sorted(folder.iterdir()):
            if not child.name.startswith(prefix) or _writer_alive(child):
                continue
            name = child.name[len(prefix) :].rsplit("-", 1)[0]
            target = folder / name
            if name and not target.exists() and (child / META).is_file():
                os.replace(child, target)
    for child in folder.iterdir():
        if child.name.startswith((NEW, OLD, DELETING)) and not _writer_alive(child):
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
