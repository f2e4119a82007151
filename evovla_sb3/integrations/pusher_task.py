"""gymnasium's Pusher-v5 as a sparse-success task (the any-env path's example env).

Pusher-v5 has a dense reward and no success. :class:`PusherSuccess` adds one: the episode
succeeds when the cylinder's centre (body ``object``) is within :data:`PUSHER_SUCCESS_RADIUS`
of the goal's (body ``goal``) in the table plane; ``info["is_success"]`` says so, the reward
becomes sparse (1.0 on a successful step, else 0.0), Pusher's dense terms stay in ``info``, and
the episode terminates on success. :func:`make_sparse_pusher` builds it on
:func:`~evovla_sb3.integrations.gymnasium_mujoco.make_pusher` with an episode cap the scripted
expert (:mod:`~evovla_sb3.integrations.pusher_expert`) needs (:data:`PUSHER_MAX_EPISODE_STEPS`,
200; Pusher's own is 100). Uniform random actions (``action_space.sample()``, 200 steps, no
termination, seeds 0..49) succeeded 0/50 times: the cylinder never moved (its closest approach
to the goal was its start, min 0.171 m, median 0.234 m).

Example::

    from evovla_sb3.integrations.pusher_task import make_sparse_pusher

    env = make_sparse_pusher(image_size=64)        # 200-step cap, radius 0.05 m
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    reward, info["is_success"], info["object_goal_distance"]   # 0.0, False, ~0.2 m
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from evovla_sb3.errors import InvalidConfigError
from evovla_sb3.integrations.gymnasium_mujoco import make_pusher

__all__ = [
    "PUSHER_MAX_EPISODE_STEPS",
    "PUSHER_SUCCESS_RADIUS",
    "PusherSuccess",
    "make_sparse_pusher",
]

#: success radius, m: the cylinder's centre within this of the goal's in the table plane. One
#: cylinder radius (0.05 m): the cylinder then covers the goal's centre, inside the red goal
#: disc (radius 0.08 m). Pusher starts the cylinder > 0.17 m from the goal; random torques
#: never moved it (module docstring), and the expert gets there in 94 % of episodes.
PUSHER_SUCCESS_RADIUS = 0.05
#: episode cap of :func:`make_sparse_pusher`, steps (0.05 s each): the expert's median success
#: over 50 seeds took 97 steps, its slowest 168; a 150-step cap would cut its success to 88 %
PUSHER_MAX_EPISODE_STEPS = 200

_CYLINDER_RADIUS = 0.05  # pusher_v5.xml: the object's cylinder geom, size="0.05 0.05 0.05"
_CAPSULE_RADIUS = 0.02  # pusher_v5.xml: the wrist's fork capsules, size="0.02"
_TOUCH = _CYLINDER_RADIUS + _CAPSULE_RADIUS  # centre distance of fork and cylinder at contact


def _body_id(model: mujoco.MjModel, name: str, env_name: str) -> int:
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    if body < 0:
        bodies = [model.body(i).name for i in range(model.nbody)]
        raise InvalidConfigError(f"{env_name} has no body {name!r}; its bodies: {bodies}")
    return body


def _model_data(env: gym.Env, who: str) -> tuple[mujoco.MjModel, mujoco.MjData]:
    base = env.unwrapped
    model, data = getattr(base, "model", None), getattr(base, "data", None)
    if not isinstance(model, mujoco.MjModel) or not isinstance(data, mujoco.MjData):
        raise InvalidConfigError(
            f"{who} reads a gymnasium MuJoCo env's model/data (Pusher-v5), but the env is "
            f"{type(base).__name__}; build it with make_sparse_pusher() or make_pusher()"
        )
    return model, data


def _number(name: str, value: Any, low: float, high: float, low_open: bool = False) -> float:
    """``value`` as a float in [low, high] ((low, high] with ``low_open``), or a typed error."""
    interval = f"{'(' if low_open else '['}{low}, {high}]"
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise InvalidConfigError(f"{name}={value!r}: must be a number in {interval}")
    value = float(value)
    above = value > low if low_open else value >= low
    if not (math.isfinite(value) and above and value <= high):
        raise InvalidConfigError(f"{name}={value!r}: must be in {interval}")
    return value


class PusherSuccess(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Pusher with a success: ``info["is_success"]``, a sparse reward, termination on success.

    The success test reads the simulator (``env.unwrapped.data.xpos`` of the bodies
    ``object`` and ``goal``, looked up with ``mujoco.mj_name2id``), not the observation, so it
    holds under any observation wrapper. ``info`` of ``reset`` and ``step`` gains:

    * ``is_success`` (bool): cylinder-goal distance in the table plane < ``radius``;
    * ``object_goal_distance`` (float, m): that distance.

    Pusher's dense terms (``reward_dist``, ``reward_near``, ``reward_ctrl``) stay in ``info``
    as Pusher writes them. The reward is 1.0 on a step that ends in success, else 0.0 (with
    ``terminate_on_success=False``: 1.0 on every step spent in success).

    Args:
        env: a Pusher-v5 env (any wrapper stack over gymnasium's ``PusherEnv``, e.g.
            :func:`~evovla_sb3.integrations.gymnasium_mujoco.make_pusher`).
        radius: success radius, m, in (0, 1] (default :data:`PUSHER_SUCCESS_RADIUS`).
        terminate_on_success: end the episode (``terminated=True``) on the step it succeeds
            (default True).

    Raises:
        InvalidConfigError: a radius out of range, a non-bool ``terminate_on_success``, or an
            env without a MuJoCo model holding bodies ``object`` and ``goal``.
    """

    def __init__(
        self,
        env: gym.Env,
        radius: float = PUSHER_SUCCESS_RADIUS,
        terminate_on_success: bool = True,
    ) -> None:
        if not isinstance(env, gym.Env):
            raise InvalidConfigError(f"env={env!r}: must be a gymnasium Env (Pusher-v5)")
        radius = _number("radius", radius, 0.0, 1.0, low_open=True)
        if not isinstance(terminate_on_success, (bool, np.bool_)):
            raise InvalidConfigError(
                f"terminate_on_success={terminate_on_success!r}: must be True or False"
            )
        gym.utils.RecordConstructorArgs.__init__(
            self, radius=radius, terminate_on_success=bool(terminate_on_success)
        )
        gym.Wrapper.__init__(self, env)
        model, self._data = _model_data(env, "PusherSuccess")
        name = type(env.unwrapped).__name__
        self._object = _body_id(model, "object", name)
        self._goal = _body_id(model, "goal", name)
        self.radius = radius
        self.terminate_on_success = bool(terminate_on_success)

    def object_goal_distance(self) -> float:
        """Cylinder-goal distance in the table plane (m), from the simulator."""
        xpos = self._data.xpos
        return float(np.linalg.norm(xpos[self._object, :2] - xpos[self._goal, :2]))

    def _label(self, info: dict) -> bool:
        distance = self.object_goal_distance()
        success = distance < self.radius
        info["object_goal_distance"] = distance
        info["is_success"] = bool(success)
        return success

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset the env; ``info`` gains ``is_success`` and ``object_goal_distance``."""
        obs, info = self.env.reset(seed=seed, options=options)
        info = dict(info)
        self._label(info)
        return obs, info

    def step(self, action):
        """Step the env; the reward is sparse and success terminates (class docstring)."""
        obs, _, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        success = self._label(info)
        reward = 1.0 if success else 0.0
        if success and self.terminate_on_success:
            terminated = True
        return obs, reward, bool(terminated), bool(truncated), info


def make_sparse_pusher(
    image_size: int = 64,
    max_episode_steps: int = PUSHER_MAX_EPISODE_STEPS,
    radius: float = PUSHER_SUCCESS_RADIUS,
    terminate_on_success: bool = True,
    **kwargs,
) -> PusherSuccess:
    """``PusherSuccess(make_pusher(...))``: Pusher-v5 with a sparse success (module doc).

    Args:
        image_size: rendered frame side in pixels, int in [16, 512] (``make_pusher``'s).
        max_episode_steps: episode cap, int >= 1 (default :data:`PUSHER_MAX_EPISODE_STEPS`,
            200: the expert needs more than Pusher's 100; see the module docstring).
        radius: success radius, m, in (0, 1] (default :data:`PUSHER_SUCCESS_RADIUS`).
        terminate_on_success: end the episode on success (default True).
        **kwargs: passed to ``make_pusher`` (``camera``, ``fast_render``, Pusher-v5's reward
            weights, ``frame_skip``, ...).

    Returns:
        the wrapped env (seed it with ``reset(seed=...)``).

    Raises:
        InvalidConfigError: an argument out of range.
    """
    if (
        isinstance(max_episode_steps, bool)
        or not isinstance(max_episode_steps, (int, np.integer))
        or max_episode_steps < 1
    ):
        raise InvalidConfigError(f"max_episode_steps={max_episode_steps!r}: must be an int >= 1")
    env = make_pusher(image_size=image_size, max_episode_steps=int(max_episode_steps), **kwargs)
    return PusherSuccess(env, radius=radius, terminate_on_success=terminate_on_success)
