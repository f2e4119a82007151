"""Base class of the Discoverse-L tasks: spaces, stepping, rendering, stages, success, safety.

A task subclass supplies its scene objects, initial-condition randomization, ground-truth
stages, success predicate and expert plan (see ``tasks/stack.py`` for the shortest one); this
class does everything that is the same for all three.

Observation (a ``Dict``; which keys depends on ``obs_mode``):

* ``image`` / ``wrist_image``: third-person and wrist RGB, ``uint8 (H, W, 3)`` (pixels, both);
* ``proprio`` (28): 6 joint angles (rad), pad opening (m), TCP position (m) and wxyz quaternion
  (the first 14, as in the first version), then 6 joint velocities (rad/s), the opening's velocity
  (m/s), the TCP's world-frame linear (m/s) and angular (rad/s) velocity and the summed gripper
  force (N, negative while squeezing): ``PROPRIO_LAYOUT`` names the slices;
* ``state``: position and wxyz quaternion of every manipulated object (state, both). It is
  privileged: EvoVLAPolicy refuses it unless told ``allow_privileged=True``.

``info`` from reset on always holds ``is_success`` (bool), ``stage_gt`` (int, evaluation-only),
``stage_complete`` (bool array, evaluation-only), ``unstable`` (0, or the reason code below) and
``instruction`` (str).
"""

from __future__ import annotations

import atexit
import contextlib
import os
import weakref
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from evovla_sb3.envs.arm import FINGER_STROKE, HOME_QPOS, JOINT_LIMITS
from evovla_sb3.envs.controller import ACTION_DIM
from evovla_sb3.envs.expert import ExpertState
from evovla_sb3.envs.ground_truth import Stage, StageTracker
from evovla_sb3.envs.physics import Physics
from evovla_sb3.envs.scene import N_SUBSTEPS, SceneSpec, build_model
from evovla_sb3.errors import (
    InvalidActionError,
    InvalidConfigError,
    InvalidObsModeError,
    RenderingError,
)

OBS_MODES = ("state", "pixels", "both")
WORLD_BOUND = 5.0  # m, |position| bound of the observation space (the table plane stops falls)
SOFT_LIMIT_MARGIN = 0.05  # rad or m beyond a joint limit that the observation space admits
#: slices of ``obs["proprio"]``; code that reads the first 14 values keeps working
PROPRIO_LAYOUT = {
    "joints": slice(0, 6),
    "opening": slice(6, 7),
    "tcp_pos": slice(7, 10),
    "tcp_quat": slice(10, 14),
    "joint_vel": slice(14, 20),
    "opening_vel": slice(20, 21),
    "tcp_linvel": slice(21, 24),
    "tcp_angvel": slice(24, 27),
    "grip_force": slice(27, 28),
}
PROPRIO_DIM = 28
#: bounds of the velocity and force entries (the simulator clips nothing; values beyond these
#: are physically implausible for the arm and are clipped into the space)
MAX_JOINT_VEL, MAX_OPENING_VEL, MAX_TCP_LINVEL, MAX_TCP_ANGVEL = 20.0, 2.0, 5.0, 20.0
MAX_GRIP_FORCE = 40.0  # N, both finger servos at their force range
#: smallest q01..q99 span normalization gives each proprio entry (units of the layout): what a
#: policy should resolve, not the jitter of quantities the demos hold still (the gripper's
#: roll stays within 1e-3 of top-down in every demo)
PROPRIO_MIN_SPAN = np.array(
    [0.1] * 6 + [0.01] + [0.02] * 3 + [0.1] * 4 + [1.0] * 6 + [0.1] + [0.1] * 3 + [1.0] * 3 + [2.0]
)
SUCCESS_CLEARANCE = 0.03  # m, gripper-to-object distance required for success
SUCCESS_MIN_OPENING = 0.05  # m, the gripper counts as open above this pad-to-pad opening

