"""gymnasium's built-in ``Pusher-v5`` under the EvoVLA shaping stack: env, frames, poses.

Pusher is a 7-joint arm that pushes a cylinder (body ``object``) onto a goal (body ``goal``);
its action is 7 joint torques in [-2, 2] (POE reads any 7-D action) and its observation a flat
23-vector, which holds no camera frame and no orientation. So both providers read the simulator
of ``env.unwrapped``, not the observation:

* frames: :class:`GymMujocoImageProvider`, a :class:`~evovla_sb3.wrappers.providers.
  RenderImageProvider` (one view, ``env.render()``) that refuses at construction, not at the
  first step, an env made without ``render_mode="rgb_array"``. gymnasium's renderer already
  returns frames upright.
* poses: :class:`PusherPoseProvider`, ``data.xpos`` / ``data.xquat`` (wxyz) of the ``tips_arm``
  body (the end effector, the "fingertip" of Pusher's observation and reward) and of the
  target body.

Being simulator-reading, both must be bound to their env (``shape_env`` does it; give
:class:`~evovla_sb3.wrappers.vec.VecEvoVLAReward` one of each per DummyVecEnv sub-env), and
neither can see the terminal state of an auto-reset VecEnv episode (POE skips that transition).

Pose frames. ``tips_arm`` sits at the wrist; its frame is the world frame when every joint is at
0 (the reset pose), with x pointing along the fork to the tips. The cylinder only slides, so its
orientation is always the identity. POE's relative rotation ``R_tip^T R_obj GRIPPER_DOWN`` would
then be exactly the half turn about y at every reset (measured: |rotvec| = pi), the axis-angle
flip. The provider therefore right-multiplies a fixed half turn about the tip's y axis
(:data:`TIP_TO_TCP`, = ``GRIPPER_DOWN``): the reset pose reads as the identity rotation
(measured: 0.0 rad) and the corrected frame's z points down, like our TCP. The correction has no
translation; ``z[:3]`` is the object's position in that frame (tip x and z negated). Random
torques still swing the wrist through large angles: that is motion, not the convention.

Rendering. Pusher's light casts shadows, which cost ~45 ms a frame on a CPU (measured at 64x64:
~19 frames/s with shadows, ~116 without); ``fast_render=True`` turns shadows, reflection and
multisampling off. The default camera looks from 4 m away, where the cylinder is a pixel or two
at 64x64; :data:`PUSHER_CAMERA` frames the arm, the cylinder and the goal.

Example::

    from evovla_sb3.integrations import load_integration_dictionary
    from evovla_sb3.integrations.gymnasium_mujoco import (
        GymMujocoImageProvider, PusherPoseProvider, make_pusher)
    from evovla_sb3.wrappers import shape_env

    env = shape_env(make_pusher(image_size=64), one_view_scorer,
                    load_integration_dictionary("pusher"),
                    image_provider=GymMujocoImageProvider(),
                    pose_provider=PusherPoseProvider())
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from evovla_sb3.errors import InvalidConfigError
from evovla_sb3.rewards.pose import quat_mul
from evovla_sb3.wrappers.providers import (
    MissingImageError,
    MissingPoseError,
    Pose,
    PoseProvider,
    RenderImageProvider,
)

__all__ = [
    "PUSHER_CAMERA",
    "TIP_TO_TCP",
    "GymMujocoImageProvider",
    "PusherPoseProvider",
    "make_pusher",
]

#: free camera above the table, looking down at 60 deg across the arm, cylinder and goal
PUSHER_CAMERA = {
    "trackbodyid": -1,
    "distance": 1.6,
    "elevation": -60.0,
    "azimuth": 90.0,
    "lookat": np.array([0.3, -0.2, -0.3]),
}
#: tips_arm frame -> POE's TCP convention: a half turn about the tip's y axis, wxyz
TIP_TO_TCP = np.array([0.0, 0.0, 1.0, 0.0])

_FIX_RENDER = (
    "make the env with render_mode='rgb_array' (and small width/height), e.g. "
    "gym.make('Pusher-v5', render_mode='rgb_array', width=64, height=64), or use "
    "evovla_sb3.integrations.make_pusher()"
)


def make_pusher(
    image_size: int = 64,
    max_episode_steps: int | None = None,
    camera: dict | None = None,
    fast_render: bool = True,
    **kwargs,
) -> gym.Env:
    """``gym.make("Pusher-v5")`` rendering ``image_size`` square rgb frames (see module doc).

    Args:
        image_size: frame side in pixels, int in [16, 512] (gymnasium's ``width``/``height``).
        max_episode_steps: episode cap (None: Pusher's registered 100 steps).
        camera: ``default_camera_config`` of the renderer (default :data:`PUSHER_CAMERA`).
        fast_render: turn shadows, reflection and multisampling off (~6x faster frames on a
            CPU). The renderer is created at the first ``render()``, after this.
        **kwargs: passed to ``gym.make`` (Pusher-v5's reward weights, ``frame_skip``, ...).

    Returns:
        the env (seed it with ``reset(seed=...)``, as any gymnasium env).
    """
    if isinstance(image_size, bool) or not isinstance(image_size, int):
        raise InvalidConfigError(f"image_size={image_size!r}: must be an int in [16, 512]")
    if not 16 <= image_size <= 512:
        raise InvalidConfigError(f"image_size={image_size}: must be in [16, 512]")
    env = gym.make(
        "Pusher-v5",
        render_mode="rgb_array",
        width=image_size,
        height=image_size,
        default_camera_config=dict(camera if camera is not None else PUSHER_CAMERA),
        max_episode_steps=max_episode_steps,
        **kwargs,
    )
    if fast_render:
        model = env.unwrapped.model
        model.light_castshadow[:] = 0
        model.mat_reflectance[:] = 0.0
        model.vis.quality.offsamples = 0
    return env


class GymMujocoImageProvider(RenderImageProvider):
    """``env.render()`` frames of a gymnasium MuJoCo env (one view), checked when bound.

    Args:
        env: the env (made with ``render_mode="rgb_array"``); may be given later by
            :meth:`bind`, which the shaping wrappers call.
    """

    def __init__(self, env: gym.Env | None = None) -> None:
        super().__init__(None)
        if env is not None:
            self.bind(env)

    def bind(self, env: gym.Env) -> None:
        mode = getattr(env, "render_mode", None)
        if mode != "rgb_array":
            raise MissingImageError(
                f"{type(env.unwrapped).__name__} has render_mode={mode!r}, so it gives no camera "
                f"frame for the stage scorer: {_FIX_RENDER}"
            )
        super().bind(env)


class PusherPoseProvider(PoseProvider):
    """Pusher's ``tips_arm`` pose and a target body's pose from ``env.unwrapped.data``.

    Args:
        env: the Pusher env (any wrapper stack over gymnasium's ``PusherEnv``); may be given
            later by :meth:`bind`.
        ee_body: end-effector body name (``"tips_arm"``).
        objects: body name -> yaw symmetry order (default ``{"object": 1, "goal": 1}``: round
            and never rotating, nothing to fold). Names are the dictionary's ``targets``; the
            first is the default target.
        correction: wxyz quaternion right-multiplied onto the end-effector orientation
            (default :data:`TIP_TO_TCP`; ``(1, 0, 0, 0)`` reads ``data.xquat`` unchanged).
    """

    reads_observation = False

    def __init__(
        self,
        env: gym.Env | None = None,
        ee_body: str = "tips_arm",
        objects: dict[str, int] | None = None,
        correction=tuple(TIP_TO_TCP),
    ) -> None:
        self.ee_body = ee_body
        self.objects = dict(objects if objects is not None else {"object": 1, "goal": 1})
        if not self.objects:
            raise MissingPoseError("PusherPoseProvider needs at least one object body name")
        self.default = next(iter(self.objects))
        corr = np.asarray(correction, dtype=np.float64)
        if corr.shape != (4,) or not np.isfinite(corr).all() or np.linalg.norm(corr) < 1e-9:
            raise InvalidConfigError(f"correction={correction!r}: must be a wxyz quaternion")
        self.correction = corr / np.linalg.norm(corr)
        self._data = None
        self._ids: dict[str, int] = {}
        if env is not None:
            self.bind(env)

    def bind(self, env: gym.Env) -> None:
        base = env.unwrapped
        model, data = getattr(base, "model", None), getattr(base, "data", None)
        if not isinstance(model, mujoco.MjModel) or not isinstance(data, mujoco.MjData):
            raise MissingPoseError(
                f"PusherPoseProvider reads a gymnasium MuJoCo env's model/data, but the env is "
                f"{type(base).__name__}; use ObservationPoseProvider or write a PoseProvider"
            )
        ids = {}
        for name in (self.ee_body, *self.objects):
            body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
            if body < 0:
                bodies = [model.body(i).name for i in range(model.nbody)]
                raise MissingPoseError(
                    f"{type(base).__name__} has no body {name!r}; its bodies: {bodies}"
                )
            ids[name] = body
        self._data, self._ids = data, ids

    def yaw_symmetry(self, target: str | None) -> int:
        return int(self.objects.get(target or self.default, 1))

    def __call__(self, obs: Any, info: dict, target: str | None) -> tuple[Pose, Pose]:
        if self._data is None:
            raise MissingPoseError("PusherPoseProvider is not bound to an env; call bind(env)")
        name = target or self.default
        if name not in self.objects:
            raise MissingPoseError(
                f"no pose source for object {name!r}; PusherPoseProvider knows "
                f"{sorted(self.objects)} (pass objects={{{name!r}: symmetry, ...}})"
            )
        data, ee, obj = self._data, self._ids[self.ee_body], self._ids[name]
        ee_quat = quat_mul(data.xquat[ee].astype(np.float64), self.correction)
        return (data.xpos[ee].copy(), ee_quat), (data.xpos[obj].copy(), data.xquat[obj].copy())
