"""Demonstration folders: layout, manifest, and loaders for what trains and what only evaluates.

A demonstration folder (``--out`` of ``evovla demos collect``, ``--demos`` everywhere else) is a
Minari dataset root::

    DIR/
      manifest.json                  task, seed, episodes, pacing, image size, dataset id, kind
      evovla/<task>/<name>-v0/       the Minari dataset: observations (image, wrist_image,
                                     proprio, state), actions, rewards, terminations,
                                     truncations, infos (is_success, unstable), per-episode seeds
      videos/episode_0000_third_person.mp4, episode_0000_wrist.mp4, ...
      eval_only/stages.json          ground-truth stage names       } evaluation only: nothing
      eval_only/episode_0000.npz     stage_gt, stage_complete       } that trains reads these
      checksums.json                 SHA-256 of every file above and of each episode's data
                                     in the HDF5 file (:mod:`evovla_sb3.data.checksums`)
      stats.json                     written by ``evovla demos stats``

:func:`load_demos` reads only the Minari dataset; :func:`load_ground_truth` reads only
``eval_only/`` and is for evaluation code (recall, hallucination rate). Deleting ``eval_only/``
changes nothing that discovery, calibration, BC or training produce. Both check the files they
read against ``checksums.json`` first (the HDF5 file before h5py opens it): a corrupted folder
is a :class:`CorruptDemosError` naming the file, the episodes and the fix, or with
``skip_corrupt=True`` a warning and the intact episodes.
"""

from __future__ import annotations

import contextlib
import hashlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from evovla_sb3.data.layout import (
    CAMERAS,
    EVAL_ONLY,
    MANIFEST,
    PACINGS,
    VIDEOS,
    CorruptDemosError,
    DemosError,
    DemosWarning,
    Manifest,
    dataset_path,
    read_manifest,
)
from evovla_sb3.errors import EvoVLAError
from evovla_sb3.loading import InputFileError, read_json

__all__ = [
    "CAMERAS",
    "EVAL_ONLY",
    "MANIFEST",
    "PACINGS",
    "VIDEOS",
    "CorruptDemosError",
    "Demo",
    "DemosError",
    "DemosWarning",
    "GroundTruth",
    "Manifest",
    "dataset_id",
    "dataset_path",
    "envs_fingerprint",
    "iter_demos",
    "load_demos",
    "load_ground_truth",
    "open_dataset",
    "read_errors",
    "read_manifest",
    "sources_fingerprint",
    "video_path",
]


def envs_fingerprint() -> str:
    """Short hash of the ``evovla_sb3.envs`` sources (tasks, experts, controller, scene).

    Demonstrations are a pure function of the request *and* of this code: a folder collected
    by another version must not be silently resumed or reused.
    """
    import evovla_sb3.envs as envs

    root = Path(envs.__file__).parent
    return sources_fingerprint(root, sorted(root.rglob("*.py")))


def sources_fingerprint(root: Path, paths: list[Path]) -> str:
    """Short hash of source files (their paths below ``root`` and their bytes): the version of
    the code that made a cached artefact."""
    digest = hashlib.sha256()
    for path in paths:
        digest.update(path.relative_to(root).as_posix().encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:12]


def dataset_id(task: str, pacing: str) -> str:
    """Minari id of a task's expert demonstrations, e.g. ``evovla/stack/expert-v0``."""
    name = "expert" if pacing == "fixed" else f"expert-{pacing}"
    return f"evovla/{task}/{name}-v0"


@dataclass
class Demo:
    """One demonstration as training code sees it (no ground truth)."""

    index: int
    seed: int
    observations: dict[str, np.ndarray]  # (T + 1, ...) per key
    actions: np.ndarray  # (T, 7)
    rewards: np.ndarray  # (T,)
    terminations: np.ndarray  # (T,)
    truncations: np.ndarray  # (T,)

    def __len__(self) -> int:
        return len(self.actions)

    @classmethod
    def from_rollout(cls, seed: int, observations: dict, actions, index: int = -1) -> Demo:
        """A training-view demo of a recorded rollout (per-key lists of T + 1 observations and
        T actions), with zero rewards and no episode-end flags: what segmentation needs."""
        n = len(actions)
        return cls(
            index,
            int(seed),
            {k: np.stack(v) for k, v in observations.items()},
            np.asarray(actions),
            np.zeros(n),
            np.zeros(n, bool),
            np.zeros(n, bool),
        )


@dataclass
class GroundTruth:
    """Evaluation-only stage data of one demonstration."""

    index: int
    stage_names: list[str]
    stage_gt: np.ndarray  # (T + 1,) furthest stage completed after each step (reset first)

    def stage_ends(self) -> list[int | None]:
        """Per stage, the last step (0-based action index) of its segment, None if never done."""
        ends: list[int | None] = []
        for k in range(len(self.stage_names)):
            hit = np.flatnonzero(self.stage_gt[1:] >= k)
            ends.append(int(hit[0]) if hit.size else None)
        return ends


