"""Task-aligned normalization: per-dimension statistics of demo actions and proprio, by task.

The paper loads "the task-aligned normalization statistics ... and inject[s] them at policy
initialization (matching the active task)". ``evovla demos stats --demos DIR`` computes them
(:func:`compute_folder_stats`) into ``DIR/stats.json``; the package ships one file per task in
``evovla_sb3/data/normalization/<task>.json`` (50 fixed-pacing expert demos each), which
:func:`load_task_stats` finds by the active task's name. :class:`Normalizer` maps actions and
proprio with them, and :class:`NormalizeProprio` does it to an env's observations.

A stats file (JSON)::

    {"task": "stack", "source": "/tmp/demos/stack", "count": 50,
     "actions": {"q01": [...7], "q99": [...7], "mean": [...7], "std": [...7], "steps": N},
     "proprio": {"q01": [...28], "q99": [...28], "mean": [...28], "std": [...28], "steps": M,
                 "min_span": [...28]}}

``min_span`` (optional) floors each proprio dimension's q01..q99 span (see :class:`Normalizer`).

``count`` is the number of demos; ``steps`` the number of pooled rows (``T`` per demo for
actions, ``T + 1`` for proprio, reset observation included).
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from evovla_sb3.errors import EvoVLAError
from evovla_sb3.fileio import atomic_write_text
from evovla_sb3.loading import MAX_TEXT_CHARS, InputFileError, read_json

STATS_FILE = "stats.json"
NORMALIZATION_DIR = Path(__file__).with_name("normalization")
KEYS = ("actions", "proprio")
FIELDS = ("q01", "q99", "mean", "std")
#: a q01..q99 range narrower than this counts as zero: that dimension maps to 0
MIN_RANGE = 1e-6
#: largest stats file read, in bytes (one is ~10 kB: four statistics of two keys)
MAX_STATS_BYTES = 1_000_000


class StatsError(EvoVLAError, ValueError):
    """A normalization stats file that is missing or malformed."""


def _key_stats(rows: np.ndarray) -> dict[str, Any]:
    rows = np.asarray(rows, dtype=np.float64)
    q01, q99 = np.quantile(rows, [0.01, 0.99], axis=0)
    return {
        "q01": q01.tolist(),
        "q99": q99.tolist(),
        "mean": rows.mean(axis=0).tolist(),
        "std": rows.std(axis=0).tolist(),
        "steps": int(len(rows)),
    }


def compute_stats(demos: Iterable, task: str | None = None, source: str | None = None) -> dict:
    """Stats of ``actions`` and ``proprio`` pooled over every step of every demo.

    Args:
        demos: :class:`~evovla_sb3.data.demos.Demo` objects (or anything with ``actions`` (T, 7)
            and ``observations["proprio"]`` (T + 1, D)); read once, one at a time.
        task: the task the demos are of (stored in the result).
        source: where they came from, e.g. the demonstration folder (stored in the result).

    Raises:
        StatsError: no demos, or a demo without actions or proprio.
    """
    actions, proprio, count = [], [], 0
    for demo in demos:
        try:
            a = np.asarray(demo.actions, dtype=np.float64)
            p = np.asarray(demo.observations["proprio"], dtype=np.float64)
        except (AttributeError, KeyError) as err:
            raise StatsError(f"demo {count} has no actions or no 'proprio' observation") from err
        if a.ndim != 2 or p.ndim != 2 or len(a) == 0:
            raise StatsError(
                f"demo {count}: actions {a.shape} and proprio {p.shape} must be non-empty 2-D"
            )
        actions.append(a)
        proprio.append(p)
        count += 1
    if count == 0:
        raise StatsError("no demonstrations to compute normalization stats from")
    proprio_stats = _key_stats(np.concatenate(proprio))
    from evovla_sb3.envs.base import PROPRIO_DIM, PROPRIO_MIN_SPAN

    if len(proprio_stats["q01"]) == PROPRIO_DIM:  # our tasks' layout: physical span floors
        proprio_stats["min_span"] = PROPRIO_MIN_SPAN.tolist()
    return {
        "task": task,
        "source": source,
        "count": count,
        "actions": _key_stats(np.concatenate(actions)),
        "proprio": proprio_stats,
    }


def save_stats(stats: dict, path: str | Path) -> Path:
    """Write ``stats`` as JSON to ``path`` atomically (a temporary file, then a rename)."""
    return atomic_write_text(path, json.dumps(stats, indent=1) + "\n")


def _numbers(value: Any, where: str) -> np.ndarray:
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise StatsError(f"{where} must be a list of numbers") from err


def validate_stats(stats: Any, where: str = "stats") -> dict:
    """Check the structure of a stats dict; raise :class:`StatsError` naming the missing key."""
    if not isinstance(stats, dict):
        raise StatsError(f"{where}: expected a JSON object, got {type(stats).__name__}")
    for key in ("task", "count", *KEYS):
        if key not in stats:
            raise StatsError(
                f"{where}: missing key {key!r}; recompute it with `evovla demos stats`"
            )
    task, count = stats["task"], stats["count"]
    if not (task is None or (isinstance(task, str) and len(task) <= MAX_TEXT_CHARS)):
        raise StatsError(f"{where}: task = {task!r:.60} must be a task name")
    if not isinstance(count, int) or isinstance(count, bool) or count < 1:
        raise StatsError(f"{where}: count = {count!r:.60} must be the number of demos (>= 1)")
    for key in KEYS:
        block = stats[key]
        if not isinstance(block, dict):
            raise StatsError(f"{where}: {key!r} must be an object holding {', '.join(FIELDS)}")
        dims = None
        for field in FIELDS:
            if field not in block:
                raise StatsError(
                    f"{where}: missing key {key}.{field}; recompute it with `evovla demos stats`"
                )
            values = _numbers(block[field], f"{where}: {key}.{field}")
            if values.ndim != 1 or values.size == 0 or not np.all(np.isfinite(values)):
                raise StatsError(
                    f"{where}: {key}.{field} must be a non-empty list of finite numbers"
                )
            if dims is not None and values.size != dims:
                raise StatsError(
                    f"{where}: {key}.{field} has {values.size} values, the other fields {dims}"
                )
            dims = values.size
        steps = block.get("steps", 1)
        if not isinstance(steps, int) or isinstance(steps, bool) or steps < 1:
            raise StatsError(f"{where}: {key}.steps = {steps!r:.60} must be a step count (>= 1)")
        if "min_span" in block:
            span = _numbers(block["min_span"], f"{where}: {key}.min_span")
            if span.shape != (dims,) or not np.all(np.isfinite(span)) or np.any(span < 0):
                raise StatsError(f"{where}: {key}.min_span must hold {dims} finite numbers >= 0")
    return stats


def load_stats(path: str | Path) -> dict:
    """Read a stats JSON file.

    Raises:
        StatsError: the file is missing, not JSON, or lacks a key (the message names both).
    """
    path = Path(path)
    if not path.is_file():
        raise StatsError(f"{path} does not exist; create it with `evovla demos stats --demos DIR`")
    try:
        data = read_json(path, MAX_STATS_BYTES)
    except InputFileError as err:
        raise StatsError(f"{err}; recompute it with `evovla demos stats --demos DIR`") from err
    return validate_stats(data, where=str(path))


def compute_folder_stats(
    demos_dir: str | Path, write: bool = True, skip_corrupt: bool = False
) -> dict:
    """Stats of a complete demonstration folder; written to ``DIR/stats.json`` unless ``write``
    is False. ``skip_corrupt``: of its intact episodes, when some differ from their checksums.

    Raises:
        DemosError: the folder is missing, unfinished or not a demonstration folder;
            :class:`~evovla_sb3.data.demos.CorruptDemosError`: its files differ from their
            checksums (and ``skip_corrupt`` is False, or no episode is intact).
    """
    from evovla_sb3.data.demos import iter_demos, read_manifest

    root = Path(demos_dir)
    manifest = read_manifest(root)
    demos = iter_demos(root, skip_corrupt)
    stats = compute_stats(demos, task=manifest.task, source=str(root.resolve()))
    stats["pacing"] = manifest.pacing
    stats["seed"] = manifest.seed
    stats["dataset_id"] = manifest.dataset_id
    if write:
        save_stats(stats, root / STATS_FILE)
    return stats


def task_stats_path(task: str) -> Path:
    """Where the package ships the stats of ``task``."""
    from evovla_sb3.envs import env_id

    env_id(task)  # UnknownTaskError naming the valid tasks
    return NORMALIZATION_DIR / f"{task}.json"


def load_task_stats(task: str, path: str | Path | None = None) -> dict:
    """The normalization stats of the active task, by its name.

    Args:
        task: CLI task name (``stack``, ``jujube_cup``, ``block_bridge``).
        path: a stats file to use instead of the shipped one (e.g. ``DIR/stats.json`` of your
            own demos); it must be of the same task.

    Raises:
        UnknownTaskError: ``task`` is not a registered task.
        StatsError: the file is missing or malformed, or holds another task's stats.
    """
    shipped = task_stats_path(task)
    target = Path(path) if path is not None else shipped
    if not target.is_file():
        raise StatsError(
            f"no normalization stats for task {task!r} at {target}; create them with "
            f"`evovla demos collect --task {task} --out DIR` then "
            f"`evovla demos stats --demos DIR` and copy DIR/stats.json to {target}"
            + ("" if path is not None else " (or pass path=DIR/stats.json)")
        )
    stats = load_stats(target)
    if stats["task"] != task:
        raise StatsError(
            f"{target} holds stats of task {stats['task']!r}, not of the active task {task!r}"
        )
    return stats


def _scale(lo, hi, min_span=None) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension offset and span of the affine map; a flat range becomes a pure centring.

    ``min_span`` widens narrower ranges about their midpoint: a quantity the demos barely vary
    (the gripper's roll, the TCP's angular velocity) is then not blown up into noise that a
    policy would read as signal, and a policy's small deviation there stays a small input.
    """
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    if min_span is not None:
        floor = np.asarray(min_span, dtype=np.float64)
        mid, half = (lo + hi) / 2, np.maximum(hi - lo, floor) / 2
        lo, hi = mid - half, mid + half
    span = hi - lo
    flat = span < MIN_RANGE
    # flat: 2 (x - (lo - 1)) / 2 - 1 = x - lo
    return np.where(flat, lo - 1.0, lo), np.where(flat, 2.0, span)


