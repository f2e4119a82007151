"""Checksums of a demonstration folder: written when a collection completes, checked on open.

``DIR/checksums.json`` holds the SHA-256 and size of every file of the folder (the manifest,
the Minari dataset's ``metadata.json`` and HDF5 file, the videos, ``eval_only/``) and, because
Minari keeps every episode in that one HDF5 file, a digest of each episode's data in it
(:mod:`evovla_sb3.data.hdf5_digest`), keyed by the episode's index::

    {"format": "evovla-demos-checksums-v1", "algorithm": "sha256",
     "files": {"manifest.json": {"sha256": "...", "bytes": 222}, ...},
     "episodes": {"file": "evovla/stack/expert-v0/data/main_data.hdf5",
                  "sha256": {"0": "...", "1": "..."}}}

Both collectors write it atomically just before they mark the manifest complete (the manifest's
final text is hashed), so every complete folder they write carries it. ``stats.json`` (written
later by ``evovla demos stats``), the collection's ``.lock`` and the file itself are not listed.

On open (:func:`check_dataset`, called by the one opener of a folder's dataset,
:func:`evovla_sb3.data.demos.open_dataset`), the manifest and the dataset's files are hashed, the
HDF5 file before h5py or Minari opens it: a damaged file can crash the process that opens it.
Only when the HDF5 file differs are its episodes checked, in a child process
(:func:`episode_digests_isolated`), to name the corrupted ones; the loader then raises one
:class:`~evovla_sb3.data.demos.CorruptDemosError` (the file, the episodes, the fix) or, with
``skip_corrupt``, warns and reads the intact episodes. A folder without ``checksums.json``
(written before this) warns and loads; ``evovla demos verify DIR --write`` records its present
state. :func:`verify_folder` checks every file (``evovla demos verify DIR``).

Cost: one pass of SHA-256 over the folder's dataset per open (measured in docs/data.md).
"""

from __future__ import annotations

import hashlib
import json
import re
import signal
import subprocess
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

from evovla_sb3.data.layout import (
    EVAL_ONLY,
    MANIFEST,
    CorruptDemosError,
    DemosError,
    DemosWarning,
    Manifest,
    dataset_path,
    read_manifest,
)
from evovla_sb3.fileio import atomic_write_text, file_sha256
from evovla_sb3.loading import InputFileError, read_json

__all__ = [
    "CHECKSUMS",
    "FolderReport",
    "check_dataset",
    "check_files",
    "episode_digests_isolated",
    "hdf5_file",
    "read_checksums",
    "record_checksums",
    "verify_folder",
    "write_checksums",
]

CHECKSUMS = "checksums.json"
FORMAT = "evovla-demos-checksums-v1"
#: top-level files not checksummed: this file, a collection's lock, and what commands write into
#: a complete folder later (``evovla demos stats``)
UNCHECKED = frozenset({CHECKSUMS, ".lock", "stats.json"})
#: largest checksums file read, in bytes (~150 bytes per file and per episode)
MAX_CHECKSUMS_BYTES = 20_000_000
_HEX = re.compile(r"[0-9a-f]{64}")


# ------------------------------------------------------------------------------ hashing


def hdf5_file(root: str | Path, manifest: Manifest) -> Path:
    """The HDF5 file of the folder's Minari dataset (Minari names it ``main_data.hdf5``)."""
    return dataset_path(root, manifest) / "data" / "main_data.hdf5"


def _folder_files(root: Path) -> list[str]:
    """The folder's files as relative POSIX paths: regular files, not links, none below a
    hidden folder (staging) or hidden itself (temporary files), none of :data:`UNCHECKED`."""
    out = []
    for path in root.rglob("*"):
        rel = path.relative_to(root)
        if any(part.startswith(".") for part in rel.parts) or str(rel) in UNCHECKED:
            continue
        if path.is_file() and not path.is_symlink():
            out.append(rel.as_posix())
    return sorted(out)


def _hdf5_episodes(path: Path) -> dict[str, str]:
    """Per-episode digests of an HDF5 file this process has just written (so trusted)."""
    from evovla_sb3.data.hdf5_digest import episode_digests

    result = episode_digests(str(path))
    problem = result["error"] or next(iter(result["errors"].values()), None)
    if problem:
        raise DemosError(f"{path} does not read back after it was written ({problem})")
    return result["episodes"]


