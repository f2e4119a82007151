"""Pose and image providers: how the shaping wrappers read an env they do not own.

SAR needs camera frames and POE needs the end-effector pose and the current stage's target
object pose. Envs differ in where these live (an observation key, the simulator, an AprilTag
detector), so the wrappers ask a small provider instead of assuming our observation layout.

A provider answers for **one** env from that env's observation and ``info``; the batched
wrapper calls it once per env and stacks. Providers that read the simulator instead of the
observation (:attr:`PoseProvider.reads_observation` is False) must be bound to their env, and
cannot see the terminal state of an auto-reset VecEnv (the sim has already been reset); the
shaping skips POE on those steps (see :mod:`evovla_sb3.rewards.shaping`).

Poses are ``(pos (3,), quat wxyz (4,))`` in one world frame. ``yaw_symmetry`` is the order of the
object's symmetry about its own z axis (4 for a cube, 2 for a bar, 1 for none), which POE folds.

Example::

    env = gym.make("EvoVLA/Stack-v0", obs_mode="both")
    images = ObservationImageProvider(("image", "wrist_image"))
    poses = DiscoversePoseProvider(env)
    obs, info = env.reset(seed=0)
    frames = images(obs)                        # (2, H, W, 3) uint8
    ee, obj = poses(obs, info, target="cube_b")  # two (pos, quat) pairs
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from evovla_sb3.errors import EvoVLAError

__all__ = [
    "POSES_KEY",
    "DiscoversePoseProvider",
    "ImageProvider",
    "InfoPoseProvider",
    "MissingImageError",
    "MissingPoseError",
    "ObservationImageProvider",
    "ObservationPoseProvider",
    "Pose",
    "PoseProvider",
    "PosesInInfo",
    "RenderImageProvider",
    "default_image_provider",
    "default_pose_provider",
    "pose_reader",
]

Pose = tuple[np.ndarray, np.ndarray]  # position (3,) in m, quaternion wxyz (4,)


class MissingImageError(EvoVLAError, ValueError):
    """The env offers no camera frame where the image provider looks for one."""


class MissingPoseError(EvoVLAError, ValueError):
    """The env offers no end-effector or object pose where the pose provider looks for one."""


# -- images -----------------------------------------------------------------------------------
class ImageProvider(ABC):
    """Camera frames of one env: ``uint8 (V, H, W, 3)``, ``V`` views in a fixed order."""

    reads_observation: bool = True

    def bind(self, env: gym.Env) -> None:  # noqa: B027 - optional hook
        """Attach to the env the frames come from (needed only by simulator-reading providers)."""

    def is_bound(self) -> bool:
        """Whether it can serve frames now (a simulator-reading one: once it has an env)."""
        return self.reads_observation

    def check(self, observation_space: gym.Space) -> None:  # noqa: B027 - optional hook
        """Raise :class:`MissingImageError` now if this provider cannot serve the space."""

    @abstractmethod
    def __call__(self, obs: Any, info: dict) -> np.ndarray: ...


class ObservationImageProvider(ImageProvider):
    """Frames from image keys of a ``Dict`` observation (our tasks: ``image``, ``wrist_image``).

    Args:
        keys: observation keys of ``(H, W, 3)`` uint8 images, in the order the scorer reads them
            (a one-view scorer reads the first).
    """

    def __init__(self, keys: Sequence[str] = ("image", "wrist_image")) -> None:
        self.keys = tuple(keys)
        if not self.keys:
            raise MissingImageError("ObservationImageProvider needs at least one image key")

    def check(self, observation_space: gym.Space) -> None:
        spaces = getattr(observation_space, "spaces", None)
        if not isinstance(spaces, dict):
            raise MissingImageError(
                f"the env's observations are {type(observation_space).__name__}, not a Dict with "
                f"image keys {self.keys}; use obs_mode='pixels' or 'both' on our tasks, or "
                "RenderImageProvider(env) for an env that renders rgb_array frames"
            )
        missing = [k for k in self.keys if k not in spaces]
        if missing:
            raise MissingImageError(
                f"observation has no image key(s) {missing} (it has {sorted(spaces)}); pass "
                "image_keys naming the camera keys, use obs_mode='pixels' or 'both' on our "
                "tasks, or RenderImageProvider(env)"
            )
        for k in self.keys:
            space = spaces[k]
            if len(space.shape) != 3 or space.shape[-1] != 3 or space.dtype != np.uint8:
                raise MissingImageError(
                    f"observation key {k!r} is {space}, not a uint8 (H, W, 3) image"
                )

    def __call__(self, obs: Any, info: dict) -> np.ndarray:
        try:
            return np.stack([np.asarray(obs[k]) for k in self.keys])
        except (KeyError, TypeError, IndexError) as exc:
            raise MissingImageError(
                f"observation holds no image key(s) {self.keys}; see ObservationImageProvider"
            ) from exc


class RenderImageProvider(ImageProvider):
    """Frames from ``env.render()`` of an env made with ``render_mode="rgb_array"`` (one view)."""

    reads_observation = False

    def __init__(self, env: gym.Env | None = None) -> None:
        self.env = env

    def bind(self, env: gym.Env) -> None:
        self.env = env

    def is_bound(self) -> bool:
        return self.env is not None

    def __call__(self, obs: Any, info: dict) -> np.ndarray:
        if self.env is None:
            raise MissingImageError("RenderImageProvider is not bound to an env; call bind(env)")
        if self.env.render_mode != "rgb_array":
            raise MissingImageError(
                f"env render_mode is {self.env.render_mode!r}; make the env with "
                "render_mode='rgb_array' so RenderImageProvider can read frames"
            )
        frame = self.env.render()
        if frame is None:
            raise MissingImageError("env.render() returned None; is render_mode='rgb_array'?")
        return np.asarray(frame, dtype=np.uint8)[None]


def default_image_provider(scorer) -> ObservationImageProvider:
    """Our tasks' camera keys, as many as ``scorer`` reads: ``image`` (and ``wrist_image``)."""
    return ObservationImageProvider(("image", "wrist_image")[: max(1, scorer.num_views)])


