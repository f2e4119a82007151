"""Demonstrations of any gymnasium env into a Minari dataset, with the frames and poses we need.

The built-in tasks' collector (:mod:`evovla_sb3.data.collect`) knows their observation layout;
this one knows only an :class:`~evovla_sb3.integrations.adapter.EnvAdapter`. Each episode's
observations, actions, rewards and flags are the env's own (so the dataset can train a policy of
that env as it is), and three more per-step arrays go into the Minari ``infos``, which only the
reward side reads:

* ``infos/frames``: the image provider's views, uint8 ``(T + 1, V, S, S, 3)`` (calibration);
* ``infos/poses/<name>``: ``info["poses"]`` of the end effector (``ee``) and every declared
  object, ``(T + 1, 7)`` (stage discovery);
* ``infos/is_success`` and, if the adapter declares one, ``infos/gripper`` (m).

Ground-truth stages are not recorded (the Hallucination Rate reads them from the live env's
``info`` during evaluation). The folder::

    DIR/manifest.json              kind "env", the env id, episodes, seed, policy, frame size
    DIR/evovla/<env>/<policy>-v0/  the Minari dataset
    DIR/checksums.json             SHA-256 of each file and episode (evovla_sb3.data.checksums)

Episode ``i`` resets with seed ``seed + i`` and draws the policy's noise from
``default_rng([seed + i, 7919])``: the same request gives the same demonstrations. The dataset is
built in ``.build/`` and moved into place by one rename, and the manifest is marked complete last,
so a killed collection leaves no folder that reads as complete (a rerun collects again).

Example::

    from evovla_sb3.data.env_demos import collect_env_demos, load_env_demos
    collect_env_demos("EvoVLA/SparsePusher-v0", episodes=20, out="demos/pusher")
    demos = load_env_demos("demos/pusher")      # list of EnvDemo
    demos[0].poses["object"].shape              # (T + 1, 7)
"""

from __future__ import annotations

import re
import shutil
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from evovla_sb3.data.demos import (
    DemosError,
    Manifest,
    open_dataset,
    read_errors,
    read_manifest,
)
from evovla_sb3.fileio import file_lock
from evovla_sb3.wrappers.providers import POSES_KEY

__all__ = ["EnvDemo", "collect_env_demos", "env_dataset_id", "load_env_demos", "uniform_random"]

KIND = "env"
POLICY_STREAM = 7919  # second seed word of the policy's generator (as the tasks' pacing)
BUILD_DIR, LOCK = ".build", ".lock"


@dataclass
class EnvDemo:
    """One demonstration of a user's env as the reward side reads it (no ground truth).

    ``frames`` is uint8 ``(T + 1, V, S, S, 3)``; ``poses`` maps ``ee`` and each object to
    ``(T + 1, 7)`` (position, wxyz); ``gripper`` is ``(T + 1,)`` in m or None.
    """

    index: int
    seed: int
    actions: np.ndarray
    rewards: np.ndarray
    frames: np.ndarray
    poses: dict[str, np.ndarray]
    success: np.ndarray
    gripper: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.actions)


def uniform_random(env, rng: np.random.Generator) -> Callable[[Any], np.ndarray]:
    """A policy factory of uniform random actions in ``env.action_space`` (a Box), drawn from
    the episode's generator: behaviour that completes no stage, for calibration negatives
    (``evovla demos collect --env ID --policy evovla_sb3.data.env_demos:uniform_random``)."""
    space = env.action_space
    low, high = np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)
    return lambda obs: rng.uniform(low, high).astype(space.dtype)


def env_dataset_id(env_id: str, policy: str) -> str:
    """Minari id of an env's demonstrations: ``evovla/<env>/<policy>-v0`` (names sanitised)."""

    def clean(text: str) -> str:
        return re.sub(r"[^A-Za-z0-9_]+", "_", text.rpartition(":")[2]).strip("_").lower()

    return f"evovla/{clean(env_id)}/{clean(policy) or 'policy'}-v0"


def _frame(images, obs, info, size: int, views: int) -> np.ndarray:
    from evovla_sb3.rewards.compact import area_resize

    frame = np.asarray(images(obs, info), dtype=np.uint8)
    if frame.ndim != 4 or frame.shape[0] != views or frame.shape[-1] != 3:
        raise DemosError(
            f"the image provider returned shape {frame.shape}; the EnvAdapter declares "
            f"num_views={views}, so it must return ({views}, H, W, 3) uint8"
        )
    return frame if frame.shape[1:3] == (size, size) else area_resize(frame, size)


