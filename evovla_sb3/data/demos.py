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
      stats.json                     written by ``evovla demos stats``

:func:`load_demos` reads only the Minari dataset; :func:`load_ground_truth` reads only
``eval_only/`` and is for evaluation code (recall, hallucination rate). Deleting ``eval_only/``
changes nothing that discovery, calibration, BC or training produce.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from evovla_sb3.errors import EvoVLAError
from evovla_sb3.fileio import atomic_write_text

MANIFEST = "manifest.json"
EVAL_ONLY = "eval_only"
VIDEOS = "videos"
CAMERAS = ("third_person", "wrist")
PACINGS = ("fixed", "random")


class DemosError(EvoVLAError, ValueError):
    """A demonstration folder that is missing, incomplete or does not match the request."""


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

    def write(self, root: Path) -> None:
        atomic_write_text(root / MANIFEST, json.dumps(asdict(self), indent=2) + "\n")

    @classmethod
    def read(cls, root: Path) -> Manifest | None:
        path = Path(root) / MANIFEST
        if not path.exists():
            return None
        try:
            return cls(**json.loads(path.read_text()))
        except (json.JSONDecodeError, TypeError) as err:
            raise DemosError(
                f"{path} is not a valid manifest ({err}); delete the folder and collect again"
            ) from err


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


def iter_demos(root: str | Path) -> Iterator[Demo]:
    """Yield the demonstrations of a folder in order (training view: no ground truth)."""
    import minari  # heavy import, only when demos are read

    manifest = read_manifest(root)
    if manifest.kind != "task":
        raise DemosError(
            f"{root} holds demonstrations of the gym env {manifest.task!r} (`demos collect "
            "--env`), not of a built-in task; this command reads a task's folder (an env's "
            "reads with evovla_sb3.data.env_demos.load_env_demos)"
        )
    dataset = minari.MinariDataset(dataset_path(root, manifest) / "data")
    seeds = [m.get("seed") for m in dataset.storage.get_episode_metadata(dataset.episode_indices)]
    for episode, seed in zip(dataset.iterate_episodes(), seeds, strict=True):
        yield Demo(
            index=int(episode.id),
            seed=int(seed),
            observations={k: np.asarray(v) for k, v in episode.observations.items()},
            actions=np.asarray(episode.actions),
            rewards=np.asarray(episode.rewards),
            terminations=np.asarray(episode.terminations),
            truncations=np.asarray(episode.truncations),
        )


def load_demos(root: str | Path) -> list[Demo]:
    """All demonstrations of a folder (training view: no ground truth)."""
    return list(iter_demos(root))


def load_ground_truth(root: str | Path) -> list[GroundTruth]:
    """Evaluation-only stage data of every demonstration; never call this from training code."""
    manifest = read_manifest(root)
    folder = Path(root) / EVAL_ONLY
    names_file = folder / "stages.json"
    if not names_file.exists():
        raise DemosError(
            f"{folder} holds no ground truth (stages.json is missing); it is needed "
            "only for evaluation: recollect the demos to restore it"
        )
    names = json.loads(names_file.read_text())
    out = []
    for i in range(manifest.episodes):
        with np.load(folder / f"episode_{i:04d}.npz") as data:
            out.append(GroundTruth(i, names, data["stage_gt"]))
    return out


def video_path(root: str | Path, index: int, camera: str = "third_person") -> Path:
    return Path(root) / VIDEOS / f"episode_{index:04d}_{camera}.mp4"