def write_checksums(
    root: str | Path,
    manifest: Manifest,
    manifest_text: str | None = None,
    episodes: dict[str, str] | None = None,
) -> Path:
    """Write ``root/checksums.json`` (atomically) for the folder's present files.

    ``manifest_text``: the manifest's final content, hashed in place of the file on disk (the
    collectors write checksums before they mark the manifest complete); None hashes the file.
    ``episodes``: the HDF5 file's episode digests when the caller has them already (None: read
    them here, from a file this process has just written).
    """
    root = Path(root).expanduser().resolve()
    files = {}
    for rel in _folder_files(root):
        if rel == MANIFEST and manifest_text is not None:
            continue
        path = root / rel
        files[rel] = {"sha256": file_sha256(path), "bytes": path.stat().st_size}
    if manifest_text is not None:
        data = manifest_text.encode()
        files[MANIFEST] = {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}
    h5 = hdf5_file(root, manifest)
    content = {
        "format": FORMAT,
        "algorithm": "sha256",
        "files": dict(sorted(files.items())),
        "episodes": {
            "file": h5.relative_to(root).as_posix(),
            "sha256": _hdf5_episodes(h5) if episodes is None else episodes,
        },
    }
    return atomic_write_text(root / CHECKSUMS, json.dumps(content, indent=1) + "\n")


def record_checksums(root: str | Path) -> Path:
    """Write checksums for a complete folder written before them (``evovla demos verify
    --write``): its episodes are read once, in a child process, and a folder whose HDF5 file
    does not read is refused rather than recorded as it is. Returns the checksums file.

    Raises :class:`DemosError`: not a complete folder, checksums already there, or damage.
    """
    root = Path(root)
    manifest = read_manifest(root)
    if read_checksums(root) is not None:
        raise DemosError(
            f"{root} already carries {CHECKSUMS}; verify it with `evovla demos verify {root}` "
            "(--write records checksums only for a folder written before them)"
        )
    path = hdf5_file(root, manifest)
    found = episode_digests_isolated(path) if path.is_file() else {"error": "it is missing"}
    problem = found["error"] or next(iter(found["errors"].items()), None)
    if problem:
        raise CorruptDemosError(
            f"{path} cannot be read ({problem}); checksums would record a damaged folder: "
            f"delete {root} and collect it again",
            path,
        )
    return write_checksums(root, manifest, episodes=found["episodes"])


# ------------------------------------------------------------------------------ reading


def _bad_checksums(path: Path, why: str) -> CorruptDemosError:
    return CorruptDemosError(
        f"{path} is not a valid checksums file ({why}), so the folder cannot be verified; "
        "delete the folder and collect it again (or delete the file to load it unverified)",
        path,
    )


def _safe_rel(rel) -> bool:
    if not isinstance(rel, str) or not rel or "\\" in rel:
        return False
    path = PurePosixPath(rel)
    return not path.is_absolute() and ".." not in path.parts


def read_checksums(root: str | Path) -> dict | None:
    """The folder's checksums, validated; None when it has none (written before them).

    Raises :class:`CorruptDemosError` for a file that is not a valid checksums file.
    """
    path = Path(root) / CHECKSUMS
    if not path.is_file():
        return None
    try:
        data = read_json(path, MAX_CHECKSUMS_BYTES)
    except InputFileError as err:
        raise _bad_checksums(path, err.problem) from err
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise _bad_checksums(path, f"format is not {FORMAT!r}")
    files, episodes = data.get("files"), data.get("episodes")
    if not isinstance(files, dict) or not isinstance(episodes, dict):
        raise _bad_checksums(path, "'files' or 'episodes' is missing")
    for rel, entry in files.items():
        if not _safe_rel(rel) or not isinstance(entry, dict):
            raise _bad_checksums(path, f"bad entry {rel!r}")
        digest, size = entry.get("sha256"), entry.get("bytes")
        if not (isinstance(digest, str) and _HEX.fullmatch(digest)):
            raise _bad_checksums(path, f"{rel}: sha256 is not 64 hex digits")
        if isinstance(size, bool) or not isinstance(size, int) or size < 0:
            raise _bad_checksums(path, f"{rel}: bytes is not a size")
    digests = episodes.get("sha256")
    if not _safe_rel(episodes.get("file")) or episodes["file"] not in files:
        raise _bad_checksums(path, "episodes.file is not one of its files")
    if not isinstance(digests, dict) or not all(
        isinstance(k, str) and k.isdigit() and isinstance(v, str) and _HEX.fullmatch(v)
        for k, v in digests.items()
    ):
        raise _bad_checksums(path, "episodes.sha256 is not {index: 64 hex digits}")
    return data