def _rollout(env, adapter, policy, seed: int, size: int, env_id: str) -> dict[str, Any]:
    """One episode as arrays: observations, actions, rewards, flags, frames, poses."""
    from evovla_sb3.integrations.adapter import check_poses

    images = adapter.image_provider()
    images.bind(env)
    obs, info = env.reset(seed=seed)
    check_poses(info, adapter, env_id)
    names = ("ee", *adapter.objects)
    out: dict[str, list] = {k: [] for k in ("actions", "rewards", "terminations", "truncations")}
    observations, frames, success = [obs], [], []
    poses: dict[str, list] = {k: [] for k in names}
    gripper = []

    def record(obs, info) -> None:
        frames.append(_frame(images, obs, info, size, adapter.num_views))
        for k in names:
            poses[k].append(np.asarray(info[POSES_KEY][k], np.float64))
        success.append(bool(info.get(adapter.success_key, False)))
        if adapter.gripper_key is not None:
            gripper.append(float(info[adapter.gripper_key]))

    record(obs, info)
    while True:
        action = np.asarray(policy(obs), dtype=env.action_space.dtype)
        obs, reward, terminated, truncated, info = env.step(action)
        observations.append(obs)
        for key, value in zip(out, (action, reward, terminated, truncated), strict=True):
            out[key].append(value)
        record(obs, info)
        if terminated or truncated:
            break
    episode = {k: np.asarray(v) for k, v in out.items()}
    episode["observations"] = _stack(observations)
    episode["infos"] = {
        "frames": np.stack(frames),
        "poses": {k: np.stack(v) for k, v in poses.items()},
        "is_success": np.asarray(success),
        **({"gripper": np.asarray(gripper)} if gripper else {}),
    }
    return episode


def _stack(items: list):
    if isinstance(items[0], dict):
        return {k: _stack([o[k] for o in items]) for k in items[0]}
    return np.stack([np.asarray(o) for o in items])


def collect_env_demos(
    env_id: str,
    episodes: int,
    out: str | Path,
    seed: int = 0,
    policy: Callable[[Any, np.random.Generator], Callable] | None = None,
    policy_name: str = "expert",
    image_size: int = 64,
    adapter=None,
    console: Console | None = None,
) -> Manifest:
    """Collect ``episodes`` demonstrations of the gymnasium env ``env_id`` into ``out``.

    Args:
        env_id: a registered gymnasium id (``module:ID`` imports ``module`` first).
        episodes: number of episodes (>= 1).
        out: the demonstration folder (a complete folder of the same request is kept as is).
        seed: episode ``i`` resets with seed ``seed + i``.
        policy: factory ``(env, rng) -> policy(obs) -> action``, called once per episode
            (default: the adapter's scripted ``expert``).
        policy_name: recorded in the manifest and the Minari id (e.g. ``expert``, ``teleop``).
        image_size: side (px) the frames are stored at (the evaluator reads 16..256).
        adapter: the env's :class:`~evovla_sb3.integrations.adapter.EnvAdapter` (default: the
            one registered for ``env_id``).
        console: where the progress bar goes (stderr by default).

    Raises:
        DemosError: bad arguments, no policy, or ``out`` holding a different collection.
    """
    from evovla_sb3.integrations.adapter import adapter_for

    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise DemosError(f"episodes={episodes!r} must be an int >= 1")
    if not 16 <= int(image_size) <= 256:
        raise DemosError(f"image_size={image_size} must be in [16, 256]")
    adapter = adapter if adapter is not None else adapter_for(env_id)
    policy = policy if policy is not None else adapter.expert
    if policy is None:
        raise DemosError(
            f"{env_id}'s EnvAdapter has no scripted expert: pass policy=(env, rng) -> "
            "(obs -> action), e.g. your trained policy or a teleoperation replay"
        )
    root = Path(out).expanduser().resolve()
    request = Manifest(
        env_id, episodes, seed, policy_name, int(image_size), env_dataset_id(env_id, policy_name),
        kind=KIND,
    )  # fmt: skip
    with file_lock(root / LOCK) as lock:
        existing = Manifest.read(root)
        if existing is not None and existing.request() != request.request():
            lock.unlink(missing_ok=True)
            raise DemosError(
                f"{root} already holds a different collection ({existing.request()}); choose "
                "another --out or delete the folder"
            )
        if existing is None or not existing.complete:
            root.mkdir(parents=True, exist_ok=True)
            request.write(root)
            episodes_data = _collect(env_id, adapter, policy, request, console)
            _build(root, request, episodes_data, env_id, adapter)
        lock.unlink(missing_ok=True)
    return Manifest(**{**request.request(), "complete": True})