def open_dataset(root: str | Path, manifest: Manifest, skip_corrupt: bool = False):
    """The folder's Minari dataset and the episode indices to read, once its files match their
    checksums (:func:`evovla_sb3.data.checksums.check_dataset`: the HDF5 file is hashed before
    h5py opens it). The one opener of a folder's dataset: the tasks' and the envs' loaders.

    Raises :class:`CorruptDemosError` (file, episodes, fix) when they do not, unless
    ``skip_corrupt``: then the corrupted episodes are left out with a :class:`DemosWarning`.
    """
    import minari  # heavy import, only when demos are read

    from evovla_sb3.data.checksums import check_dataset

    indices = check_dataset(root, manifest, skip_corrupt)
    folder = dataset_path(root, manifest) / "data"
    with read_errors(root, folder):
        dataset = minari.MinariDataset(folder)
        if indices is None:
            indices = [int(i) for i in dataset.episode_indices]
    return dataset, indices


@contextlib.contextmanager
def read_errors(root: str | Path, folder: Path):
    """Any failure of Minari or h5py reading ``folder`` (a file or folder of the demonstration
    folder ``root``) becomes one :class:`CorruptDemosError` (a folder without checksums, or
    damage the checksums cannot see)."""
    try:
        yield
    except EvoVLAError:
        raise
    except Exception as err:  # h5py, PIL and Minari fail in many ways on a damaged file
        from evovla_sb3.data.hdf5_digest import describe_error

        raise CorruptDemosError(
            f"{folder} cannot be read ({describe_error(err)}): the demonstration folder {root} "
            "is damaged; delete it and collect it again",
            folder,
        ) from err


def iter_demos(root: str | Path, skip_corrupt: bool = False) -> Iterator[Demo]:
    """Yield the demonstrations of a folder in order (training view: no ground truth).

    The folder's files are checked against its checksums first (:func:`open_dataset`);
    ``skip_corrupt``: leave corrupted episodes out (with a warning) instead of raising.
    """
    manifest = read_manifest(root)
    if manifest.kind != "task":
        raise DemosError(
            f"{root} holds demonstrations of the gym env {manifest.task!r} (`demos collect "
            "--env`), not of a built-in task; this command reads a task's folder (an env's "
            "reads with evovla_sb3.data.env_demos.load_env_demos)"
        )
    from evovla_sb3.data.checksums import hdf5_file

    dataset, indices = open_dataset(root, manifest, skip_corrupt)
    folder = hdf5_file(root, manifest)  # what the errors name: the episodes are read from it
    with read_errors(root, folder):
        seeds = [m.get("seed") for m in dataset.storage.get_episode_metadata(indices)]
        episodes = dataset.iterate_episodes(indices)
    for seed in seeds:
        with read_errors(root, folder):
            episode = next(episodes)
            demo = Demo(
                index=int(episode.id),
                seed=int(seed),
                observations={k: np.asarray(v) for k, v in episode.observations.items()},
                actions=np.asarray(episode.actions),
                rewards=np.asarray(episode.rewards),
                terminations=np.asarray(episode.terminations),
                truncations=np.asarray(episode.truncations),
            )
        yield demo


def load_demos(root: str | Path, skip_corrupt: bool = False) -> list[Demo]:
    """All demonstrations of a folder (training view: no ground truth); ``skip_corrupt``:
    all intact ones (:func:`iter_demos`)."""
    return list(iter_demos(root, skip_corrupt))


def load_ground_truth(root: str | Path, indices=None) -> list[GroundTruth]:
    """Evaluation-only stage data of every demonstration (of those in ``indices``, e.g. the
    demos that loaded with ``skip_corrupt``); never call this from training code.

    The files are checked against the folder's checksums first: a corrupted one is a
    :class:`CorruptDemosError`.
    """
    from evovla_sb3.data.checksums import check_files

    manifest = read_manifest(root)
    folder = Path(root) / EVAL_ONLY
    names_file = folder / "stages.json"
    if not names_file.exists():
        raise DemosError(
            f"{folder} holds no ground truth (stages.json is missing); it is needed "
            "only for evaluation: recollect the demos to restore it"
        )
    indices = range(manifest.episodes) if indices is None else [int(i) for i in indices]
    files = [names_file] + [folder / f"episode_{i:04d}.npz" for i in indices]
    check_files(root, files)
    try:
        names = read_json(names_file)
        if not (isinstance(names, list) and all(isinstance(n, str) for n in names)):
            raise InputFileError(names_file, "<json>", "must be a list of stage names")
    except InputFileError as err:
        raise DemosError(f"{err}; recollect the demos to restore the ground truth") from err
    out = []
    with read_errors(root, folder):
        for i in indices:
            with np.load(folder / f"episode_{i:04d}.npz") as data:
                out.append(GroundTruth(i, names, data["stage_gt"]))
    return out


def video_path(root: str | Path, index: int, camera: str = "third_person") -> Path:
    return Path(root) / VIDEOS / f"episode_{index:04d}_{camera}.mp4"
