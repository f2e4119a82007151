"""robosuite's Lift (Panda, OSC_POSE) under the EvoVLA shaping stack: env, images, poses.

:func:`make_robosuite_lift` builds robosuite 1.5's ``Lift`` with a Panda arm and its default
composite controller (``BASIC`` with an ``OSC_POSE`` arm: 6 end-effector deltas + 1 gripper
command = the 7-D action POE expects) and wraps it in :class:`RobosuiteGymEnv`, a
``robosuite.wrappers.GymWrapper`` kept un-flattened: the observation is a ``Dict`` holding the
two camera frames, the four pose observables and robosuite's ``robot0_proprio-state`` and
``object-state`` vectors. Because frames and poses are *in the observation*, both providers read
the observation (``reads_observation = True``): they work in any VecEnv (subprocesses included)
and see the terminal observation of an auto-reset episode, so POE and SAR score the last step too.

Images. robosuite renders with OpenGL's origin at the bottom-left, so with its default
``macros.IMAGE_CONVENTION = "opengl"`` every frame is **upside down** relative to the usual
top-left convention (and to our tasks' frames). :class:`RobosuiteImageProvider` flips them back
(``frame[::-1]``) for the scorer; the policy's observation is left as robosuite made it.

Poses (robosuite quaternions are **xyzw**; the provider returns wxyz, MuJoCo's and POE's order).
The end effector is robosuite's grip site (``robot0_eef_pos``) with the site's orientation
(``robot0_eef_quat_site``); ``robot0_eef_quat`` is the *hand body's* orientation, which robosuite
documents as inconsistent with ``eef_pos`` (issue #298), so it is not used by default. At the
Panda's home pose the site frame is ``[[0, 1, 0], [1, 0, 0], [0, 0, -1]]`` in the world (z points
down, like our TCP), i.e. a quarter turn about z away from POE's ``GRIPPER_DOWN`` =
``diag(-1, 1, -1)``. The provider right-multiplies a fixed quarter turn about the site's own z
(:data:`SITE_TO_TCP`), so that robosuite's nominal top-down grasp reads like ours: the rotation
part of ``z`` is the identity for an upright cube at the gripper's yaw, far from the axis-angle
flip at pi. Measured at reset (seeds 0-4): the corrected frame is 0.09-0.19 rad from
``GRIPPER_DOWN`` (the Panda's home pose is tilted), the uncorrected one 1.48-1.61 rad. The
correction has no translation: ``z[:3]`` is the cube's position in the re-axed grip-site frame
(at reset ``(-0.04..-0.10, ~0, 0.18-0.21)`` m: 18-21 cm below the grip site along its z, and
4-10 cm ahead of it in world x, since TCP x is world -x as in ``GRIPPER_DOWN``).
Lift places the cube at a uniformly random yaw, so the rotation part of ``z`` at reset is the
cube's yaw relative to the gripper: up to 2.9 rad unfolded, 0.19-0.64 rad after POE folds the
cube's 4-fold symmetry (``yaw_symmetry("cube") == 4``). Folding maps the relative twist into
[-45, 45) deg, so a policy that turns the gripper across +-45 deg relative to the cube makes
``z`` jump by pi/2 (seen in random-rotation rollouts as forward-loss spikes of ~1 against ~0.01).

Speed. robosuite's scene renders slowly on a CPU (Mesa llvmpipe): measured here, two 64x64
cameras cost ~60 ms a frame, mostly the table's reflection and 4x multisampling. With
``fast_render=True`` (default) the factory turns both off (``mat_reflectance = 0``,
``offsamples = 0``, a framebuffer of the camera size): ~3x faster steps, slightly plainer frames.
Resets are soft (``hard_reset=False``: the sim is not rebuilt, so the render settings persist and
resets take ~30 ms), which fixes the cube's size per env instance (robosuite draws it per model).

Example::

    from evovla_sb3.integrations import load_integration_dictionary
    from evovla_sb3.integrations.robosuite_env import (
        RobosuiteImageProvider, RobosuitePoseProvider, make_robosuite_lift)
    from evovla_sb3.wrappers import shape_env

    env = shape_env(make_robosuite_lift(image_size=64, seed=0), scorer,
                    load_integration_dictionary("lift"),
                    image_provider=RobosuiteImageProvider(),
                    pose_provider=RobosuitePoseProvider())
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from evovla_sb3.errors import InvalidConfigError
from evovla_sb3.extras import require
from evovla_sb3.rewards.pose import quat_mul
from evovla_sb3.wrappers.providers import (
    MissingImageError,
    MissingPoseError,
    ObservationImageProvider,
    Pose,
    PoseProvider,
)

# the [robosuite] extra; the check names the pip install when it is missing
robosuite = require("robosuite", extra="robosuite", feature="the robosuite Lift integration")
from robosuite import macros  # noqa: E402
from robosuite.wrappers import GymWrapper  # noqa: E402

__all__ = [
    "LIFT_CAMERAS",
    "POSE_KEYS",
    "SITE_TO_TCP",
    "STATE_KEYS",
    "RobosuiteGymEnv",
    "RobosuiteImageProvider",
    "RobosuitePoseProvider",
    "make_robosuite_lift",
    "xyzw_to_wxyz",
]

LIFT_CAMERAS = ("agentview", "robot0_eye_in_hand")  # third-person, wrist: our scorers' order
POSE_KEYS = ("robot0_eef_pos", "robot0_eef_quat_site", "cube_pos", "cube_quat")
STATE_KEYS = ("robot0_proprio-state", "object-state")
#: grip-site frame -> POE's TCP convention: a quarter turn (-90 deg) about the site's z, wxyz
SITE_TO_TCP = np.array([math.cos(-math.pi / 4), 0.0, 0.0, math.sin(-math.pi / 4)])


def xyzw_to_wxyz(q) -> np.ndarray:
    """robosuite's ``(x, y, z, w)`` quaternion(s) in MuJoCo's ``(w, x, y, z)`` order."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


