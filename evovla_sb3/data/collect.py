"""Scripted-expert demonstration collection into a Minari dataset root, crash-safe and resumable.

Episode ``i`` resets with seed ``seed + i`` (and, with ``pacing="random"``, draws its pacing from
a generator seeded by the same number), so each episode is a pure function of the request. That
is what makes resuming exact: every episode is staged in ``.staging/`` and committed by one
atomic directory rename into ``.episodes/``; a killed run leaves every committed episode in
place, and a rerun of the same command skips them and collects the rest. When all are committed,
the Minari dataset is built in ``.build/`` and moved into place, videos and ground truth are
copied out, the folder's checksums are written (:mod:`evovla_sb3.data.checksums`), the manifest
is marked complete, and the staging folders are removed. A crash during
that final step is repaired by the next rerun, which redoes it from ``.episodes/``.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import warnings
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from evovla_sb3.data.checksums import write_checksums
from evovla_sb3.data.demos import (
    CAMERAS,
    EVAL_ONLY,
    PACINGS,
    VIDEOS,
    Demo,
    DemosError,
    Manifest,
    dataset_id,
    envs_fingerprint,
)
from evovla_sb3.envs import env_id, make_env
from evovla_sb3.envs.expert import Pacing, ScriptedExpert
from evovla_sb3.fileio import file_lock

EPISODES_DIR, STAGING_DIR, BUILD_DIR = ".episodes", ".staging", ".build"
LOCK = ".lock"  # held while a process collects into the folder, removed once it is complete
PACING_STREAM = 7919  # second seed word of the pacing generator, apart from the env's stream
CAMERA_KEYS = {"third_person": "image", "wrist": "wrist_image"}
BUILD_CHUNK = 5  # episodes held in memory at once while the Minari dataset is built


def expert_demo(env, seed: int, index: int = -1, after_step=None) -> tuple[Demo, list[str]]:
    """One scripted-expert episode of ``env`` as a training-view :class:`Demo` (what
    segmentation and calibration read) and the expert's state name at each action.

    ``after_step()``, if given, runs after the reset and after every step (e.g. to render extra
    views of the same states).
    """
    obs, _ = env.reset(seed=seed)
    expert = ScriptedExpert(env)
    keys = {k: [v] for k, v in obs.items()}
    actions, names = [], []
    if after_step is not None:
        after_step()
    while True:  # make_env's TimeLimit ends every episode
        action = expert.act()
        names.append(expert.state_name)
        obs, _, terminated, truncated, _ = env.step(action)
        actions.append(action)
        for k, v in obs.items():
            keys[k].append(v)
        if after_step is not None:
            after_step()
        if terminated or truncated:
            break
    return Demo.from_rollout(seed, keys, actions, index=index), names


def _rollout(env, expert: ScriptedExpert, seed: int, pacing: str) -> dict[str, np.ndarray]:
    """One expert episode as arrays: observations (T + 1), actions, rewards, flags, ground truth."""
    obs, info = env.reset(seed=seed)
    expert.reset(rng=np.random.default_rng([seed, PACING_STREAM]) if pacing == "random" else None)
    observations = {k: [v] for k, v in obs.items()}
    steps: dict[str, list] = {
        k: []
        for k in ("actions", "rewards", "terminations", "truncations", "is_success", "unstable")
    }
    stage_gt, stage_complete = [info["stage_gt"]], [info["stage_complete"]]
    while True:
        action = expert.act().astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        for k, v in obs.items():
            observations[k].append(v)
        for key, value in (
            ("actions", action),
            ("rewards", reward),
            ("terminations", terminated),
            ("truncations", truncated),
            ("is_success", info["is_success"]),
            ("unstable", info["unstable"]),
        ):
            steps[key].append(value)
        stage_gt.append(info["stage_gt"])
        stage_complete.append(info["stage_complete"])
        if terminated or truncated:
            break
    out = {f"obs/{k}": np.stack(v) for k, v in observations.items()}
    out.update({k: np.asarray(v) for k, v in steps.items()})
    out["seed"] = np.asarray(seed)
    out["gt/stage_gt"] = np.asarray(stage_gt, dtype=np.int64)
    out["gt/stage_complete"] = np.stack(stage_complete)
    return out


def _stage_episode(root: Path, index: int, episode: dict[str, np.ndarray]) -> None:
    """Write one episode to ``.staging/`` and commit it into ``.episodes/`` atomically."""
    staging = root / STAGING_DIR / f"episode_{index:04d}"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    train = {k: v for k, v in episode.items() if not k.startswith("gt/")}
    gt = {k[3:]: v for k, v in episode.items() if k.startswith("gt/")}
    np.savez_compressed(staging / "episode.npz", **train)
    np.savez_compressed(staging / "eval_only.npz", **gt)
    for camera, key in CAMERA_KEYS.items():
        imageio.mimwrite(
            staging / f"{camera}.mp4", list(episode[f"obs/{key}"]), fps=20, macro_block_size=16
        )
    committed = root / EPISODES_DIR / f"episode_{index:04d}"
    committed.parent.mkdir(exist_ok=True)
    os.replace(staging, committed)  # the commit: a single atomic rename


def _committed(root: Path) -> set[int]:
    folder = root / EPISODES_DIR
    if not folder.is_dir():
        return set()
    return {int(p.name.split("_")[1]) for p in folder.iterdir() if p.name.startswith("episode_")}


@contextlib.contextmanager
def _minari_root(path: Path):
    """Point Minari's dataset root at ``path`` for the duration (it reads the variable).

    The path is made absolute: minari 0.5.3 sizes a dataset by joining its folder with the
    results of globbing that same folder, which repeats a relative folder twice
    (``demos/stack/.build/.../data/demos/stack/.build/...``) and fails.
    """
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(Path(path).resolve())
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def install_dataset(root: Path, build: Path, dataset_id: str) -> Path:
    """Move the Minari dataset built under ``build`` to ``root / dataset_id`` (one rename)."""
    final = root / dataset_id
    shutil.rmtree(final, ignore_errors=True)
    final.parent.mkdir(parents=True, exist_ok=True)
    os.replace(build / dataset_id, final)
    return final


def _build(root: Path, manifest: Manifest, stage_names: list[str], description: str) -> None:
    """Assemble the committed episodes into the Minari dataset, videos and eval_only parts."""
    import minari
    from minari.data_collector import EpisodeBuffer

    def buffer(i: int) -> EpisodeBuffer:
        with np.load(root / EPISODES_DIR / f"episode_{i:04d}" / "episode.npz") as ep:
            return EpisodeBuffer(
                id=i,
                seed=int(ep["seed"]),
                observations={k[4:]: ep[k] for k in ep.files if k.startswith("obs/")},
                actions=ep["actions"],
                rewards=ep["rewards"],
                terminations=ep["terminations"],
                truncations=ep["truncations"],
                infos={"is_success": ep["is_success"], "unstable": ep["unstable"]},
            )

    build = root / BUILD_DIR
    shutil.rmtree(build, ignore_errors=True)
    env = make_env(manifest.task, obs_mode="both", image_size=manifest.image_size)
    chunks = [
        range(i, min(i + BUILD_CHUNK, manifest.episodes))
        for i in range(0, manifest.episodes, BUILD_CHUNK)
    ]
    try:
        # Minari warns about unset author e-mail, permalink and eval env: not ours to invent
        with _minari_root(build), warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            dataset = minari.create_dataset_from_buffers(
                manifest.dataset_id,
                [buffer(i) for i in chunks[0]],
                env=env,
                algorithm_name="scripted-expert",
                description=description,
                data_format="hdf5",
            )
            for chunk in chunks[1:]:  # a chunk at a time: memory stays flat in the episode count
                dataset.storage.update_episodes([buffer(i) for i in chunk])
    finally:
        env.close()
    install_dataset(root, build, manifest.dataset_id)
    for sub in (VIDEOS, EVAL_ONLY):
        (root / sub).mkdir(exist_ok=True)
    for i in range(manifest.episodes):
        src = root / EPISODES_DIR / f"episode_{i:04d}"
        for camera in CAMERAS:
            shutil.copyfile(src / f"{camera}.mp4", root / VIDEOS / f"episode_{i:04d}_{camera}.mp4")
        shutil.copyfile(src / "eval_only.npz", root / EVAL_ONLY / f"episode_{i:04d}.npz")
    (root / EVAL_ONLY / "stages.json").write_text(json.dumps(stage_names, indent=1) + "\n")
    complete = Manifest(**{**manifest.request(), "complete": True})
    write_checksums(root, complete, complete.text())  # before the folder reads as complete
    complete.write(root)
    _remove_staging(root)


def _remove_staging(root: Path) -> None:
    """Delete the staging folders (a complete collection needs them no more)."""
    for sub in (EPISODES_DIR, STAGING_DIR, BUILD_DIR):
        shutil.rmtree(root / sub, ignore_errors=True)


def collect_demos(
    task: str,
    episodes: int,
    out: str | Path,
    seed: int = 0,
    pacing: str = "fixed",
    image_size: int = 128,
    console: Console | None = None,
    scene_edits: tuple = (),
) -> Manifest:
    """Collect ``episodes`` scripted-expert demonstrations of ``task`` into ``out``.

    Args:
        task: CLI task name (``stack``, ``jujube_cup``, ``block_bridge``).
        episodes: number of episodes (>= 1).
        out: the demonstration folder (created; a rerun of the same request resumes it).
        seed: episode ``i`` uses seed ``seed + i``.
        pacing: ``"fixed"`` (the regular expert) or ``"random"`` (per-state speed and dwell).
        image_size: side of both camera images (px).
        console: where the progress bar goes (stderr by default).
        scene_edits: ``scene_edits`` of the env (e.g. the simulated robot's AprilTags, so the
            demonstrations look like its cameras); recorded in the manifest by their repr.

    Raises:
        DemosError: ``out`` holds a different collection.

    A relative ``out`` is taken from the current directory once, here: everything below
    (Minari included) works on the absolute folder.
    """
    env_id(task)  # validates the task name before anything is written
    if pacing not in PACINGS:
        raise DemosError(f"pacing={pacing!r} is not valid; choose one of {', '.join(PACINGS)}")
    if episodes < 1:
        raise DemosError(f"episodes={episodes} must be at least 1")
    root = Path(out).expanduser().resolve()
    request = Manifest(
        task,
        episodes,
        seed,
        pacing,
        image_size,
        dataset_id(task, pacing),
        envs_fingerprint(),
        scene="; ".join(repr(edit) for edit in scene_edits),
    )
    # one collection per folder at a time: a second process waits here, then finds it complete
    # (or resumes it), instead of both writing the same staging folders
    with file_lock(root / LOCK) as lock:
        try:
            manifest = _collect(root, request, console or Console(stderr=True), scene_edits)
        except DemosError:
            lock.unlink(missing_ok=True)  # refused: the folder is left as it was
            raise
        # complete: nothing is written to the folder again, so a process still waiting on this
        # lock file finds the collection complete; the folder keeps no lock behind
        lock.unlink(missing_ok=True)
        return manifest


def _collect(root: Path, request: Manifest, console: Console, scene_edits: tuple) -> Manifest:
    """:func:`collect_demos` once it holds the folder's lock."""
    task, episodes, seed, pacing = request.task, request.episodes, request.seed, request.pacing
    existing = Manifest.read(root)
    if existing is not None and existing.request() != request.request():
        diff = {
            k: (v, request.request()[k])
            for k, v in existing.request().items()
            if request.request()[k] != v
        }
        hint = (
            " (envs_version differs: the folder was collected by another version of the "
            "simulator, tasks or experts)"
            if "envs_version" in diff
            else ""
        )
        raise DemosError(
            f"{root} already holds a different collection (field: (there, asked)) "
            f"{diff}{hint}; choose another --out or delete the folder"
        )
    if existing is not None and existing.complete:
        _remove_staging(root)  # left by a kill right after the manifest was marked complete
        console.print(f"{root}: complete ({episodes} episodes), nothing to do")
        return existing
    root.mkdir(parents=True, exist_ok=True)
    request.write(root)
    done = _committed(root)
    env = make_env(
        task, obs_mode="both", image_size=request.image_size, scene_edits=list(scene_edits)
    )
    expert = ScriptedExpert(
        env, pacing=Pacing() if pacing == "random" else None, rng=np.random.default_rng(seed)
    )
    columns = (
        TextColumn(f"[bold]demos[/] {task} ({pacing})"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
    )
    try:
        with Progress(*columns, console=console) as progress:
            bar = progress.add_task("episodes", total=episodes, completed=len(done))
            for i in range(episodes):
                if i in done:
                    continue
                _stage_episode(root, i, _rollout(env, expert, seed + i, pacing))
                progress.update(bar, advance=1)
        stage_names = env.unwrapped.stage_names
        description = env.unwrapped.instruction
    finally:
        env.close()
    _build(root, request, stage_names, description)
    return Manifest(**{**request.request(), "complete": True})
