"""What a checkpoint bundle folder holds, and the checks of its files before anything loads.

:mod:`.bundle` writes and reads bundles; this module is its format: the file names, the errors,
and what :func:`~evovla_sb3.training.bundle.load_bundle` verifies first: ``bundle.json``'s fields
(:func:`check_meta`), every file's SHA-256 (:func:`verify_manifest`), that no file needs
unpickling (:func:`needs_pickle`), and the JSON files read through the loading layer
(:func:`read_member`, :func:`check_history`).
"""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import Any

from evovla_sb3.errors import EvoVLAError
from evovla_sb3.fileio import file_sha256
from evovla_sb3.loading import InputFileError, read_json
from evovla_sb3.training.safe_model import UnsafeFileError, check_model_file, weights_only_load

BUNDLE_FORMAT = "evovla-bundle-v2"
#: formats before safe bundles: their model.zip, rng.pt and shaping_state.pt hold pickles
LEGACY_FORMATS = ("evovla-bundle-v1",)
META = "bundle.json"
MODEL = "model.zip"
ANCHOR = "anchor_policy.pt"  # optional: the clone anchor's weights (tensors only)


class BundleError(EvoVLAError, ValueError):
    """A checkpoint bundle that is missing, incomplete, or does not fit the request."""


class UnsafeBundleError(BundleError):
    """A bundle file that would only load by unpickling objects (refused without trust)."""


class CorruptBundleError(BundleError):
    """A bundle file whose bytes differ from the SHA-256 in ``bundle.json``."""


class UnsafeBundleWarning(UserWarning):
    """A bundle loaded with ``trust_pickle``: some of its files were unpickled."""


def fix_hint(path: Path) -> str:
    return (
        f"If {path} comes from a source you trust, convert it once with `evovla bundle "
        f"upgrade {path}` (or pass --trust-pickle)"
    )


#: every file a bundle may hold (a name outside it is not ours: ``../x`` would read outside)
KNOWN_FILES = frozenset(
    {MODEL, ANCHOR, "train_config.json", "shaping_config.json", "dictionary.json",
     "evaluator.pt", "normalization.json", "shaping_state.pt", "rng.pt", "history.json"}
)  # fmt: skip
#: largest JSON file of a bundle read, in bytes (history.json grows ~0.5 kB per rollout)
MAX_JSON_BYTES = 50_000_000


def check_meta(meta: Any, meta_file: Path) -> dict:
    """``bundle.json``'s fields that loading relies on, typed (:class:`CorruptBundleError`)."""

    def bad(key: str, problem: str) -> CorruptBundleError:
        return CorruptBundleError(
            f"{meta_file}: {key} {problem}; the bundle is damaged: copy it again or use "
            "another checkpoint"
        )

    if not isinstance(meta, dict):
        raise bad("<json>", "must be an object")
    files = meta.get("files")
    if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
        raise bad("files", "must list the bundle's file names")
    strange = sorted(set(files) - KNOWN_FILES)
    if strange:
        raise bad("files", f"names {strange[0][:60]!r}, which is no bundle file")
    needed = KNOWN_FILES - {ANCHOR}
    if not needed <= set(files):
        raise bad("files", f"lacks {sorted(needed - set(files))}")
    for key, kind, ok in (
        ("task", "a task name", lambda v: isinstance(v, str) and len(v) < 200),
        ("step", "an integer >= 0", lambda v: type(v) is int and v >= 0),
        ("algorithm", "'DualValuePPO' or 'PPO'", lambda v: v in ("DualValuePPO", "PPO")),
        ("baseline", "a baseline name", lambda v: v is None or isinstance(v, str)),
        ("policy", "an object", lambda v: isinstance(v, dict)),
        ("model_objects", "an object", lambda v: v is None or isinstance(v, dict)),
        ("hr_stage_map", "an object of stage indices", _stage_map_ok),
        ("demos_dir", "a folder", lambda v: v is None or isinstance(v, str)),
    ):
        if key in meta and not ok(meta[key]):
            raise bad(key, f"= {meta[key]!r:.60} must be {kind}")
    for key in ("task", "step", "algorithm"):
        if key not in meta:
            raise bad(key, "is missing")
    return meta


def _stage_map_ok(value: Any) -> bool:
    if value is None:
        return True
    try:
        return isinstance(value, dict) and all(
            int(k) >= 0 and type(v) is int and v >= 0 for k, v in value.items()
        )
    except ValueError:
        return False


def read_member(path: Path, name: str) -> Any:
    """The JSON file ``name`` of the bundle ``path`` (:class:`CorruptBundleError` if bad)."""
    try:
        return read_json(path / name, MAX_JSON_BYTES)
    except InputFileError as err:
        raise CorruptBundleError(f"{err}; use another checkpoint") from err


def _number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _history_ok(history: Any) -> bool:
    if not isinstance(history, dict):
        return False
    evals, rollouts = history.get("evals", []), history.get("rollouts", [])
    phases, bc = history.get("phases", {}), history.get("bc", {})
    if not (isinstance(evals, list) and isinstance(rollouts, list)):
        return False
    if not (isinstance(phases, dict) and isinstance(bc, dict)):
        return False
    evals_ok = all(
        isinstance(e, dict) and type(e.get("step")) is int and _number(e.get("success_rate"))
        for e in evals
    )
    return (
        evals_ok
        and all(isinstance(r, dict) for r in rollouts)
        and all(_number(v) for v in phases.values())
    )


def check_history(history: Any, where: Path) -> dict:
    """The training history as resume and the reports read it (:class:`CorruptBundleError`)."""
    if not _history_ok(history):
        raise CorruptBundleError(
            f"{where}: not a training history (evals: [{{step, success_rate}}], rollouts, "
            "phases, bc); use another checkpoint"
        )
    return history


def verify_manifest(path: Path, meta: dict) -> None:
    """Every listed file's SHA-256 as ``bundle.json`` records it (:class:`CorruptBundleError`)."""
    manifest = meta.get("sha256")
    if not isinstance(manifest, dict) or set(manifest) != set(meta["files"]):
        raise CorruptBundleError(
            f"{path / META}: its SHA-256 manifest does not list every file; the bundle is "
            "damaged: copy it again or use another checkpoint"
        )
    for name in meta["files"]:
        if file_sha256(path / name) != manifest[name]:
            raise CorruptBundleError(
                f"{path / name}: its SHA-256 differs from the one in {META} (a truncated or "
                "corrupted copy); copy the bundle again or use another checkpoint"
            )


def needs_pickle(path: Path, meta: dict) -> list[tuple[str, str]]:
    """``[(file, refusal)]`` for the files that would only load by unpickling (nothing of them
    is unpickled here)."""
    found = []
    for name in meta["files"]:
        file = path / name
        try:
            if name.endswith(".pt"):
                weights_only_load(file, fix=fix_hint(path))
            elif name == MODEL:
                check_model_file(file, fix_hint(path))
        except UnsafeFileError as err:
            found.append((name, str(err)))
        except (zipfile.BadZipFile, KeyError, RuntimeError, OSError, EOFError, ValueError) as err:
            raise BundleError(f"{file} is damaged ({err}); use another checkpoint") from err
    return found