def _collect(env_id, adapter, policy, request: Manifest, console) -> list[dict]:
    from evovla_sb3.integrations.adapter import make_adapted_env

    env = make_adapted_env(env_id, adapter)
    columns = (
        TextColumn(f"[bold]demos[/] {env_id} ({request.pacing})"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
    )
    data = []
    try:
        with Progress(*columns, console=console or Console(stderr=True)) as progress:
            bar = progress.add_task("episodes", total=request.episodes)
            for i in range(request.episodes):
                rng = np.random.default_rng([request.seed + i, POLICY_STREAM])
                act = policy(env, rng)
                data.append(
                    _rollout(env, adapter, act, request.seed + i, request.image_size, env_id)
                )
                progress.update(bar, advance=1)
    finally:
        env.close()
    return data


def _build(root: Path, manifest: Manifest, data: list[dict], env_id: str, adapter) -> None:
    """Write the Minari dataset (in ``.build/``, then one rename) and the ground truth."""
    import minari
    from minari.data_collector import EpisodeBuffer

    from evovla_sb3.data.checksums import write_checksums
    from evovla_sb3.data.collect import _minari_root, install_dataset
    from evovla_sb3.integrations.adapter import make_adapted_env

    buffers = [
        EpisodeBuffer(
            id=i,
            seed=manifest.seed + i,
            observations=ep["observations"],
            actions=ep["actions"],
            rewards=ep["rewards"],
            terminations=ep["terminations"],
            truncations=ep["truncations"],
            infos=ep["infos"],
        )
        for i, ep in enumerate(data)
    ]
    build = root / BUILD_DIR
    shutil.rmtree(build, ignore_errors=True)
    env = make_adapted_env(env_id, adapter)
    try:
        with _minari_root(build), warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # unset author, permalink, eval env
            minari.create_dataset_from_buffers(
                manifest.dataset_id,
                buffers,
                env=env,
                algorithm_name=manifest.pacing,
                description=adapter.instruction or env_id,
                data_format="hdf5",
            )
    finally:
        env.close()
    install_dataset(root, build, manifest.dataset_id)
    complete = Manifest(**{**manifest.request(), "complete": True})
    write_checksums(root, complete, complete.text())  # before the folder reads as complete
    complete.write(root)
    shutil.rmtree(build, ignore_errors=True)


def load_env_demos(
    root: str | Path, env_id: str | None = None, skip_corrupt: bool = False
) -> list[EnvDemo]:
    """The demonstrations of an env folder (written by :func:`collect_env_demos`).

    Raises :class:`DemosError` if ``root`` is not a complete env folder, or holds another env
    than ``env_id`` (when given); :class:`~evovla_sb3.data.demos.CorruptDemosError` when its
    files differ from their checksums, unless ``skip_corrupt``: then the intact episodes load
    (with a warning naming the others).
    """
    manifest = read_manifest(root)
    if manifest.kind != KIND:
        raise DemosError(
            f"{root} holds demonstrations of the built-in task {manifest.task!r}; this reader is "
            "for gymnasium envs (collect_env_demos / `evovla demos collect --env`)"
        )
    if env_id is not None and manifest.task != env_id:
        raise DemosError(f"{root} holds demonstrations of {manifest.task!r}, not {env_id!r}")
    from evovla_sb3.data.checksums import hdf5_file

    dataset, indices = open_dataset(root, manifest, skip_corrupt)
    out = []
    with read_errors(root, hdf5_file(root, manifest)):
        for episode in dataset.iterate_episodes(indices):
            infos = episode.infos
            out.append(
                EnvDemo(
                    index=int(episode.id),
                    seed=manifest.seed + int(episode.id),
                    actions=np.asarray(episode.actions),
                    rewards=np.asarray(episode.rewards),
                    frames=np.asarray(infos["frames"], np.uint8),
                    poses={k: np.asarray(v, np.float64) for k, v in infos["poses"].items()},
                    success=np.asarray(infos["is_success"], bool),
                    gripper=np.asarray(infos["gripper"]) if "gripper" in infos else None,
                )
            )
    return out
