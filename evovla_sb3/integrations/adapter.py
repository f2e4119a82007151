"""What a gymnasium env you own must declare to run the whole EvoVLA pipeline on it.

The pipeline for a built-in task knows where everything lives; for your env it asks an
:class:`EnvAdapter`, registered under the env's gymnasium id with :func:`register_adapter`:

* **poses** (POE, stage discovery): the end effector's and each object's pose, either written
  by the env into ``info["poses"]`` (``{"ee": (7,), "<object>": (7,)}``: position in m, then a
  wxyz quaternion, one world frame) or read by a :class:`~evovla_sb3.wrappers.providers.
  PoseProvider` the adapter builds (:class:`PosesToInfo` then writes ``info["poses"]`` for it, so
  the rest of the pipeline, subprocess envs included, reads only ``info``);
* **frames** (the stage scorer, calibration): ``env.render()`` by default (make the env with
  ``render_mode="rgb_array"``), or another image provider;
* **success**: ``info["is_success"]`` (gymnasium's convention) on the step it holds;
* optional: the gripper's opening (``info[gripper_key]``, m; without it discovery finds no
  grasp events), ground-truth stages (``info[stage_key]``, the furthest stage completed; without
  them the Hallucination Rate is undefined and reported as NaN), and a scripted ``expert`` for
  demonstrations (or pass your own policy to the collector). Near misses are not asked for: the
  evaluator of an env is calibrated from its demonstrations alone (the hard-negative texts stay
  in its loss; the built-in tasks add rendered near-miss frames).

Example::

    import gymnasium as gym
    from evovla_sb3.integrations.adapter import EnvAdapter, register_adapter

    gym.register("MyLab/Push-v0", entry_point="mylab.envs:PushEnv")
    register_adapter("MyLab/Push-v0", EnvAdapter(
        objects=("puck", "goal"), instruction="push the puck onto the goal"))
    # mylab's env writes info["poses"] = {"ee": ..., "puck": ..., "goal": ...} and
    # info["is_success"]; `evovla train --env mylab.envs:MyLab/Push-v0 ...` imports mylab.envs
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from evovla_sb3.errors import EvoVLAError
from evovla_sb3.wrappers.providers import (
    POSES_KEY,
    ImageProvider,
    InfoPoseProvider,
    MissingPoseError,
    PoseProvider,
    RenderImageProvider,
)

__all__ = [
    "EnvAdapter",
    "PosesToInfo",
    "UnknownEnvError",
    "adapter_for",
    "make_adapted_env",
    "register_adapter",
]

#: expert factory: (env, rng) -> policy(obs) -> action
ExpertFactory = Callable[[gym.Env, np.random.Generator], Callable[[Any], np.ndarray]]


class UnknownEnvError(EvoVLAError, ValueError):
    """A gymnasium id with no registered env, or no :class:`EnvAdapter` for it."""


@dataclass(frozen=True)
class EnvAdapter:
    """What the EvoVLA pipeline needs to know about one gymnasium env (module docstring).

    Args:
        objects: the object names poses are given for, the first POE's default target (a
            stage's target is the object its dictionary entry names).
        instruction: the task in words (the dictionary's ``task_description``).
        pose_provider: builds a provider for one env (None: the env writes ``info["poses"]``).
        image_provider: builds the frame source of one env (default ``env.render()``).
        num_views: camera views the image provider returns per frame (>= 1).
        success_key: the ``info`` key that is True on success.
        gripper_key: ``info`` key of the finger opening in m, or None (no gripper).
        stage_key: ``info`` key of the ground-truth stage completion flags (a bool array, one
            per dictionary stage, in its order: what our tasks call ``stage_complete``), or None
            (the Hallucination Rate is then undefined, NaN).
        symmetry: object name -> yaw symmetry order POE folds (missing: 1).
        expert: scripted policy factory for demonstrations, or None.
        final_info_keys: ``info`` keys whose value at an episode's last step evaluations
            average (e.g. a distance to the goal, for learning curves beside the success rate).
        make_kwargs: keyword arguments ``gym.make`` always gets (e.g. ``render_mode``).
    """

    objects: tuple[str, ...]
    instruction: str = ""
    pose_provider: Callable[[], PoseProvider] | None = None
    image_provider: Callable[[], ImageProvider] = RenderImageProvider
    num_views: int = 1
    success_key: str = "is_success"
    gripper_key: str | None = None
    stage_key: str | None = None
    symmetry: dict[str, int] = field(default_factory=dict)
    expert: ExpertFactory | None = None
    final_info_keys: tuple[str, ...] = ()
    make_kwargs: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        if not self.objects or not all(isinstance(o, str) and o for o in self.objects):
            raise EvoVLAError(f"EnvAdapter.objects={self.objects!r}: name at least one object")
        if "ee" in self.objects:
            raise EvoVLAError("EnvAdapter.objects must not contain 'ee' (the end effector's key)")
        if int(self.num_views) < 1:
            raise EvoVLAError(f"EnvAdapter.num_views={self.num_views}: must be >= 1")
        object.__setattr__(self, "objects", tuple(self.objects))

    def info_pose_provider(self) -> InfoPoseProvider:
        """The shaping's pose provider: ``info["poses"]`` (works in any VecEnv)."""
        return InfoPoseProvider(self.objects, self.symmetry)


_ADAPTERS: dict[str, EnvAdapter] = {}
#: the ids we ship an adapter for -> the module that registers it (imported on first use)
SHIPPED_ADAPTERS = {"EvoVLA/SparsePusher-v0": "evovla_sb3.integrations.sparse_pusher"}


def register_adapter(env_id: str, adapter: EnvAdapter) -> None:
    """Declare ``adapter`` for the gymnasium id ``env_id`` (a later call replaces it)."""
    if not isinstance(adapter, EnvAdapter):
        raise TypeError(f"register_adapter needs an EnvAdapter, got {type(adapter).__name__}")
    _ADAPTERS[env_id] = adapter


def _split(env_id: str) -> tuple[str | None, str]:
    """``"pkg.mod:Name-v0"`` -> (``"pkg.mod"``, ``"Name-v0"``), gymnasium's module prefix."""
    module, sep, name = env_id.rpartition(":")
    return (module, name) if sep and module else (None, env_id)


def adapter_for(env_id: str) -> EnvAdapter:
    """The adapter registered for ``env_id``, importing its ``module:`` prefix first if any."""
    module, name = _split(env_id)
    if module is not None:
        try:
            importlib.import_module(module)
        except ImportError as err:
            raise UnknownEnvError(
                f"--env {env_id}: cannot import {module!r} ({err}); install it or fix the prefix"
            ) from err
    if name not in _ADAPTERS and name in SHIPPED_ADAPTERS:
        importlib.import_module(SHIPPED_ADAPTERS[name])  # registers the env and its adapter
    if name not in _ADAPTERS:
        known = ", ".join(sorted(_ADAPTERS)) or "none"
        raise UnknownEnvError(
            f"no EnvAdapter is registered for {name!r} (registered: {known}); call "
            "evovla_sb3.integrations.adapter.register_adapter(id, EnvAdapter(...)) in the "
            "module that registers the env, and pass --env module:ID so it is imported"
        )
    return _ADAPTERS[name]


class PosesToInfo(gym.Wrapper):
    """Writes a pose provider's end-effector and object poses into ``info["poses"]``.

    The pipeline reads poses from ``info`` only, so an env whose poses come from its simulator
    runs in subprocesses too and its demonstrations record them. An env that already writes
    ``info["poses"]`` needs no wrapper.

    Example::

        env = PosesToInfo(make_sparse_pusher(), PusherPoseProvider(), ("object", "goal"))
        obs, info = env.reset(seed=0)
        info["poses"]["ee"], info["poses"]["object"]   # (7,) each: position, wxyz quaternion
    """

    def __init__(self, env: gym.Env, provider: PoseProvider, objects: Sequence[str]) -> None:
        super().__init__(env)
        self.provider, self.objects = provider, tuple(objects)
        provider.bind(env)

    def _poses(self, obs, info) -> dict[str, np.ndarray]:
        out = {}
        for name in self.objects:
            ee, pose = self.provider(obs, info, name)
            out[name] = np.concatenate(pose).astype(np.float64)
        out["ee"] = np.concatenate(ee).astype(np.float64)
        return out

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return obs, {**info, POSES_KEY: self._poses(obs, info)}

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, POSES_KEY: self._poses(obs, info)}