#: ``info["unstable"]`` codes: 0 stable, 1 non-finite state, 2 MuJoCo instability warning.
UNSTABLE_NONFINITE, UNSTABLE_WARNING = 1, 2
_INSTABILITY_WARNINGS = np.array(
    [
        int(mujoco.mjtWarning.mjWARN_BADQPOS),
        int(mujoco.mjtWarning.mjWARN_BADQVEL),
        int(mujoco.mjtWarning.mjWARN_BADQACC),
    ]
)


def _image_hw(image_size) -> tuple[int, int]:
    if isinstance(image_size, int | np.integer):
        hw = (int(image_size), int(image_size))
    else:
        hw = tuple(int(v) for v in image_size)
    if len(hw) != 2 or min(hw) < 16 or max(hw) > 1024:
        raise InvalidConfigError(
            f"image_size={image_size!r} is not valid: use an int or (height, width) with each "
            "side in [16, 1024], e.g. image_size=128."
        )
    return hw


# Envs with live renderers. An EGL context still alive at interpreter teardown prints a traceback,
# so whatever the user forgot to close is closed at exit. The hook is registered after the first
# renderer exists, i.e. after mujoco.egl registered its own eglTerminate hook, so it runs first.
_LIVE_ENVS: weakref.WeakSet = weakref.WeakSet()
_EXIT_HOOK_REGISTERED = False
_LLVM_ORDER_FIXED = False


def _close_live_envs() -> None:
    for env in list(_LIVE_ENVS):
        env.close()


def _load_llvm_users_first() -> None:
    """Import torch's compiler stack (and the LLVM inside triton) before the first GL context.

    Mesa's software renderer (llvmpipe) loads its own LLVM. If it is loaded first, the later
    import of triton, which torch does when the first optimizer is built (e.g. by PPO), crashes
    the process with a segmentation fault (measured here: GL context, then ``torch.optim.Adam``).
    The other order works, so the one-off ~1 s import happens here, once, before any renderer.
    """
    global _LLVM_ORDER_FIXED
    if _LLVM_ORDER_FIXED:
        return
    _LLVM_ORDER_FIXED = True
    with contextlib.suppress(ImportError):
        import torch._dynamo  # noqa: F401


def _track_renderer_owner(env) -> None:
    global _EXIT_HOOK_REGISTERED
    _LIVE_ENVS.add(env)
    if not _EXIT_HOOK_REGISTERED:
        atexit.register(_close_live_envs)
        _EXIT_HOOK_REGISTERED = True


def _pose_space(n: int) -> spaces.Box:
    """n stacked (position, wxyz quaternion) poses; positions within the floor-bounded world."""
    one = np.array([WORLD_BOUND] * 3 + [1.0] * 4, dtype=np.float32)
    return spaces.Box(-np.tile(one, n), np.tile(one, n), dtype=np.float32)


def _proprio_space() -> spaces.Box:
    # MuJoCo joint limits are soft constraints: the angles can pass them by a little
    m = SOFT_LIMIT_MARGIN
    rates = np.array(
        [MAX_JOINT_VEL] * 6
        + [MAX_OPENING_VEL]
        + [MAX_TCP_LINVEL] * 3
        + [MAX_TCP_ANGVEL] * 3
        + [MAX_GRIP_FORCE]
    )
    low = np.concatenate([JOINT_LIMITS[:, 0] - m, [-m], [-WORLD_BOUND] * 3, [-1.0] * 4, -rates])
    high = np.concatenate(
        [JOINT_LIMITS[:, 1] + m, [2 * FINGER_STROKE + m], [WORLD_BOUND] * 3, [1.0] * 4, rates]
    )
    return spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)