# -- poses ------------------------------------------------------------------------------------
class PoseProvider(ABC):
    """End-effector and target-object poses of one env, for POE's relative pose ``z``."""

    reads_observation: bool = True

    def bind(self, env: gym.Env) -> None:  # noqa: B027 - optional hook
        """Attach to the env the poses come from (needed only by simulator-reading providers)."""

    def is_bound(self) -> bool:
        """Whether it can serve poses now (a simulator-reading one: once it has an env)."""
        return self.reads_observation

    def yaw_symmetry(self, target: str | None) -> int:
        """Order of the target's symmetry about its z axis (folded by POE); 1 = none."""
        return 1

    @abstractmethod
    def __call__(self, obs: Any, info: dict, target: str | None) -> tuple[Pose, Pose] | None:
        """``(ee_pose, object_pose)`` for ``target`` (``None``: the provider's default object),
        or None when the poses cannot be seen this step (e.g. the target's AprilTag is
        occluded): POE then skips that transition and the next one."""


class ObservationPoseProvider(PoseProvider):
    """Poses from slices of observation keys (works in any VecEnv, including subprocesses).

    Args:
        ee: ``(key, start)``: the EE position at ``obs[key][start:start+3]`` and its wxyz
            quaternion at ``[start+3:start+7]``.
        objects: object name -> ``(key, start)`` in the same layout.
        default: object used when a stage names no target (default: the first of ``objects``).
        symmetry: object name -> yaw symmetry order (missing names: 1).
    """

    def __init__(
        self,
        ee: tuple[str, int],
        objects: dict[str, tuple[str, int]],
        default: str | None = None,
        symmetry: dict[str, int] | None = None,
    ) -> None:
        if not objects:
            raise MissingPoseError("ObservationPoseProvider needs at least one object")
        self.ee, self.objects = ee, dict(objects)
        self.default = default if default is not None else next(iter(self.objects))
        self.symmetry = dict(symmetry or {})

    def yaw_symmetry(self, target: str | None) -> int:
        return int(self.symmetry.get(target or self.default, 1))

    @staticmethod
    def _read(obs: Any, key: str, start: int, what: str) -> Pose:
        try:
            vec = np.asarray(obs[key], dtype=np.float64)
        except (KeyError, TypeError, IndexError) as exc:
            raise MissingPoseError(
                f"observation has no key {key!r} for the {what} pose; use obs_mode='state' or "
                "'both' on our tasks, or DiscoversePoseProvider(env) to read the simulator"
            ) from exc
        if vec.shape[-1] < start + 7:
            raise MissingPoseError(
                f"observation key {key!r} has {vec.shape[-1]} entries; the {what} pose needs "
                f"[{start}:{start + 7}] (position + wxyz quaternion)"
            )
        return vec[start : start + 3].copy(), vec[start + 3 : start + 7].copy()

    def __call__(self, obs: Any, info: dict, target: str | None) -> tuple[Pose, Pose]:
        name = target or self.default
        if name not in self.objects:
            raise MissingPoseError(
                f"no pose source for object {name!r}; known objects: {sorted(self.objects)}"
            )
        return self._read(obs, *self.ee, "end-effector"), self._read(obs, *self.objects[name], name)

    @classmethod
    def for_discoverse(cls, object_names: Sequence[str]) -> ObservationPoseProvider:
        """Our tasks' layout: TCP pose at ``proprio[7:14]``, objects at ``state[7 i : 7 i + 7]``."""
        objects = {name: ("state", 7 * i) for i, name in enumerate(object_names)}
        return cls(("proprio", 7), objects, symmetry=_discoverse_symmetry(object_names))