def _warn_unverified(root: Path) -> None:
    warnings.warn(
        f"{root} carries no {CHECKSUMS}: it was written before demonstration folders were "
        "checksummed, so it loads unverified; record its present state with "
        f"`evovla demos verify {root} --write`",
        DemosWarning,
        stacklevel=3,
    )


# ------------------------------------------------------------------------------ findings


@dataclass
class Finding:
    """The state of one file (``name``: its relative path) or one episode (its index)."""

    name: str
    status: str  # ok | changed | truncated | missing | not checksummed | corrupt | unreadable
    detail: str = ""

    @property
    def problem(self) -> bool:
        return self.status not in ("ok", "not checksummed")

    def to_json(self) -> dict:
        return {"name": self.name, "status": self.status, "detail": self.detail}


def _check_file(root: Path, rel: str, entry: dict) -> Finding:
    """Size first (a truncated file needs no hashing), then SHA-256."""
    path = root / rel
    if not path.is_file():
        return Finding(rel, "missing", "the file is gone")
    size = path.stat().st_size
    if size != entry["bytes"]:
        status = "truncated" if size < entry["bytes"] else "changed"
        return Finding(rel, status, f"{size:,} of {entry['bytes']:,} bytes")
    if file_sha256(path) != entry["sha256"]:
        return Finding(rel, "changed", "SHA-256 differs")
    return Finding(rel, "ok")


def episode_digests_isolated(path: Path, timeout: float | None = None) -> dict:
    """:func:`evovla_sb3.data.hdf5_digest.episode_digests` of ``path`` in a child process, so
    that a file that crashes h5py crashes only the child: ``error`` then says so."""
    script = Path(__file__).with_name("hdf5_digest.py")
    # by its path, without the package: neither the working directory ('' of -c) nor the
    # script's folder on sys.path; the environment (PYTHONPATH: where h5py is) as it is
    run = (
        "import runpy, sys; sys.path.pop(0); sys.argv = sys.argv[1:]; "
        "runpy.run_path(sys.argv[0], run_name='__main__')"
    )
    if timeout is None:  # generous: the child reads the whole file (~100 MB/s here)
        timeout = 120 + path.stat().st_size / 10e6
    failed = {"episodes": {}, "errors": {}}
    try:
        proc = subprocess.run(
            [sys.executable, "-c", run, str(script), str(path)],
            capture_output=True,
            text=True,
            timeout=timeout,
        )
    except subprocess.TimeoutExpired:
        return {**failed, "error": f"the HDF5 reader did not finish in {timeout:.0f} s"}
    if proc.returncode < 0:
        name = signal.Signals(-proc.returncode).name
        return {**failed, "error": f"the HDF5 reader crashed on it ({name})"}
    try:
        result = json.loads(proc.stdout.strip().splitlines()[-1])
    except (IndexError, ValueError):
        result = None
    if not (isinstance(result, dict) and {"episodes", "errors", "error"} <= set(result)):
        tail = (proc.stderr.strip().splitlines() or ["no output"])[-1][:200]
        return {**failed, "error": f"the HDF5 reader failed (exit {proc.returncode}: {tail})"}
    return result


def _check_episodes(path: Path, expected: dict[str, str]) -> list[Finding]:
    """Per-episode findings of an HDF5 file that differs from its checksum."""
    if path.is_file():
        found = episode_digests_isolated(path)
    else:
        found = {"episodes": {}, "errors": {}, "error": "the file is gone"}
    if found["error"]:
        return [Finding(i, "unreadable", found["error"]) for i in sorted(expected, key=int)]
    out = []
    for index in sorted(expected, key=int):
        if index in found["errors"]:
            out.append(Finding(index, "unreadable", found["errors"][index]))
        elif index not in found["episodes"]:
            out.append(Finding(index, "missing", "no such episode in the file"))
        elif found["episodes"][index] != expected[index]:
            out.append(Finding(index, "corrupt", "its data differs from its checksum"))
        else:
            out.append(Finding(index, "ok"))
    return out