class DiscoverseEnv(gym.Env, ABC):
    """A Discoverse-L manipulation task on the AIRBOT-Play-like arm.

    Args:
        obs_mode: ``"state"`` (proprio + object poses), ``"pixels"`` (two cameras + proprio) or
            ``"both"``.
        image_size: camera resolution, an int or ``(height, width)``, 16..1024 (default 128).
        render_mode: ``None`` or ``"rgb_array"`` (the third-person view at ``render_size``).
        render_size: ``(height, width)`` of :meth:`render` frames (default 256x256).
        scene_edits: callables that edit the parsed ``mujoco.MjSpec`` before it compiles, in
            order (e.g. :class:`~evovla_sb3.deploy.sim_tags.TagScene`: AprilTags and a tag
            camera); default none.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 20}

    #: set by subclasses
    task_name: ClassVar[str] = ""
    instruction: ClassVar[str] = ""
    max_episode_steps: ClassVar[int] = 400
    object_names: ClassVar[tuple[str, ...]] = ()

    def __init__(
        self,
        obs_mode: str = "state",
        image_size: int | tuple[int, int] = 128,
        render_mode: str | None = None,
        render_size: int | tuple[int, int] = 256,
        scene_edits: Sequence[Callable[[mujoco.MjSpec], None]] = (),
    ):
        if obs_mode not in OBS_MODES:
            raise InvalidObsModeError(
                f"obs_mode={obs_mode!r} is not valid; choose one of {', '.join(OBS_MODES)}."
            )
        if render_mode not in (None, "rgb_array"):
            raise InvalidConfigError(
                f"render_mode={render_mode!r} is not supported; use None or 'rgb_array'."
            )
        self.obs_mode, self.render_mode = obs_mode, render_mode
        self.image_hw, self.render_hw = _image_hw(image_size), _image_hw(render_size)
        self.model = build_model(self.scene(), scene_edits)
        self.data = mujoco.MjData(self.model)
        self.physics = Physics(self.model, self.data, self.object_names)
        self.stages: list[Stage] = self.ground_truth_stages()
        self.tracker = StageTracker(self.stages)
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self._state_buf = np.zeros(7 * len(self.object_names))
        self._last_obs: dict[str, np.ndarray] | None = None
        self._warnings = np.zeros(len(_INSTABILITY_WARNINGS), dtype=np.int64)

        obs = {"proprio": _proprio_space()}
        self._twist_buf = np.zeros(6)
        self._rate_low, self._rate_high = obs["proprio"].low[14:], obs["proprio"].high[14:]
        if obs_mode in ("state", "both"):
            obs["state"] = _pose_space(len(self.object_names))
        if obs_mode in ("pixels", "both"):
            img = spaces.Box(0, 255, (*self.image_hw, 3), np.uint8)
            obs["image"], obs["wrist_image"] = img, img
        self.observation_space = spaces.Dict(obs)
        self.action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)

    # -- to be provided by tasks -----------------------------------------------------------------
    @abstractmethod
    def scene(self) -> SceneSpec:
        """The task's objects and camera placement."""

    @abstractmethod
    def randomize(self, rng: np.random.Generator) -> None:
        """Place the objects for a new episode; all draws through ``rng``."""

    @abstractmethod
    def ground_truth_stages(self) -> list[Stage]:
        """The ordered ground-truth stages, aligned with :meth:`expert_plan`."""

    @abstractmethod
    def task_success(self) -> bool:
        """The task predicate alone (success also needs an open, clear gripper)."""

    @abstractmethod
    def expert_plan(self) -> list[ExpertState]:
        """A fresh list of expert states for the current episode."""

    def expert_moves(self) -> list:
        """The task's pick-and-place moves (:class:`~evovla_sb3.envs.pick_place.PickPlace`),
        in plan order: the expert redoes a move whose result no longer stands."""
        return []

    # -- properties ------------------------------------------------------------------------------
    @property
    def num_stages(self) -> int:
        return len(self.stages)

    @property
    def stage_names(self) -> list[str]:
        return [s.name for s in self.stages]

    # -- gym API ---------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        self.physics.arm.reset(HOME_QPOS)
        self.randomize(self.np_random)
        mujoco.mj_forward(self.model, self.data)
        self.physics.initial_pos = {n: self.physics.pos(n).copy() for n in self.object_names}
        self.tracker.reset()
        self._warnings[:] = self._warning_counts()
        obs = self._observe()
        self._last_obs = obs
        return obs, self._info(success=False, unstable=0)

    def step(self, action):
        action = self._check_action(action)
        self.physics.arm.apply(action)
        mujoco.mj_step(self.model, self.data, N_SUBSTEPS)
        unstable = self._instability()
        if unstable:
            # Never hand SB3 a NaN observation to bootstrap from: repeat the last finite one.
            info = self._info(success=False, unstable=unstable)
            return self._last_obs, 0.0, False, True, info
        success = self._success()
        self.tracker.update(self.physics, success)
        obs = self._observe()
        self._last_obs = obs
        return obs, float(success), success, False, self._info(success, 0)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return self.render_camera("third_person", self.render_hw)

    def close(self):
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()

    # -- internals -------------------------------------------------------------------------------
    def _check_action(self, action) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (ACTION_DIM,):
            raise InvalidActionError(
                f"action has shape {a.shape}; {self.task_name} expects shape ({ACTION_DIM},): "
                "[dx, dy, dz, drx, dry, drz, gripper] in [-1, 1]."
            )
        if not np.isfinite(a).all():
            raise InvalidActionError(
                f"action {a.tolist()} holds NaN or infinite values; every entry must be a finite "
                "number in [-1, 1] (values outside are clipped)."
            )
        return a

    def _warning_counts(self) -> np.ndarray:
        return self.data.warning.number[_INSTABILITY_WARNINGS]

    def _instability(self) -> int:
        counts = self._warning_counts()
        if (counts != self._warnings).any():
            self._warnings[:] = counts
            return UNSTABLE_WARNING
        if not (np.isfinite(self.data.qpos).all() and np.isfinite(self.data.qvel).all()):
            return UNSTABLE_NONFINITE
        return 0

    def _success(self) -> bool:
        if not self.task_success() or self.physics.opening < SUCCESS_MIN_OPENING:
            return False
        return self.physics.gripper_clear(self.object_names, SUCCESS_CLEARANCE)

    def render_camera(self, camera: str, hw: tuple[int, int] | None = None) -> np.ndarray:
        """RGB frame ``(H, W, 3) uint8`` of ``camera`` (``third_person`` or ``wrist``).

        Renderers are created lazily per resolution and freed by :meth:`close`.
        """
        hw = self.image_hw if hw is None else hw
        renderer = self._renderers.get(hw)
        if renderer is None:
            _load_llvm_users_first()
            try:
                renderer = mujoco.Renderer(self.model, *hw)
            except mujoco.FatalError as err:
                raise RenderingError(
                    f"offscreen rendering failed ({err}). MUJOCO_GL is "
                    f"{os.environ.get('MUJOCO_GL')!r}: set MUJOCO_GL=egl in the environment, or "
                    "import evovla_sb3 before mujoco, and install an EGL library "
                    "(Debian: libegl1 libegl-mesa0 libgl1-mesa-dri)."
                ) from err
            self._renderers[hw] = renderer
            _track_renderer_owner(self)
        renderer.update_scene(self.data, camera=camera)
        return renderer.render()

    def _observe(self) -> dict[str, np.ndarray]:
        d, arm = self.data, self.physics.arm
        proprio = np.empty(PROPRIO_DIM, dtype=np.float32)
        proprio[:6] = d.qpos[arm.qpos_idx]
        proprio[6] = arm.finger_opening
        proprio[7:10] = arm.tcp_pos
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, d.site_xmat[arm.site_id])
        proprio[10:14] = quat
        proprio[14:20] = d.qvel[arm.dof_idx]
        proprio[20] = self.physics.opening_velocity
        proprio[21:27] = self.physics.tcp_velocity(self._twist_buf)
        proprio[27] = self.physics.grip_force_signed
        np.clip(proprio[14:], self._rate_low, self._rate_high, out=proprio[14:])
        obs = {"proprio": proprio}
        if self.obs_mode != "pixels":
            obs["state"] = self.physics.object_state(self._state_buf).astype(np.float32)
        if self.obs_mode != "state":
            obs["image"] = self.render_camera("third_person")
            obs["wrist_image"] = self.render_camera("wrist")
        return obs

    def _info(self, success: bool, unstable: int) -> dict[str, Any]:
        return {
            "is_success": bool(success),
            "stage_gt": int(self.tracker.furthest),
            "stage_complete": self.tracker.complete.copy(),
            "unstable": int(unstable),
            "instruction": self.instruction,
        }