def _discoverse_symmetry(object_names: Sequence[str]) -> dict[str, int]:
    # cubes have 4-fold yaw symmetry, bars 2-fold; the jujube and the cup are round (no folding
    # is needed for a round object's yaw, and folding by 1 leaves it as is)
    out = {}
    for name in object_names:
        out[name] = 4 if name.startswith("cube") else 2 if name.startswith("bar") else 1
    return out


class DiscoversePoseProvider(PoseProvider):
    """Poses read from one of our tasks' simulator (works with ``obs_mode="pixels"``).

    Args:
        env: the env (any wrapper stack over a :class:`~evovla_sb3.envs.base.DiscoverseEnv`);
            may be given later through :meth:`bind`.
    """

    reads_observation = False

    def __init__(self, env: gym.Env | None = None) -> None:
        self._base = None
        if env is not None:
            self.bind(env)

    def bind(self, env: gym.Env) -> None:
        from evovla_sb3.envs.base import DiscoverseEnv

        base = env.unwrapped
        if not isinstance(base, DiscoverseEnv):
            raise MissingPoseError(
                f"DiscoversePoseProvider reads our tasks' simulator, but the env is "
                f"{type(base).__name__}; use ObservationPoseProvider or write a PoseProvider"
            )
        self._base = base
        self.symmetry = _discoverse_symmetry(base.object_names)

    def is_bound(self) -> bool:
        return self._base is not None

    def yaw_symmetry(self, target: str | None) -> int:
        return self.symmetry.get(target or self._default(), 1)

    def _default(self) -> str:
        return self._base.object_names[0]

    def __call__(self, obs: Any, info: dict, target: str | None) -> tuple[Pose, Pose]:
        if self._base is None:
            raise MissingPoseError("DiscoversePoseProvider is not bound to an env; call bind(env)")
        base = self._base
        physics = base.physics
        name = target or self._default()
        if name not in base.object_names:
            raise MissingPoseError(
                f"task {base.task_name!r} has no object {name!r}; its objects: {base.object_names}"
            )
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, base.data.site_xmat[physics.arm.site_id])
        adr = physics.free_qpos[name]
        obj = base.data.qpos[adr : adr + 7]
        return (physics.tcp.copy(), quat), (obj[:3].copy(), obj[3:7].copy())


#: ``info`` key of :class:`PosesInInfo`: ``{"ee": (7,), <object>: (7,), ...}``, position (m) then
#: wxyz quaternion, float64; privileged (the simulator's truth), never an observation key
POSES_KEY = "poses"


