"""What a demonstration folder is: its names, its manifest, and the errors about it.

The layout is described in :mod:`evovla_sb3.data.demos`, which re-exports everything here; this
module is the part that :mod:`evovla_sb3.data.checksums` needs too, below both of them.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

from evovla_sb3.errors import EvoVLAError
from evovla_sb3.fileio import atomic_write_text
from evovla_sb3.loading import InputFileError, read_json, typed_fields

MANIFEST = "manifest.json"
EVAL_ONLY = "eval_only"
VIDEOS = "videos"
CAMERAS = ("third_person", "wrist")
PACINGS = ("fixed", "random")


class DemosError(EvoVLAError, ValueError):
    """A demonstration folder that is missing, incomplete or does not match the request."""


class CorruptDemosError(DemosError):
    """A demonstration folder whose files differ from their checksums or cannot be read.

    ``path`` is the file, ``episodes`` the indices of the corrupted episodes (empty when the
    file is not episode data, or none of it can be read)."""

    def __init__(self, message: str, path: Path | None = None, episodes=()) -> None:
        super().__init__(message)
        self.path = path
        self.episodes = tuple(episodes)


class DemosWarning(UserWarning):
    """A demonstration folder that loads, but not as collected: it carries no checksums (it was
    written before them), or corrupted episodes were skipped (``skip_corrupt``)."""


@dataclass(frozen=True)
class Manifest:
    """What a demonstration folder holds; written when a collection starts and when it ends."""

    task: str
    episodes: int
    seed: int
    pacing: str
    image_size: int
    dataset_id: str
    #: fingerprint of the simulator code that produced the episodes (:func:`envs_fingerprint`)
    envs_version: str = ""
    #: the scene edits the episodes were rendered with (e.g. a robot's AprilTags), as written
    scene: str = ""
    #: ``"task"`` (a built-in task's scripted expert) or ``"env"`` (any gymnasium env, written by
    #: :func:`evovla_sb3.data.env_demos.collect_env_demos`: ``task`` is then the env id and
    #: ``pacing`` the policy's name)
    kind: str = "task"
    complete: bool = False

    def request(self) -> dict:
        """The fields that define the collection (everything but its progress)."""
        data = asdict(self)
        data.pop("complete")
        return data

    def text(self) -> str:
        """The manifest file's content."""
        return json.dumps(asdict(self), indent=2) + "\n"

    def write(self, root: Path) -> None:
        atomic_write_text(root / MANIFEST, self.text())

    @classmethod
    def read(cls, root: Path) -> Manifest | None:
        path = Path(root) / MANIFEST
        if not path.exists():
            return None
        try:
            return cls(**typed_fields(cls, read_json(path), str(path)))
        except InputFileError as err:  # not UTF-8, not JSON, not the fields
            raise DemosError(
                f"{err}: not a valid manifest; delete the folder and collect again"
            ) from err


def read_manifest(root: str | Path) -> Manifest:
    """The manifest of a complete demonstration folder, or a :class:`DemosError` saying why not."""
    root = Path(root)
    if not root.is_dir():
        raise DemosError(
            f"demonstration folder {root} does not exist; create it with "
            "`evovla demos collect --task T --out DIR`"
        )
    manifest = Manifest.read(root)
    if manifest is None:
        raise DemosError(
            f"{root} holds no {MANIFEST}: it is not a demonstration folder "
            "(create one with `evovla demos collect`)"
        )
    if not manifest.complete:
        raise DemosError(
            f"{root} is an unfinished collection; rerun the same "
            "`evovla demos collect` command to finish it"
        )
    return manifest


def dataset_path(root: str | Path, manifest: Manifest) -> Path:
    """The absolute folder of the Minari dataset in the demonstration folder ``root``.

    Absolute whatever ``root`` is: minari 0.5.3 repeats a relative dataset folder when it sizes
    the dataset (``get_size`` joins the folder with its own glob results), so every path handed
    to Minari goes through here or through ``collect._minari_root``.
    """
    return Path(root).expanduser().resolve() / manifest.dataset_id