class RobosuiteGymEnv(GymWrapper):
    """``robosuite.wrappers.GymWrapper`` with a ``Dict`` observation and gymnasium semantics.

    Built as ``GymWrapper(env, keys, flatten_obs=False)`` (its key filtering, spaces and
    attribute forwarding to the robosuite env are kept), with what that wrapper leaves off the
    gymnasium contract fixed:

    * ``reset(seed=s)`` re-seeds robosuite's own generator (``env.rng``, shared by the robot's
      init noise and the object sampler) instead of calling the global ``np.random.seed``;
    * the horizon ends an episode as ``truncated`` (a time limit, so SB3 bootstraps), not
      ``terminated``; Lift has no terminal state;
    * ``info["success"]`` (robosuite's ``_check_success``) is present from ``reset`` on.

    ``unwrapped`` is the robosuite env (``.sim``, ``.cube_body_id``, ...), as in GymWrapper.

    Args:
        env: a robosuite ``MujocoEnv`` made with ``ignore_done=False`` (its ``horizon`` is the
            episode length).
        keys: observable names to keep, e.g. camera ``"<name>_image"`` keys and pose keys.
    """

    metadata = {"render_modes": []}
    render_mode = None

    def __init__(self, env, keys: Sequence[str]) -> None:
        try:
            with warnings.catch_warnings():  # GymWrapper's float64 action bounds: cast below
                warnings.filterwarnings(
                    "ignore", message=".*precision lowered", category=UserWarning
                )
                super().__init__(env, keys=list(keys), flatten_obs=False)
        except KeyError as exc:
            raise InvalidConfigError(
                f"robosuite {type(env).__name__} has no observable {exc}; its observables: "
                f"{sorted(env.observation_spec())}"
            ) from None
        low, high = env.action_spec
        self.action_space = spaces.Box(low.astype(np.float32), high.astype(np.float32))

    def _success(self) -> bool:
        return bool(self.env._check_success())

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            rng = np.random.default_rng(seed)
            self.env.rng = rng  # read by the robot's init noise at every reset
            sampler = getattr(self.env, "placement_initializer", None)
            if sampler is not None:  # the sampler kept a reference to the old generator
                sampler.rng = rng
        obs = self._filter_obs(self.env.reset())
        return obs, {"success": self._success()}

    def step(self, action):
        obs, reward, done, info = self.env.step(np.asarray(action, dtype=np.float64))
        info = dict(info, success=self._success())
        return self._filter_obs(obs), float(reward), False, bool(done), info


def _fast_render(env, width: int, height: int) -> None:
    """Turn off the costly render effects of a robosuite env (see the module docstring)."""
    model = env.sim.model._model  # the raw mujoco.MjModel
    model.mat_reflectance[:] = 0.0  # the table's reflection re-renders the whole scene
    model.light_castshadow[:] = 0
    model.vis.quality.offsamples = 0  # no multisampling: the resolve dominates mjr_readPixels
    context = env.sim._render_context_offscreen
    if context is None:
        model.vis.global_.offwidth, model.vis.global_.offheight = width, height
    else:  # recreates the framebuffer at the camera size with the new sample count
        context.update_offscreen_size(width, height)