class Normalizer:
    """Maps actions and proprio between their units and the demos' q01..q99 range as [-1, 1].

    ``x_norm = 2 (x - q01) / (q99 - q01) - 1``, per dimension; for proprio a range narrower than
    the stats' ``min_span`` (physical floors of our tasks' layout,
    :data:`~evovla_sb3.envs.base.PROPRIO_MIN_SPAN`) is widened to it about its midpoint. A
    dimension whose q01..q99 range is (near) zero (below :data:`MIN_RANGE`, e.g. a constant
    quaternion component) is only centred, ``x_norm = x - q01``: its demo value maps to 0,
    nothing is divided by zero and the map stays invertible. Values outside q01..q99 map
    outside [-1, 1]; pass ``clip=True`` to clip them.

    >>> n = Normalizer({"task": "t", "count": 1,
    ...     "actions": {"q01": [0.0, 1.0], "q99": [2.0, 1.0], "mean": [1, 1], "std": [1, 0]},
    ...     "proprio": {"q01": [-1.0], "q99": [1.0], "mean": [0], "std": [1]}})
    >>> n.normalize_action([1.0, 1.0]).tolist()
    [0.0, 0.0]
    >>> n.unnormalize_action([1.0, 0.5]).tolist()
    [2.0, 1.5]
    """

    def __init__(self, stats: dict):
        validate_stats(stats)
        self.stats = stats
        self.task = stats["task"]
        a, p = stats["actions"], stats["proprio"]
        self._a_lo, self._a_span = _scale(a["q01"], a["q99"])
        self._p_lo, self._p_span = _scale(p["q01"], p["q99"], p.get("min_span"))

    @classmethod
    def for_task(cls, task: str, path: str | Path | None = None) -> Normalizer:
        """The normalizer of a task, from its shipped stats (see :func:`load_task_stats`)."""
        return cls(load_task_stats(task, path))

    @staticmethod
    def _forward(x, lo, span, clip: bool) -> np.ndarray:
        y = 2.0 * (np.asarray(x, dtype=np.float64) - lo) / span - 1.0
        return np.clip(y, -1.0, 1.0) if clip else y

    @staticmethod
    def _inverse(y, lo, span) -> np.ndarray:
        return (np.asarray(y, dtype=np.float64) + 1.0) * 0.5 * span + lo

    def normalize_action(self, action, clip: bool = False) -> np.ndarray:
        """Action (..., 7) in env units -> demo q01..q99 as [-1, 1]."""
        return self._forward(action, self._a_lo, self._a_span, clip)

    def unnormalize_action(self, action) -> np.ndarray:
        """Normalized action (..., 7) -> env units (the inverse of :meth:`normalize_action`)."""
        return self._inverse(action, self._a_lo, self._a_span)

    def normalize_proprio(self, proprio, clip: bool = False) -> np.ndarray:
        """Proprio (..., D) in its units -> demo q01..q99 as [-1, 1]."""
        return self._forward(proprio, self._p_lo, self._p_span, clip)

    def unnormalize_proprio(self, proprio) -> np.ndarray:
        """Normalized proprio (..., D) -> its units."""
        return self._inverse(proprio, self._p_lo, self._p_span)


