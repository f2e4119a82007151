"""Scripted experts: state machines over end-effector waypoints that act through the 7-D action.

An expert is a list of :class:`ExpertState`. Each state names a TCP target (position and yaw of
the top-down gripper), a gripper command, and when it is done. :class:`ScriptedExpert` turns the
current state into an action with a saturated proportional law (full correction per step, the
translation vector capped in norm so the TCP moves on straight lines), so the expert never
touches the simulator except to read it: replaying its actions from the same seed reproduces the
episode.

Every state lasts at least ``MIN_STATE_STEPS`` = 6 control steps (the QC rule of the paper's stage
dictionaries), and at most its ``max_steps`` (then the expert moves on; the episode will usually
fail, which the success check reports honestly).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np

from evovla_sb3.envs.arm import GRIPPER_DOWN
from evovla_sb3.envs.controller import MAX_ROTATION, MAX_TRANSLATION
from evovla_sb3.envs.physics import Physics

MIN_STATE_STEPS = 7
DECELERATION = 0.5  # fraction of the remaining distance covered per step near a target
#: slowest time-scaled speed (fraction of the per-step limit): tiny corrections still move briskly
#: and then pause, rather than crawling through the whole state
MIN_SCALED_SPEED = 0.3
RAMP_STEPS = MIN_STATE_STEPS - 1  # gripper ramps (close, squeeze, release) take this many steps
OPEN, CLOSED = 1.0, -1.0

Target = Callable[[Physics, dict], tuple[np.ndarray, float]]


def yaw_down(yaw: float) -> np.ndarray:
    """Rotation matrix of the top-down gripper turned by ``yaw`` (rad) about world z."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ GRIPPER_DOWN


def rotation_error(r_des: np.ndarray, r: np.ndarray) -> np.ndarray:
    """World-frame axis-angle vector that rotates ``r`` onto ``r_des``."""
    quat, vel = np.zeros(4), np.zeros(3)
    mujoco.mju_mat2Quat(quat, (r_des @ r.T).ravel())
    mujoco.mju_quat2Vel(vel, quat, 1.0)
    return vel


def opening_command(opening: float) -> float:
    """Gripper action value that targets a pad-to-pad ``opening`` (m)."""
    return float(np.clip(opening / 0.04 - 1.0, -1.0, 1.0))


@dataclass
class ExpertState:
    """One expert state.

    Args:
        name: matches the ground-truth stage it is aligned with.
        target: ``(physics, memory) -> (tcp_position, yaw)``; evaluated every step.
        grip: ``(physics, steps_in_state) -> gripper action``.
        tol: position tolerance (m) for ``done_when="reached"``.
        done_when: ``"reached"`` (TCP within ``tol`` and yaw within 0.05 rad) or ``"dwell"``
            (after ``dwell`` steps).
        dwell: steps for ``"dwell"`` states.
        on_enter: hook to record things in the expert's memory (e.g. the in-hand offset).
        max_steps: give up on the state after this many steps.
        speed: fraction (0, 1] of the controller's per-step translation limit to move at.
        extra_done: an additional condition for leaving the state.
    """

    name: str
    target: Target
    grip: Callable[[Physics, int], float]
    tol: float = 0.004
    done_when: str = "reached"
    dwell: int = MIN_STATE_STEPS
    on_enter: Callable[[Physics, dict], None] | None = None
    max_steps: int = 60
    speed: float = 1.0
    extra_done: Callable[[Physics, dict], bool] | None = field(default=None)


@dataclass(frozen=True)
class Pacing:
    """Random pacing of an expert, drawn per state: a speed factor and extra dwell at the target.

    Demonstrations with random pacing keep the expert's states but change how long each lasts, so
    that stage discovery cannot lean on the scripted expert's regular timing.

    Args:
        speed: range of the factor applied to each state's translation speed, within (0, 1].
        extra_dwell: inclusive range of extra steps held at each state's target before moving on.
    """

    speed: tuple[float, float] = (0.7, 1.0)
    extra_dwell: tuple[int, int] = (0, 2)

    def __post_init__(self):
        lo, hi = self.speed
        if not 0.0 < lo <= hi <= 1.0:
            raise ValueError(f"Pacing.speed={self.speed} must satisfy 0 < low <= high <= 1")
        if not 0 <= self.extra_dwell[0] <= self.extra_dwell[1]:
            raise ValueError(f"Pacing.extra_dwell={self.extra_dwell} must be 0 <= low <= high")