@dataclass
class FolderReport:
    """What :func:`verify_folder` found: one finding per file and, when the HDF5 file differs
    from its checksum, per episode (else every episode is ok: the file matches)."""

    root: Path
    files: list[Finding]
    episodes: list[Finding]
    dataset_file: str
    episodes_checked: bool = False  # whether the episodes were read (the file differed)
    notes: list[str] = field(default_factory=list)

    @property
    def problems(self) -> list[Finding]:
        return [f for f in self.files + self.episodes if f.problem]

    @property
    def corrupt_episodes(self) -> list[int]:
        return [int(f.name) for f in self.episodes if f.problem]

    def to_json(self) -> dict:
        return {
            "demos": str(self.root),
            "clean": not self.problems,
            "dataset_file": self.dataset_file,
            "episodes_checked": self.episodes_checked,
            "corrupt_episodes": self.corrupt_episodes,
            "files": [f.to_json() for f in self.files],
            "episodes": [f.to_json() for f in self.episodes],
        }


def verify_folder(root: str | Path) -> FolderReport:
    """Check every file of a demonstration folder against its checksums (and, when the HDF5
    file differs, every episode in it, in a child process).

    Raises :class:`DemosError` when the folder cannot be verified: missing, not a complete
    demonstration folder, or without checksums (written before them).
    """
    root = Path(root)
    sums = read_checksums(root) if root.is_dir() else None
    if sums is None:
        read_manifest(root)  # the folder's own error: missing, not a folder, unfinished
        raise DemosError(
            f"{root} carries no {CHECKSUMS}: it was written before demonstration folders were "
            f"checksummed; record its present state with `evovla demos verify {root} --write`"
        )
    files = [_check_file(root, rel, entry) for rel, entry in sorted(sums["files"].items())]
    listed = set(sums["files"])
    files += [Finding(rel, "not checksummed") for rel in _folder_files(root) if rel not in listed]
    h5 = sums["episodes"]["file"]
    expected = sums["episodes"]["sha256"]
    h5_finding = next(f for f in files if f.name == h5)
    if h5_finding.problem:
        episodes = _check_episodes(root / h5, expected)
        checked = True
    else:
        episodes = [Finding(i, "ok") for i in sorted(expected, key=int)]
        checked = False
    report = FolderReport(root, files, episodes, h5, checked)
    if h5_finding.problem and not report.corrupt_episodes:
        report.notes.append(
            f"{h5} differs from its checksum outside the episodes' data; every episode's data "
            "matches its own checksum, so the folder still loads"
        )
    return report


# ------------------------------------------------------------------------------ on open


def _recollect(root: Path, manifest: Manifest) -> str:
    """The fix for a damaged folder: the command that collects it again."""
    if manifest.scene:  # scene edits have no flag: the code that collected it knows them
        return f"delete {root} and collect it again as it was made (scene edits {manifest.scene})"
    if manifest.kind == "task":
        source = f"--task {manifest.task} --pacing {manifest.pacing}"
    else:
        policy = "" if manifest.pacing == "expert" else f" --policy MODULE:{manifest.pacing}"
        source = f"--env {manifest.task}{policy}"
    return (
        f"delete {root} and collect it again (`evovla demos collect {source} --episodes "
        f"{manifest.episodes} --seed {manifest.seed} --image-size {manifest.image_size} "
        f"--out {root}`)"
    )


def _indices(episodes: list[int]) -> str:
    shown = ", ".join(str(i) for i in episodes[:10])
    return shown + (f" and {len(episodes) - 10} more" if len(episodes) > 10 else "")