class NormalizeProprio(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Normalizes ``obs["proprio"]`` with the active task's demo stats (q01..q99 -> [-1, 1]).

    With ``stats=None`` the stats are those shipped for the wrapped env's task, found by its
    name (``env.unwrapped.task_name``, see :func:`load_task_stats`). The ``proprio`` entry of the
    observation space becomes an unbounded ``float32`` box of the same shape (values outside
    the demos' q01..q99 map outside [-1, 1]); the other keys pass through unchanged.

    >>> import evovla_sb3
    >>> from evovla_sb3.data.stats import NormalizeProprio
    >>> env = NormalizeProprio(evovla_sb3.make_env("stack", obs_mode="state"))
    >>> obs, info = env.reset(seed=0)
    >>> obs["proprio"].shape, obs["proprio"].dtype.name
    ((28,), 'float32')
    >>> env.observation_space["proprio"].contains(obs["proprio"])
    True
    >>> env.close()

    Args:
        env: an env with a ``Dict`` observation space holding ``proprio``.
        stats: a stats dict (from :func:`load_stats` or :func:`compute_stats`); None loads the
            active task's shipped stats.
        clip: clip normalized values to [-1, 1].

    Raises:
        UnknownTaskError, StatsError: no stats for the env's task.
    """

    def __init__(self, env: gym.Env, stats: dict | None = None, clip: bool = False):
        gym.utils.RecordConstructorArgs.__init__(self, stats=stats, clip=clip)
        gym.ObservationWrapper.__init__(self, env)
        space = env.observation_space
        if not isinstance(space, spaces.Dict) or "proprio" not in space.spaces:
            raise StatsError(
                f"NormalizeProprio needs a Dict observation space with 'proprio'; got {space}"
            )
        if stats is None:
            task = getattr(env.unwrapped, "task_name", None)
            if not task:
                raise StatsError(
                    "NormalizeProprio(stats=None) needs env.unwrapped.task_name to find the "
                    "active task's stats; pass stats=load_stats(path) instead"
                )
            stats = load_task_stats(task)
        self.normalizer = Normalizer(stats)
        shape = space["proprio"].shape
        if shape != (len(stats["proprio"]["q01"]),):
            raise StatsError(
                f"proprio has shape {shape}, the stats {len(stats['proprio']['q01'])} dimensions"
            )
        self.clip = clip
        bound = 1.0 if clip else np.inf
        new = dict(space.spaces)
        new["proprio"] = spaces.Box(-bound, bound, shape, np.float32)
        self.observation_space = spaces.Dict(new)

    def observation(self, observation: dict) -> dict:
        out = dict(observation)
        out["proprio"] = self.normalizer.normalize_proprio(
            observation["proprio"], self.clip
        ).astype(np.float32)
        return out


class NormalizeAction(gym.ActionWrapper, gym.utils.RecordConstructorArgs):
    """Lets a policy act in normalized action space: the env receives ``unnormalize_action(a)``.

    The policy's action ``a`` (``[-1, 1]^7``, the demos' q01..q99 range of each dimension, the
    space BC regresses in) is clipped to [-1, 1] and mapped back to env units with the active
    task's stats; the action space stays ``Box(-1, 1, (7,))``. Env units outside the env's own
    [-1, 1] are clipped by the env, as for any action.

    >>> import evovla_sb3
    >>> from evovla_sb3.data.stats import NormalizeAction
    >>> env = NormalizeAction(evovla_sb3.make_env("stack", obs_mode="state"))
    >>> env.action(np.zeros(7)).shape
    (7,)
    >>> env.close()

    Args:
        env: an env with a 7-D ``Box`` action space.
        stats: a stats dict; None loads the stats shipped for ``env.unwrapped.task_name``.

    Raises:
        UnknownTaskError, StatsError: no stats for the env's task, or a dimension mismatch.
    """

    def __init__(self, env: gym.Env, stats: dict | None = None):
        gym.utils.RecordConstructorArgs.__init__(self, stats=stats)
        gym.ActionWrapper.__init__(self, env)
        if stats is None:
            task = getattr(env.unwrapped, "task_name", None)
            if not task:
                raise StatsError(
                    "NormalizeAction(stats=None) needs env.unwrapped.task_name to find the "
                    "active task's stats; pass stats=load_stats(path) instead"
                )
            stats = load_task_stats(task)
        self.normalizer = Normalizer(stats)
        space = env.action_space
        dims = len(stats["actions"]["q01"])
        if not isinstance(space, spaces.Box) or space.shape != (dims,):
            raise StatsError(f"action space {space} does not match the stats' {dims} dimensions")
        self.action_space = spaces.Box(-1.0, 1.0, space.shape, np.float32)

    def action(self, action) -> np.ndarray:
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        return self.normalizer.unnormalize_action(a)
