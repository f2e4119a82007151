"""Crash- and concurrency-safe files: atomic writes and inter-process locks.

Every artefact the project caches or reports (dictionaries, evaluators, stats, manifests,
report.json, figures, videos, DAgger rounds, stage maps) is written by :func:`atomic_write`: to a
temporary file in the same folder whose name is unique to this process and call, then renamed
over the target in one step. A reader never sees half a file, a crash leaves the old file (or
none), and two processes writing the same path at once each rename a complete file of their own
(the last one wins) instead of truncating each other's temporary file. A temporary file left by
a process that was killed between its write and its rename (SIGKILL, power loss) is deleted by
the next write of the same path; one of a live process is left alone.

:func:`file_lock` serializes work between processes (two `evovla train` trials preparing the
same demonstrations into one cache): an exclusive ``flock`` on a lock file, released when the
block ends or the process dies.

Example::

    with file_lock(cache / "stack" / "demos-n50.lock"):
        if not done.exists():
            make_it()
    atomic_write_text(path, json.dumps(data))
"""

from __future__ import annotations

import contextlib
import glob
import hashlib
import os
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

__all__ = [
    "atomic_savefig",
    "atomic_write",
    "atomic_write_text",
    "file_lock",
    "file_sha256",
    "other_process_alive",
]


def other_process_alive(pid: str | int) -> bool:
    """Whether ``pid`` (the PID in a temporary file's name) is a live process other than this
    one: its temporary files may still be renamed into place, so nobody may delete them."""
    if not str(pid).isdigit() or int(pid) == os.getpid():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def _remove_stale_temporaries(path: Path) -> None:
    # earlier writes named their temporaries ".{name}.{pid}-{8 hex digits}.tmp{suffix}"; this
    # process's own are either in use by another of its threads or already gone
    prefix = f".{path.name}."
    for sibling in path.parent.glob(f"{glob.escape(prefix)}*-*.tmp*"):
        pid = sibling.name[len(prefix) :].split("-", 1)[0]
        if pid.isdigit() and int(pid) != os.getpid() and not other_process_alive(pid):
            sibling.unlink(missing_ok=True)


def atomic_write(path: str | Path, write: Callable[[Path], None], suffix: str = "") -> Path:
    """Create ``path`` by ``write(tmp)`` on a unique temporary path, then one atomic rename.

    ``suffix`` ends the temporary name (e.g. ``.npz`` for writers that append it themselves).
    The temporary file is removed if ``write`` raises; those of earlier writes of ``path`` by
    processes that died are removed first.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_temporaries(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp{suffix}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (:func:`atomic_write`)."""
    return atomic_write(path, lambda tmp: tmp.write_text(text))


def atomic_savefig(fig, path: str | Path, **kwargs) -> Path:
    """Save a matplotlib figure to ``path`` atomically (format from the suffix; ``kwargs``
    go to ``savefig``)."""
    path = Path(path)
    return atomic_write(path, lambda tmp: fig.savefig(tmp, **kwargs), suffix=path.suffix)


@contextlib.contextmanager
def file_lock(path: str | Path) -> Iterator[Path]:
    """Hold an exclusive inter-process lock on ``path`` (created if missing) for the block.

    Blocks until no other process holds it. The lock file itself stays (deleting it while
    another process waits on it would let a third one lock a new file beside them).
    """
    import fcntl  # POSIX: Linux and macOS, the platforms MuJoCo's offscreen rendering runs on

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield path
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def file_sha256(path: str | Path) -> str:
    """SHA-256 (hex) of a file, read in 1 MiB blocks (demonstration checksums, bundle manifests)."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(1 << 20):
            digest.update(block)
    return digest.hexdigest()