def make_adapted_env(env_id: str, adapter: EnvAdapter | None = None, **kwargs) -> gym.Env:
    """``gym.make(env_id)`` with the adapter's ``make_kwargs``, its poses in ``info["poses"]``.

    Raises :class:`UnknownEnvError` for an id gymnasium does not know, and
    :class:`~evovla_sb3.wrappers.providers.MissingPoseError` if the first reset has no poses.
    """
    adapter = adapter if adapter is not None else adapter_for(env_id)
    try:
        env = gym.make(env_id, **{**adapter.make_kwargs, **kwargs})
    except gym.error.Error as err:
        raise UnknownEnvError(f"--env {env_id}: gymnasium cannot make it ({err})") from err
    if adapter.pose_provider is not None:
        env = PosesToInfo(env, adapter.pose_provider(), adapter.objects)
    return env


def check_poses(info: dict, adapter: EnvAdapter, env_id: str) -> None:
    """Raise a :class:`MissingPoseError` naming the fix if ``info`` lacks a declared pose."""
    poses = info.get(POSES_KEY)
    missing = (
        ["ee", *adapter.objects]
        if not isinstance(poses, dict)
        else [k for k in ("ee", *adapter.objects) if k not in poses]
    )
    if missing:
        raise MissingPoseError(
            f"{env_id}: info[{POSES_KEY!r}] lacks {missing}; write them in the env's info or give "
            "its EnvAdapter a pose_provider"
        )