class ScriptedExpert:
    """Runs a task's expert plan on an env; call :meth:`act` once per control step.

    Args:
        env: a Discoverse-L env (the unwrapped one is used; the expert reads its physics).
        pacing: ``None`` for the regular expert, or a :class:`Pacing` to randomize each state.
        rng: the generator pacing draws from (required with ``pacing``); seed it per episode.
    """

    def __init__(self, env, pacing: Pacing | None = None, rng: np.random.Generator | None = None):
        if pacing is not None and rng is None:
            raise ValueError("ScriptedExpert(pacing=...) needs a seeded rng=np.random.Generator")
        self.env = env.unwrapped
        self.pacing, self.rng = pacing, rng
        self.plan: list[ExpertState] = []
        self.reset()

    def reset(self, rng: np.random.Generator | None = None) -> None:
        """Start the plan over; call after ``env.reset()`` (with a fresh ``rng`` for pacing)."""
        if rng is not None:
            self.rng = rng
        self.plan = self.env.expert_plan()
        self.index, self.steps, self.memory = 0, 0, {}
        self._entered = False
        self._speed, self._extra, self._held = 1.0, 0, 0

    def _enter(self, state: ExpertState, phys: Physics) -> None:
        if state.on_enter is not None:
            state.on_enter(phys, self.memory)
        self._entered, self._held = True, 0
        self._speed = 1.0
        if self.pacing is not None:
            self._speed = float(self.rng.uniform(*self.pacing.speed))
            self._extra = int(
                self.rng.integers(self.pacing.extra_dwell[0], self.pacing.extra_dwell[1] + 1)
            )
        if state.done_when == "reached":
            # Time-scale short moves to fill the minimum state duration: the arm then arrives as
            # the state ends instead of idling at the target, so the physical event that ends
            # the stage and the state boundary coincide.
            pos, _ = state.target(phys, self.memory)
            cruise_steps = MIN_STATE_STEPS - 1  # the last steps decelerate
            spread = np.linalg.norm(pos - phys.tcp) / (cruise_steps * MAX_TRANSLATION)
            self._speed = min(self._speed, max(spread / state.speed, MIN_SCALED_SPEED))

    @property
    def state_name(self) -> str:
        return self.plan[self.index].name if self.index < len(self.plan) else "done"

    def _advance_if_done(self, state: ExpertState, phys: Physics, pos, yaw) -> bool:
        if self.steps < max(MIN_STATE_STEPS, state.dwell if state.done_when == "dwell" else 0):
            return False
        if self.steps >= state.max_steps:
            return True
        if state.done_when == "dwell":
            done = True
        else:
            err = np.linalg.norm(pos - phys.tcp)
            rot = np.linalg.norm(rotation_error(yaw_down(yaw), phys.arm.tcp_mat))
            done = err < state.tol and rot < 0.05
        if done and state.extra_done is not None:
            done = state.extra_done(phys, self.memory)
        if done and self._held < self._extra:  # paced: linger at the target a little longer
            self._held += 1
            return False
        return done

    def act(self) -> np.ndarray:
        """Return the next 7-D action in [-1, 1]."""
        phys = self.env.physics
        while self.index < len(self.plan):
            state = self.plan[self.index]
            if not self._entered:
                self._enter(state, phys)
            pos, yaw = state.target(phys, self.memory)
            if self._advance_if_done(state, phys, pos, yaw):
                self.index, self.steps, self._entered = self.index + 1, 0, False
                continue
            break
        else:  # plan finished: hold still with the gripper open
            action = np.zeros(7)
            action[6] = OPEN
            return action
        self.steps += 1
        action = np.empty(7)
        # scale the whole vector, not each axis: the TCP moves on straight lines; and slow down
        # over the last few centimetres (half the remaining distance per step), so each move
        # ends in a visible pause, as a real arm's does
        speed = state.speed * self._speed
        move = DECELERATION * (pos - phys.tcp) / MAX_TRANSLATION
        action[:3] = move / max(1.0, float(np.linalg.norm(move)) / speed)
        action[3:6] = np.clip(
            rotation_error(yaw_down(yaw), phys.arm.tcp_mat) / MAX_ROTATION, -1.0, 1.0
        )
        action[6] = state.grip(phys, self.steps)
        return action