def make_robosuite_lift(
    image_size: int = 64,
    seed: int | None = None,
    horizon: int = 200,
    cameras: Sequence[str] = LIFT_CAMERAS,
    reward_shaping: bool = False,
    control_freq: int = 20,
    fast_render: bool = True,
) -> RobosuiteGymEnv:
    """robosuite ``Lift`` with a Panda under OSC_POSE, as a gymnasium env (see module doc).

    Args:
        image_size: side of every camera frame in pixels, int in [16, 512].
        seed: seed of robosuite's generator (robot init noise, cube size and placement); None
            draws fresh entropy. ``reset(seed=...)`` re-seeds it later.
        horizon: control steps per episode, int >= 1 (ends as ``truncated``).
        cameras: robosuite camera names; their frames are the observation keys
            ``"<name>_image"`` (default: third-person ``agentview`` then the wrist camera).
        reward_shaping: robosuite's dense reward (reach + grasp + lift terms) instead of the
            sparse 1.0 once the cube is 4 cm above the table.
        control_freq: control steps per second, int in [1, 500] (robosuite's physics runs at
            500 Hz, so 20 Hz = 25 physics steps per action, our tasks' rate).
        fast_render: turn off reflection and multisampling (~3x faster steps on a CPU).

    Returns:
        :class:`RobosuiteGymEnv` with a ``Dict`` observation: the camera frames (uint8,
        upside down, see :class:`RobosuiteImageProvider`), :data:`POSE_KEYS` and
        :data:`STATE_KEYS`; a 7-D action in [-1, 1].
    """
    for name, value, low, high in (
        ("image_size", image_size, 16, 512),
        ("horizon", horizon, 1, 10**7),
        ("control_freq", control_freq, 1, 500),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
            raise InvalidConfigError(f"{name}={value!r}: must be an int in [{low}, {high}]")
    cameras = tuple(cameras)
    if not cameras:
        raise InvalidConfigError("cameras=(): give at least one robosuite camera name")

    controller = robosuite.load_composite_controller_config(robot="Panda")  # BASIC + OSC_POSE
    env = robosuite.make(
        "Lift",
        robots="Panda",
        controller_configs=controller,
        has_renderer=False,
        has_offscreen_renderer=True,
        use_camera_obs=True,
        use_object_obs=True,
        camera_names=list(cameras),
        camera_heights=image_size,
        camera_widths=image_size,
        horizon=horizon,
        ignore_done=False,
        hard_reset=False,
        reward_shaping=reward_shaping,
        control_freq=control_freq,
        seed=seed,
    )
    if fast_render:
        _fast_render(env, image_size, image_size)
    keys = [f"{c}_image" for c in cameras] + list(POSE_KEYS) + list(STATE_KEYS)
    return RobosuiteGymEnv(env, keys)


class RobosuiteImageProvider(ObservationImageProvider):
    """Camera frames of a :class:`RobosuiteGymEnv` observation, flipped upright.

    Args:
        cameras: robosuite camera names in the order the scorer reads them (default: the
            third-person ``agentview`` then the wrist ``robot0_eye_in_hand``, the 2 views of the
            compact evaluator; a 1-view scorer reads the first).
        flip: flip frames vertically. None (default) decides from ``robosuite.macros.
            IMAGE_CONVENTION`` now: ``"opengl"`` (robosuite's default, upside down) flips,
            ``"opencv"`` (already upright) does not. Build envs and providers after changing it.
    """

    def __init__(self, cameras: Sequence[str] = LIFT_CAMERAS, flip: bool | None = None) -> None:
        super().__init__(tuple(f"{c}_image" for c in cameras))
        if flip is None:
            flip = macros.IMAGE_CONVENTION == "opengl"
        self.flip = bool(flip)

    def check(self, observation_space: gym.Space) -> None:
        try:
            super().check(observation_space)
        except MissingImageError as exc:
            raise MissingImageError(
                f"{exc}. For robosuite: make the env with use_camera_obs=True and these cameras, "
                "and keep their '<camera>_image' keys in GymWrapper(keys=..., flatten_obs=False), "
                "or use make_robosuite_lift()"
            ) from None

    def __call__(self, obs: Any, info: dict) -> np.ndarray:
        frames = super().__call__(obs, info)
        return np.ascontiguousarray(frames[:, ::-1]) if self.flip else frames


class RobosuitePoseProvider(PoseProvider):
    """Grip-site and object poses from robosuite observables (xyzw converted to wxyz).

    Reads ``<robot>eef_pos`` and ``<robot><ee_quat_key>`` for the end effector and
    ``<name>_pos`` / ``<name>_quat`` for each object, so it works on any robosuite task whose
    observation keeps those keys (``make_robosuite_lift`` keeps :data:`POSE_KEYS`).

    Args:
        objects: object name -> yaw symmetry order (folded by POE). Default ``{"cube": 4}``.
            Names are the stage dictionary's ``targets``; the first is the default target.
        robot_prefix: observable prefix of the arm (``"robot0_"``).
        ee_quat_key: orientation observable of the end effector: ``"eef_quat_site"`` (default,
            the grip site's frame, consistent with ``eef_pos``) or ``"eef_quat"`` (the hand
            body's; pass its own correction).
        correction: wxyz quaternion right-multiplied onto the end-effector orientation to map
            it to POE's TCP convention (default :data:`SITE_TO_TCP`; identity = none).
    """

    reads_observation = True

    def __init__(
        self,
        objects: dict[str, int] | None = None,
        robot_prefix: str = "robot0_",
        ee_quat_key: str = "eef_quat_site",
        correction: Sequence[float] | None = tuple(SITE_TO_TCP),
    ) -> None:
        self.objects = dict(objects if objects is not None else {"cube": 4})
        if not self.objects:
            raise MissingPoseError("RobosuitePoseProvider needs at least one object name")
        self.default = next(iter(self.objects))
        self.ee_pos_key = f"{robot_prefix}eef_pos"
        self.ee_quat_key = f"{robot_prefix}{ee_quat_key}"
        corr = np.asarray(correction if correction is not None else (1, 0, 0, 0), np.float64)
        if corr.shape != (4,) or not np.isfinite(corr).all() or np.linalg.norm(corr) < 1e-9:
            raise InvalidConfigError(f"correction={correction!r}: must be a wxyz quaternion")
        self.correction = corr / np.linalg.norm(corr)

    def required_keys(self) -> list[str]:
        """Observation keys this provider reads."""
        keys = [self.ee_pos_key, self.ee_quat_key]
        return keys + [f"{name}_{part}" for name in self.objects for part in ("pos", "quat")]

    def bind(self, env: gym.Env) -> None:
        # observation-reading, so nothing to attach; but a missing key is better found now
        spaces = getattr(env.observation_space, "spaces", None)
        missing = [
            k for k in self.required_keys() if not isinstance(spaces, dict) or k not in spaces
        ]
        if missing:
            raise MissingPoseError(
                f"the env's observation has no key(s) {missing}: RobosuitePoseProvider reads "
                "robosuite's pose observables; keep them in GymWrapper(keys=..., "
                "flatten_obs=False) with use_object_obs=True, or use make_robosuite_lift()"
            )

    def yaw_symmetry(self, target: str | None) -> int:
        return int(self.objects.get(target or self.default, 1))

    def _read(self, obs: Any, key: str, width: int) -> np.ndarray:
        try:
            value = np.asarray(obs[key], dtype=np.float64)
        except (KeyError, TypeError, IndexError) as exc:
            raise MissingPoseError(
                f"observation has no key {key!r}; RobosuitePoseProvider needs "
                f"{self.required_keys()} (use make_robosuite_lift, or keep them in GymWrapper's "
                "keys with flatten_obs=False)"
            ) from exc
        if value.shape != (width,):
            raise MissingPoseError(
                f"observation key {key!r} has shape {value.shape}, not ({width},)"
            )
        return value

    def __call__(self, obs: Any, info: dict, target: str | None) -> tuple[Pose, Pose]:
        name = target or self.default
        if name not in self.objects:
            raise MissingPoseError(
                f"no pose source for object {name!r}; RobosuitePoseProvider knows "
                f"{sorted(self.objects)} (pass objects={{{name!r}: symmetry, ...}})"
            )
        ee_quat = quat_mul(xyzw_to_wxyz(self._read(obs, self.ee_quat_key, 4)), self.correction)
        ee = (self._read(obs, self.ee_pos_key, 3), ee_quat)
        obj = (self._read(obs, f"{name}_pos", 3), xyzw_to_wxyz(self._read(obs, f"{name}_quat", 4)))
        return ee, obj