def check_files(root: str | Path, paths) -> None:
    """Check ``paths`` (files of the folder, e.g. ``eval_only/`` ground truth) against the
    folder's checksums; a folder without checksums warns. Files the checksums do not list pass.

    Raises :class:`CorruptDemosError` naming the first file that differs.
    """
    root = Path(root)
    sums = read_checksums(root)
    if sums is None:
        _warn_unverified(root)
        return
    for path in paths:
        rel = Path(path).relative_to(root).as_posix()
        entry = sums["files"].get(rel)
        if entry is None:
            continue
        finding = _check_file(root, rel, entry)
        if finding.problem:
            fix = (
                "it is ground truth, read only for evaluation"
                if rel.startswith(EVAL_ONLY + "/")
                else "the folder is damaged"
            )
            raise CorruptDemosError(
                f"{root / rel}: {finding.status} ({finding.detail}); {fix}: delete {root} and "
                "collect it again",
                root / rel,
            )


def check_dataset(
    root: str | Path, manifest: Manifest, skip_corrupt: bool = False
) -> list[int] | None:
    """Check the files a loader of the folder's dataset reads (the manifest, the Minari
    dataset's ``metadata.json`` and HDF5 file) before anything opens them.

    Returns None when all episodes are to be read (they match, or the folder has no checksums:
    a :class:`DemosWarning`), else the intact episodes' indices (``skip_corrupt``: the others are
    named in a :class:`DemosWarning`).

    Raises:
        CorruptDemosError: a file differs from its checksum; for the HDF5 file, one or more
            episodes do (named by index) and ``skip_corrupt`` is False, or none is intact.
    """
    root = Path(root)
    sums = read_checksums(root)
    if sums is None:
        _warn_unverified(root)
        return None
    h5 = sums["episodes"]["file"]
    dataset = dataset_path(root, manifest).relative_to(root.expanduser().resolve()).as_posix()
    # the manifest first (it names the dataset), then the dataset's small files, then the HDF5
    small = [MANIFEST] if MANIFEST in sums["files"] else []
    small += sorted(r for r in sums["files"] if r.startswith(dataset + "/") and r != h5)
    for rel in small:
        finding = _check_file(root, rel, sums["files"][rel])
        if finding.problem:
            raise CorruptDemosError(
                f"{root / rel}: {finding.status} ({finding.detail}); {_recollect(root, manifest)}",
                root / rel,
            )
    if not h5.startswith(dataset + "/"):
        raise _bad_checksums(root / CHECKSUMS, f"{h5} is not in the dataset {dataset}")
    finding = _check_file(root, h5, sums["files"][h5])
    return _damaged_hdf5(root, manifest, sums, finding, skip_corrupt) if finding.problem else None


def _damaged_hdf5(
    root: Path, manifest: Manifest, sums: dict, finding: Finding, skip_corrupt: bool
) -> list[int] | None:
    path = root / finding.name
    expected = sums["episodes"]["sha256"]
    episodes = _check_episodes(path, expected)
    bad = [int(f.name) for f in episodes if f.problem]
    good = [int(f.name) for f in episodes if not f.problem]
    if not bad:  # damage outside the data every episode is read from: nothing is lost
        warnings.warn(
            f"{path} differs from its checksum ({finding.detail}) outside the episodes' data; "
            f"every episode's data matches its own checksum, so it loads; "
            f"`evovla demos verify {root}` shows the file",
            DemosWarning,
            stacklevel=4,
        )
        return None
    unreadable = [f for f in episodes if f.status == "unreadable"]
    if not good:
        why = unreadable[0].detail if unreadable else "every episode's data differs"
        raise CorruptDemosError(
            f"{path}: {finding.status} ({finding.detail}); no episode can be used ({why}); "
            f"{_recollect(root, manifest)}",
            path,
            bad,
        )
    what = f"episode{'s' if len(bad) > 1 else ''} {_indices(bad)} of {len(episodes)}"
    if not skip_corrupt:
        raise CorruptDemosError(
            f"{path}: {what} differ{'s' if len(bad) == 1 else ''} from the checksums written "
            f"at collection (file {finding.status}: {finding.detail}); "
            f"{_recollect(root, manifest)}, or pass --skip-corrupt (skip_corrupt=True) to use "
            f"the {len(good)} intact episodes",
            path,
            bad,
        )
    warnings.warn(
        f"{path}: skipping corrupted {what} (--skip-corrupt); using the {len(good)} intact "
        "episodes",
        DemosWarning,
        stacklevel=4,
    )
    return good
