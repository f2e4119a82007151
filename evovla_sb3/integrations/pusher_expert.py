"""A scripted expert for gymnasium's Pusher-v5: pushes the cylinder onto the goal.

:class:`PusherExpert` is a scripted operational-space controller that reads the simulator
(not the observation): it goes over the cylinder to a point behind it on the goal -> cylinder
line, comes down, and pushes it along the line (phases ``"approach"``, ``"push"``,
``"hold"``; see the class). It is the demonstrator of the "train any gym env" pipeline:
``policy(obs, env) -> action`` (:func:`scripted_pusher_policy`) or the adapter's
``expert(env, rng) -> policy(obs)`` (:func:`make_pusher_expert`).

Measured (``env.reset(seed=s)``, s = 0..49, ``make_sparse_pusher()`` defaults, on this
project's 2-core AMD EPYC CPU sandbox, ~0.2 s an episode):

* expert: 47/50 = 94 % success, median 97 steps to success (p90 122, min 57, max 168); within
  100 steps 54 %, within 150 steps 88 %, hence the 200-step cap. The same with torque noise
  ``noise_std=0.1``: 94 %, median 98. The 3 failures are two cylinders at the far edge of the
  arm's reach (seeds 7 and 9: the point behind them is ~0.80 m from the shoulder's axis, the
  wrist reaches ~0.77 m at the table) and one next to the arm's base (seed 23, where the
  shoulder-lift limit leaves the fork a few cm above its push height).
* uniform random actions (``action_space.sample()``, 200 steps, no termination): 0/50; the
  cylinder never moved (its closest approach to the goal was its start, min 0.171 m, median
  0.234 m; Pusher starts it > 0.17 m away).

Why it is slow to push (~0.05 m/s): Pusher-v5's cylinder weighs 8 mg and its contact is very
soft (the fork sinks 2-4 cm into it at ~0.02 N), and its slide joints are damped (0.5 N s/m),
so it moves at the contact force / 0.5. Pushing deeper makes the fork ride over or through it.

Example::

    import numpy as np
    from evovla_sb3.integrations.pusher_expert import PusherExpert
    from evovla_sb3.integrations.pusher_task import make_sparse_pusher

    env = make_sparse_pusher(image_size=64)        # 200-step cap, radius 0.05 m
    expert = PusherExpert(env, rng=np.random.default_rng(0))
    obs, info = env.reset(seed=0)
    while True:
        obs, reward, terminated, truncated, info = env.step(expert.act())
        if terminated or truncated:
            break
    print(info["is_success"], info["object_goal_distance"], expert.phase)

    # a demo collector's policy(obs, env) -> action, one per collector (seeded noise):
    from evovla_sb3.integrations.pusher_expert import scripted_pusher_policy
    policy = scripted_pusher_policy(seed=0)
    action = policy(obs, env)
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from evovla_sb3.errors import InvalidConfigError
from evovla_sb3.integrations.pusher_task import (
    _TOUCH,
    PUSHER_SUCCESS_RADIUS,
    PusherSuccess,
    _body_id,
    _model_data,
    _number,
)

__all__ = ["PusherExpert", "make_pusher_expert", "scripted_pusher_policy"]


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


#: pushing faces of the fork: (point in the tips_arm frame, heading of the fork's x axis
#: relative to the push direction). The crossbar's middle pushes with the prongs ahead
#: ("cradle": the cylinder sits between them) or behind ("back"); a crossbar end pushes
#: sideways with the other end trailing.
_FACES = {
    "cradle": (np.array([0.0, 0.0, 0.0]), 0.0),
    "back": (np.array([0.0, 0.0, 0.0]), math.pi),
    "bar_left": (np.array([0.0, 0.1, 0.0]), -math.pi / 2),
    "bar_right": (np.array([0.0, -0.1, 0.0]), math.pi / 2),
}
# ties go to the cradle (the prongs keep the cylinder from sliding off sideways)
_FACE_PREFERENCE = {"cradle": 0.0, "back": 0.01, "bar_left": 0.02, "bar_right": 0.02}
_LIMIT_MARGIN = 0.15  # rad: an IK posture closer than this to a joint limit is penalised
_LIMIT_WEIGHT = 0.5  # score per rad inside that margin (the residual is in m)
_TRAVEL_WEIGHT = 0.01  # score per rad of joint travel from the current posture


class PusherExpert:
    """Scripted expert for Pusher: operational-space pushing of the cylinder onto the goal.

    Call :meth:`act` (or the expert itself, ``expert(obs, env)``) once per env step; it reads
    the simulator of ``env.unwrapped`` (body positions, joint positions and velocities, the
    ``tips_arm`` Jacobian from ``mujoco.mj_jacBody``, the mass matrix), not the observation,
    and returns 7 joint torques (float32, in [-2, 2]). :attr:`phase` names what it is doing:

    * ``"approach"``: over the top of the cylinder (at ``hover_height`` above its centre) to a
      point behind it on the goal -> cylinder line, then straight down to the push height.
      Going over, not round, keeps every part of the fork clear of the cylinder whatever the
      fork's heading on the way.
    * ``"push"``: along the line towards the goal, the pushing part kept on the line (the
      line is recomputed every step from the cylinder's position, which steers the push).
      When the cylinder slides off (``realign_lateral``) it goes back to ``"approach"``.
    * ``"hold"``: once the cylinder is within ``hold_fraction * radius`` of the goal, the fork
      backs off 2 cm and stays (only seen with ``terminate_on_success=False``).

    Which part of the fork pushes, and the posture the arm reaches it in, is planned at the
    start of each approach: the wrist's collision geometry is a U (a 0.2 m crossbar and two
    0.1 m prongs), and the arm (shoulder-lift limit 1.40 rad, elbow that bends one way) can
    hold it level at the cylinder's height only in some headings at each place. So a damped
    least-squares IK on a scratch ``MjData`` tries four faces (the crossbar's middle with the
    prongs ahead, "cradle", or behind, "back"; either crossbar end, pushing sideways) from a
    few start postures and keeps the one that reaches with the most joint-limit margin.

    Control: ``tau = J^T Lambda (kp dx - kd v)`` on a 5-D task (the pushing point's position,
    the crossbar level, the fork's heading; its pitch is left free, the arm needs it),
    ``Lambda`` the task-space inertia, plus a pull towards the planned IK posture (in the
    task's null space while pushing), minus joint damping, plus a cancellation of the model's
    own joint damping (``damping_compensation``). The torque vector is scaled, not clipped,
    into [-2, 2] so it keeps its direction; ``dx`` is capped at ``max_step``.

    Args:
        env: the Pusher env (any wrapper stack over gymnasium's ``PusherEnv``; a
            :class:`PusherSuccess` in it sets the hold radius); may be given later by
            :meth:`bind` or :meth:`act`.
        rng: the generator ``noise_std`` draws from (default ``np.random.default_rng(0)``);
            :meth:`reset` replaces it, e.g. one per episode.
        kp: position stiffness of the task, 1/s^2, > 0 (default 80).
        kd: position damping of the task, 1/s, > 0 (default 10; pushing speed ~ kp/kd *
            push_lead).
        kr: stiffness of the crossbar-level task, 1/s^2, > 0 (default 20).
        kyaw: stiffness of the heading task, 1/s^2, > 0 (default 8).
        kdr: damping of both orientation tasks, 1/s, > 0 (default 6).
        joint_damping: extra joint damping, N m s/rad, >= 0 (default 0.3).
        damping_compensation: fraction in [0, 1] of the model's joint damping (1.0 N m s/rad
            on the shoulder, 0.1 elsewhere) cancelled, so the task gains set the speed
            (default 1.0).
        posture_gain: null-space pull to the IK posture while pushing, N m/rad, >= 0
            (default 1).
        approach_posture_gain: pull to the IK posture while approaching, N m/rad, >= 0
            (default 1; not projected: it keeps the arm in the planned IK branch).
        max_step: cap of the position error the task sees, m, > 0 (default 0.08).
        push_height: height of the pushing point above the cylinder's centre, m, in
            [-0.03, 0.03] (default 0: higher, the contact normal tips upwards and the fork
            rides over the cylinder).
        gap: clearance between fork and cylinder at the point behind it, m, in [0, 0.05]
            (default 0.015).
        standoff: extra distance behind the cylinder of the descent point, m, in [0, 0.1]
            (default 0.02).
        hover_height: height of the approach above the cylinder's centre, m, in [0.08, 0.3]
            (default 0.12: the cylinder's top is 0.05 above its centre, the fork's capsules
            0.02 thick, and the fork may tilt).
        push_lead: how far ahead of the pushing point the push target runs, m, in (0, 0.1]
            (default 0.04).
        min_depth: the push target never goes closer than this to the cylinder's centre, m,
            in (0, 0.07] (default 0.04; the contact is soft, the fork sinks ~2-4 cm in).
        realign_lateral: off-line distance of the pushing point that ends a push, m, in
            (0, 0.1] (default 0.03).
        hold_fraction: hold once the cylinder is within this fraction of the success radius,
            in (0, 1] (default 0.5).
        noise_std: std of Gaussian noise added to the torques, N m, >= 0 (default 0: the
            expert is deterministic given the env's seed).
    """

    PHASES = ("approach", "push", "hold")

    def __init__(
        self,
        env: gym.Env | None = None,
        rng: np.random.Generator | None = None,
        kp: float = 80.0,
        kd: float = 10.0,
        kr: float = 20.0,
        kyaw: float = 8.0,
        kdr: float = 6.0,
        joint_damping: float = 0.3,
        damping_compensation: float = 1.0,
        posture_gain: float = 1.0,
        approach_posture_gain: float = 1.0,
        max_step: float = 0.08,
        push_height: float = 0.0,
        gap: float = 0.015,
        standoff: float = 0.02,
        hover_height: float = 0.12,
        push_lead: float = 0.04,
        min_depth: float = 0.04,
        realign_lateral: float = 0.03,
        hold_fraction: float = 0.5,
        noise_std: float = 0.0,
    ) -> None:
        if rng is not None and not isinstance(rng, np.random.Generator):
            raise InvalidConfigError(
                f"rng={rng!r}: must be a numpy Generator (np.random.default_rng(seed)) or None"
            )
        self.kp = _number("kp", kp, 0.0, 1e4, low_open=True)
        self.kd = _number("kd", kd, 0.0, 1e3, low_open=True)
        self.kr = _number("kr", kr, 0.0, 1e4, low_open=True)
        self.kyaw = _number("kyaw", kyaw, 0.0, 1e4, low_open=True)
        self.kdr = _number("kdr", kdr, 0.0, 1e3, low_open=True)
        self.joint_damping = _number("joint_damping", joint_damping, 0.0, 100.0)
        self.damping_compensation = _number("damping_compensation", damping_compensation, 0, 1)
        self.posture_gain = _number("posture_gain", posture_gain, 0.0, 100.0)
        self.approach_posture_gain = _number(
            "approach_posture_gain", approach_posture_gain, 0.0, 100.0
        )
        self.max_step = _number("max_step", max_step, 0.0, 1.0, low_open=True)
        self.push_height = _number("push_height", push_height, -0.03, 0.03)
        self.gap = _number("gap", gap, 0.0, 0.05)
        self.standoff = _number("standoff", standoff, 0.0, 0.1)
        self.hover_height = _number("hover_height", hover_height, 0.08, 0.3)
        self.push_lead = _number("push_lead", push_lead, 0.0, 0.1, low_open=True)
        self.min_depth = _number("min_depth", min_depth, 0.0, _TOUCH, low_open=True)
        self.realign_lateral = _number("realign_lateral", realign_lateral, 0, 0.1, low_open=True)
        self.hold_fraction = _number("hold_fraction", hold_fraction, 0.0, 1.0, low_open=True)
        self.noise_std = _number("noise_std", noise_std, 0.0, 2.0)
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.radius = PUSHER_SUCCESS_RADIUS
        self._env = None
        self._new_episode()
        if env is not None:
            self.bind(env)

    def bind(self, env: gym.Env) -> None:
        """Read ``env``'s model: body and joint ids, joint limits (raises InvalidConfigError
        for an env that is not Pusher)."""
        model, data = _model_data(env, "PusherExpert")
        name = type(env.unwrapped).__name__
        self._tip = _body_id(model, "tips_arm", name)
        self._object = _body_id(model, "object", name)
        self._goal = _body_id(model, "goal", name)
        if model.nu != 7:
            raise InvalidConfigError(f"{name} has {model.nu} actuators; Pusher has 7")
        self._model, self._data = model, data
        joints = model.actuator_trnid[:, 0]  # torque i drives joint joints[i]
        self._dofs = model.jnt_dofadr[joints].copy()
        self._qpos = model.jnt_qposadr[joints].copy()
        self._low = model.jnt_range[joints, 0].copy()
        self._high = model.jnt_range[joints, 1].copy()
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))
        self._mass = np.zeros((model.nv, model.nv))
        self._scratch = mujoco.MjData(model)  # the IK's, so the env's state is never written
        self._env = env
        self.radius = PUSHER_SUCCESS_RADIUS
        wrapper = env
        while isinstance(wrapper, gym.Wrapper):
            if isinstance(wrapper, PusherSuccess):
                self.radius = wrapper.radius
                break
            wrapper = wrapper.env
        self._new_episode()

    def _new_episode(self) -> None:
        self.phase, self.face, self._posture, self._time = "approach", None, None, -1.0
        self._descending, self._last_z = False, math.inf

    def reset(self, rng: np.random.Generator | None = None) -> None:
        """Start a new episode (phase "approach"); ``rng`` replaces the noise generator.

        Not required between episodes: :meth:`act` notices the simulator's clock going back
        (``env.reset``) and starts over by itself.
        """
        if rng is not None and not isinstance(rng, np.random.Generator):
            raise InvalidConfigError(f"rng={rng!r}: must be a numpy Generator or None")
        if rng is not None:
            self.rng = rng
        self._new_episode()

    def __call__(self, obs: Any = None, env: gym.Env | None = None) -> np.ndarray:
        """``policy(obs, env) -> action`` for demo collectors (``obs`` is not read)."""
        return self.act(env)

    # -- the task: pushing point, fork orientation -------------------------------------------

    def _task(self, data: mujoco.MjData, local: np.ndarray, heading: float):
        """Pushing point (world), the 5x7 task Jacobian (point velocity; crossbar level;
        heading) and the two orientation errors, in the state of ``data``."""
        mujoco.mj_jacBody(self._model, data, self._jacp, self._jacr, self._tip)
        rot = data.xmat[self._tip].reshape(3, 3)
        arm = rot @ local
        jr = self._jacr[:, self._dofs]
        jp = self._jacp[:, self._dofs] - _skew(arm) @ jr  # v_point = v_tip + w x arm
        x, y = rot[:, 0], rot[:, 1]
        axis = np.cross(y, np.array([0.0, 0.0, 1.0]))  # turning about it raises y's end
        axis /= max(float(np.linalg.norm(axis)), 1e-9)
        jac = np.vstack([jp, axis @ jr, jr[2]])
        level = -float(y[2])  # the crossbar horizontal: both of its ends at one height
        turn = _wrap(heading - math.atan2(x[1], x[0]))
        return data.xpos[self._tip] + arm, jac, level, turn

    def _ik(self, target: np.ndarray, face: str, heading: float, q0: np.ndarray, iters: int):
        """Joint positions putting ``face`` at ``target`` with its heading: damped least
        squares on the scratch ``MjData``, clamped to the joint limits; and the residual."""
        m, d2 = self._model, self._scratch
        local, offset = _FACES[face]
        q = np.clip(q0, self._low, self._high)
        err = math.inf
        for _ in range(iters):
            d2.qpos[self._qpos] = q
            mujoco.mj_kinematics(m, d2)
            mujoco.mj_comPos(m, d2)  # mj_jacBody reads cdof / subtree_com
            point, jac, level, turn = self._task(d2, local, heading + offset)
            e = np.concatenate([target - point, [level, 0.5 * turn]])
            err = float(np.linalg.norm(e[:3])) + 0.05 * abs(level) + 0.05 * abs(turn)
            dq = jac.T @ np.linalg.solve(jac @ jac.T + 1e-4 * np.eye(5), e)
            q = np.clip(q + np.clip(dq, -0.3, 0.3), self._low, self._high)
        return q, err

    def _plan(self, target: np.ndarray, heading: float) -> None:
        """Pick the face, and the arm posture, that reach ``target`` (the point behind the
        cylinder) best: small IK residual, joint-limit margin, little travel."""
        q_now = self._data.qpos[self._qpos].copy()
        best = None
        for face in _FACES:
            for q0 in (q_now, *_IK_SEEDS):
                q, err = self._ik(target, face, heading, q0, 40)
                margin = np.minimum(q - self._low, self._high - q)
                score = (
                    err
                    + _LIMIT_WEIGHT * float(np.sum(np.maximum(0.0, _LIMIT_MARGIN - margin)))
                    + _TRAVEL_WEIGHT * float(np.linalg.norm(q - q_now))
                    + _FACE_PREFERENCE[face]
                )
                if best is None or score < best[0]:
                    best = (score, face, q)
        self.face, self._posture = best[1], best[2]

    # -- the policy ----------------------------------------------------------------------------

    def act(self, env: gym.Env | None = None) -> np.ndarray:
        """The torques for the env's current state, float32 (7,) in [-2, 2]; sets
        :attr:`phase` (and :attr:`face`, the fork part that pushes)."""
        if env is not None and env is not self._env:
            self.bind(env)
        if self._env is None:
            raise InvalidConfigError("PusherExpert is not bound to an env: pass act(env)")
        d = self._data
        if d.time < self._time:  # the simulator's clock went back: env.reset, a new episode
            self._new_episode()
        self._time = float(d.time)
        obj, goal = d.xpos[self._object], d.xpos[self._goal]
        to_goal = goal[:2] - obj[:2]
        distance = float(np.linalg.norm(to_goal))
        u = to_goal / max(distance, 1e-9)  # the push direction
        heading = math.atan2(u[1], u[0])
        z = obj[2] + self.push_height
        reach = _TOUCH + self.gap  # pushing point to cylinder centre, just before contact
        contact = np.array([*(obj[:2] - u * reach), z])

        if distance < self.hold_fraction * self.radius:
            self.phase = "hold"
        elif self.phase == "hold":  # knocked off the goal: start over
            self.phase, self.face = "approach", None
        if self.face is None:
            self._plan(contact, heading)
        local, offset = _FACES[self.face]
        point, _, _, _ = self._task(d, local, heading + offset)
        rel = point[:2] - obj[:2]
        along, lateral = float(rel @ u), float(rel @ np.array([-u[1], u[0]]))
        # off the line, or through the cylinder's middle (the soft contact lets the fork sink
        # in): line up again, with a fresh plan for the cylinder's new place
        if self.phase == "push" and (abs(lateral) > self.realign_lateral or along > -0.02):
            self.phase = "approach"
            self._plan(contact, heading)
            local, offset = _FACES[self.face]
            point, _, _, _ = self._task(d, local, heading + offset)

        if self.phase == "approach":
            pre = obj[:2] - u * (reach + self.standoff)
            off = _dist_xy(point, pre)
            # hysteresis: once over the point behind the cylinder, keep descending unless the
            # fork drifts well away (a lift-and-retry cycle could repeat forever)
            self._descending = off < (0.05 if self._descending else 0.02)
            if self._descending:
                target = np.array([pre[0], pre[1], z])  # down behind the cylinder
                # push once at the height, or once stalled below the rim: near the arm's base
                # the shoulder-lift limit stops the fork a few cm above the push height
                stalled = abs(point[2] - self._last_z) < 0.001 and point[2] < obj[2] + 0.04
                if abs(point[2] - z) < 0.015 or stalled:
                    self.phase, self._descending = "push", False
            elif point[2] < z + 0.5 * self.hover_height and _dist_xy(point, obj) < 0.2:
                target = np.array([point[0], point[1], obj[2] + self.hover_height])  # lift
            else:
                target = np.array([pre[0], pre[1], obj[2] + self.hover_height])  # go over
        self._last_z = float(point[2])
        if self.phase == "push":
            # a carrot ahead of the pushing point on the cylinder-goal line: the contact is
            # soft (the fork sinks 2-4 cm into the cylinder at ~0.02 N), so a target tied to
            # the cylinder would only creep; this one moves the fork at ~ kp / kd * lead
            ahead = min(along + min(self.push_lead, distance), -self.min_depth)
            xy = obj[:2] + u * ahead
            target = np.array([xy[0], xy[1], z])
            self._posture, _ = self._ik(target, self.face, heading, self._posture, 3)
        if self.phase == "hold":
            xy = point[:2] - u * 0.02  # back off: stop pushing, stay near
            target = np.array([xy[0], xy[1], point[2]])
        tau = self._osc(target, local, heading + offset)
        if self.noise_std > 0.0:
            tau = tau + self.rng.normal(0.0, self.noise_std, size=7)
        return np.clip(tau, -2.0, 2.0).astype(np.float32)

    def _osc(self, target: np.ndarray, local: np.ndarray, heading: float) -> np.ndarray:
        """Operational-space torques towards ``target`` (see the class docstring)."""
        m, d, dofs = self._model, self._data, self._dofs
        point, jac, level, turn = self._task(d, local, heading)
        qvel = d.qvel[dofs]
        vel = jac @ qvel
        dx = target - point
        norm = float(np.linalg.norm(dx))
        if norm > self.max_step:
            dx *= self.max_step / norm
        acc = np.concatenate(
            [
                self.kp * dx - self.kd * vel[:3],
                [self.kr * level - self.kdr * vel[3], self.kyaw * turn - self.kdr * vel[4]],
            ]
        )
        mujoco.mj_fullM(m, self._mass, d.qM)
        m_inv = np.linalg.inv(self._mass[np.ix_(dofs, dofs)])
        lam = np.linalg.inv(jac @ m_inv @ jac.T + 1e-3 * np.eye(5))  # damped near singularity
        posture = self._posture - d.qpos[self._qpos]
        if self.phase == "approach":
            posture = self.approach_posture_gain * posture
        else:  # only in the task's null space, so it cannot pull the fork off the cylinder
            null = np.eye(7) - jac.T @ (m_inv @ jac.T @ lam).T
            posture = null @ (self.posture_gain * posture)
        tau = jac.T @ (lam @ acc) + posture - self.joint_damping * qvel
        tau += self.damping_compensation * m.dof_damping[dofs] * qvel
        peak = float(np.max(np.abs(tau)))
        if peak > 2.0:  # scale, not clip: clipping one joint bends the commanded direction
            tau *= 2.0 / peak
        return tau


_IK_SEEDS = (
    np.array([0.9, 0.6, 0.8, -0.8, 0.5, -0.5, -1.0]),
    np.array([0.6, 1.2, 0.0, -1.8, 0.0, -0.8, 0.0]),
    np.array([1.2, 1.2, 1.2, -1.8, 0.6, -0.3, -0.8]),
    np.array([0.3, 0.5, -0.8, -0.5, -0.5, -0.5, 1.0]),
)


def _dist_xy(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.hypot(a[0] - b[0], a[1] - b[1]))


def make_pusher_expert(
    env: gym.Env, rng: np.random.Generator, **kwargs
) -> Callable[[Any], np.ndarray]:
    """An :class:`~evovla_sb3.integrations.adapter.EnvAdapter` expert factory:
    ``(env, rng) -> policy(obs) -> action``, a :class:`PusherExpert` bound to ``env``.

    ``**kwargs`` go to :class:`PusherExpert` (e.g. ``noise_std``).
    """
    expert = PusherExpert(env, rng=rng, **kwargs)
    return lambda obs: expert.act()


def scripted_pusher_policy(seed: int = 0, **kwargs) -> PusherExpert:
    """A demo collector's ``policy(obs, env) -> action``: a :class:`PusherExpert` whose noise
    generator is ``np.random.default_rng(seed)``, bound to the env at its first call.

    It notices ``env.reset`` by itself (the simulator's clock goes back), so one policy serves
    a whole run of episodes; call ``policy.reset(rng)`` to reseed per episode.

    Args:
        seed: seed of the noise generator, int >= 0 (used only with ``noise_std > 0``).
        **kwargs: :class:`PusherExpert` arguments.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InvalidConfigError(f"seed={seed!r}: must be an int >= 0")
    return PusherExpert(rng=np.random.default_rng(int(seed)), **kwargs)