class PosesInInfo(gym.Wrapper):
    """Writes the simulator's end-effector and object poses into ``info["poses"]`` every step.

    For VecEnvs whose sub-envs live in other processes (``SubprocVecEnv``): the shaping reads
    the poses from ``info`` with :class:`InfoPoseProvider` instead of the simulator, and sees
    the terminal state too (the info of a done step is the terminal one).

    Example::

        env = PosesInInfo(gym.make("EvoVLA/Stack-v0", obs_mode="pixels"))
        obs, info = env.reset(seed=0)
        info["poses"]["ee"], info["poses"]["cube_a"]   # (7,) each: position, wxyz quaternion
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self._reader = DiscoversePoseProvider(env)  # MissingPoseError: not one of our tasks

    def _poses(self) -> dict[str, np.ndarray]:
        # on every env step: the TCP pose once, then each object's 7 qpos entries
        base = self.env.unwrapped
        (ee_pos, ee_quat), _ = self._reader(None, {}, None)
        out = {"ee": np.concatenate([ee_pos, ee_quat])}
        for name in base.object_names:
            adr = base.physics.free_qpos[name]
            out[name] = base.data.qpos[adr : adr + 7].copy()
        return out

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return obs, {**info, POSES_KEY: self._poses()}

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, POSES_KEY: self._poses()}


class InfoPoseProvider(PoseProvider):
    """Poses from ``info["poses"]`` (written by :class:`PosesInInfo`); works in any VecEnv.

    Args:
        objects: the object names ``info["poses"]`` holds, the first the default target.
        symmetry: object name -> yaw symmetry order (missing names: 1).
    """

    def __init__(self, objects: Sequence[str], symmetry: dict[str, int] | None = None) -> None:
        if not objects:
            raise MissingPoseError("InfoPoseProvider needs at least one object name")
        self.objects, self.symmetry = tuple(objects), dict(symmetry or {})

    @classmethod
    def for_discoverse(cls, object_names: Sequence[str]) -> InfoPoseProvider:
        """Our tasks' objects with their yaw symmetries (cubes 4, bars 2)."""
        return cls(object_names, _discoverse_symmetry(object_names))

    def yaw_symmetry(self, target: str | None) -> int:
        return int(self.symmetry.get(target or self.objects[0], 1))

    def __call__(self, obs: Any, info: dict, target: str | None) -> tuple[Pose, Pose]:
        poses = info.get(POSES_KEY) if isinstance(info, dict) else None
        if poses is None:
            raise MissingPoseError(
                f"info has no {POSES_KEY!r}: wrap each env in PosesInInfo (in the subprocess, "
                "inside the env factory), or use another pose provider"
            )
        name = target or self.objects[0]
        if name not in poses:
            raise MissingPoseError(f"info[{POSES_KEY!r}] has no object {name!r}: {sorted(poses)}")
        ee, obj = np.asarray(poses["ee"], np.float64), np.asarray(poses[name], np.float64)
        return (ee[:3].copy(), ee[3:7].copy()), (obj[:3].copy(), obj[3:7].copy())


def default_pose_provider(env: gym.Env) -> PoseProvider:
    """The pose provider for ``env`` when none is given: our tasks' simulator, else an error."""
    from evovla_sb3.envs.base import DiscoverseEnv

    if isinstance(env.unwrapped, DiscoverseEnv):
        return DiscoversePoseProvider(env)
    raise MissingPoseError(
        f"{type(env.unwrapped).__name__} has no default pose provider: POE needs the end-effector "
        "and object poses; pass pose_provider=ObservationPoseProvider(...) naming the "
        "observation slices, or a PoseProvider subclass (see evovla_sb3.wrappers.providers)"
    )


def pose_reader(
    providers: Sequence[PoseProvider],
    observations: Sequence,
    infos: Sequence[dict],
    terminal: Sequence[bool] | None = None,
):
    """The pose reader the shaping steps with (:class:`~evovla_sb3.rewards.shaping.ShapingStep`).

    ``read(i, target) -> (ee_pose, object_pose, yaw_symmetry)`` from env ``i``'s provider,
    observation and info, or None where the provider cannot see the poses this step, or where
    env ``i`` is ``terminal`` and its provider reads the simulator (an auto-reset VecEnv has
    already reset it: the terminal state is gone).
    """

    def read(i: int, target: str | None):
        provider = providers[i]
        if terminal is not None and terminal[i] and not provider.reads_observation:
            return None
        pose = provider(observations[i], infos[i], target)
        if pose is None:  # e.g. the target's tag is occluded: no transition this step
            return None
        return (*pose, provider.yaw_symmetry(target))

    return read
