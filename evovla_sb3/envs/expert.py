"""Scripted experts: state machines over end-effector waypoints that act through the 7-D action.

An expert is a list of :class:`ExpertState`. Each state names a TCP target (position and yaw of
the top-down gripper), a gripper command, and when it is done. :class:`ScriptedExpert` turns the
current state into an action, so the expert never touches the simulator except to read it:
replaying its actions from the same seed reproduces the episode.

The expert is built to be *learnable*: its action is a function of what a policy observes
(``proprio``: joint angles and velocities, finger opening and its velocity, TCP pose and twist,
gripper force; plus the object poses), as far as physics allows (DESIGN.md section 3):

* moves follow an error-keyed profile (``GAIN`` of the remaining error per step, capped at the
  state's speed; translation and rotation on one line so they end together), so the speed at
  any point is a function of where the TCP is, and short moves still take about
  ``MIN_STATE_STEPS`` steps, with no idle dwell at the target;
* gripper states move the finger target at ``GRIP_RATE`` per step from the target *measured*
  now (the opening plus the finger force over the servo gain), and end on measured quantities
  (the opening reached, the grip force reached), never on a step counter;
* :meth:`ScriptedExpert.act` re-derives its state from the physics every step: a state whose
  precondition fails (the object slipped out of the hand, a placed object was knocked off)
  sends the expert back to the approach of the move that must be redone, and an approach ends
  as soon as the TCP is in the descent corridor, whichever path brought it there; with
  ``follow=True`` it also skips forward past every stage the physics shows done (a learner
  that grasped without stopping where the expert stops). This makes the expert a labeller for
  states a learner visits (DAgger, :mod:`evovla_sb3.data.dagger`).

``MIN_STATE_STEPS`` remains a floor on a state's duration (the QC rule of the paper's stage
dictionaries): the profiles are tuned so that it rarely binds (``ScriptedExpert.floor_waits``
counts the steps it did).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np

from evovla_sb3.envs.arm import FINGER_KP, FINGER_KV, GRIPPER_DOWN
from evovla_sb3.envs.controller import MAX_ROTATION, MAX_TRANSLATION
from evovla_sb3.envs.ground_truth import StageTracker
from evovla_sb3.envs.physics import Physics

MIN_STATE_STEPS = 7
#: fraction of the remaining distance covered per step: a 4 cm move to a 3 mm tolerance takes
#: 7 steps, so short moves meet MIN_STATE_STEPS by the profile, not by waiting at the target
GAIN = 0.3
MIN_STEP = 0.0025  # m, smallest translation per step: the tail of a move does not crawl, and stays
#: above the 1.5 mm/step at which stage discovery (stages/events.py) sees the TCP at rest
#: m per control step that gripper states move the finger target (pad-to-pad): a 32 mm close
#: takes 8 steps
GRIP_RATE = 0.004
GRIP_DONE = 0.0005  # m, a gripper state's target counts as reached within this
GRIP_REST = 0.005  # m/s of opening speed below which the fingers are at rest (0.25 mm/step)
CORRIDOR_XY = 0.004  # m, xy radius of the descent corridor that ends an approach early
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


def measured_grip_target(phys: Physics) -> float:
    """The pad-to-pad finger target (m) the gripper is servoing to, as its sensors tell it.

    A position servo's force is ``kp (target - q) - kv dq``, so the target is the opening plus
    the summed finger force (and damping) over the gain: observed quantities (``proprio``'s
    opening, its velocity and the gripper force).
    """
    force = phys.grip_force_signed + FINGER_KV * phys.opening_velocity
    return float(phys.opening + force / FINGER_KP)


def grip_toward(goal: float, rate: float = GRIP_RATE) -> Callable[[Physics, int], float]:
    """Gripper law: move the measured finger target towards ``goal`` (m) by ``rate`` per step."""

    def grip(phys: Physics, steps: int) -> float:
        now = measured_grip_target(phys)
        return opening_command(now + float(np.clip(goal - now, -rate, rate)))

    grip.goal = goal  # type: ignore[attr-defined]  # read by grip_reached
    return grip


def grip_reached(goal: float) -> Callable[[Physics, dict], bool]:
    """Done condition of a gripper state: the measured finger target is at ``goal`` (m) and the
    fingers are at rest (a visible stop, which is what ends a grip stage for discovery too)."""

    def done(phys: Physics, memory: dict) -> bool:
        at_rest = abs(phys.opening_velocity) < GRIP_REST
        return abs(measured_grip_target(phys) - goal) < GRIP_DONE and at_rest

    return done


@dataclass
class ExpertState:
    """One expert state.

    Args:
        name: matches the ground-truth stage it is aligned with.
        target: ``(physics, memory) -> (tcp_position, yaw)``; evaluated every step.
        grip: ``(physics, steps_in_state) -> gripper action``; the shipped experts' grips read
            the physics only (:func:`grip_toward`), the step count serves perturbations.
        tol: position tolerance (m) for ``done_when="reached"``.
        done_when: ``"reached"`` (TCP within ``tol`` and yaw within 0.05 rad) or ``"hold"``
            (the TCP holds its target; only ``extra_done`` ends the state, e.g.
            :func:`grip_reached`).
        on_enter: hook to record things in the expert's memory (e.g. the in-hand offset).
        max_steps: give up on the state after this many steps.
        speed: fraction (0, 1] of the controller's per-step translation limit to move at.
        extra_done: an additional condition for leaving the state.
        valid: ``(physics, memory) -> bool``, the state's precondition (e.g. the object is in
            hand while lifting); when it fails the expert goes back to ``fallback``.
        fallback: name of the state to go back to when ``valid`` fails.
        skip: ``(physics, memory) -> bool``: the state's purpose is already served (e.g. the TCP
            is in the descent corridor during an approach); it ends at once, floor included.
        move: the object whose pick-and-place move this state belongs to (``None``: none); the
            expert redoes an earlier move whose object is no longer where that move left it.
    """

    name: str
    target: Target
    grip: Callable[[Physics, int], float]
    tol: float = 0.004
    done_when: str = "reached"
    on_enter: Callable[[Physics, dict], None] | None = None
    max_steps: int = 60
    speed: float = 1.0
    extra_done: Callable[[Physics, dict], bool] | None = field(default=None)
    valid: Callable[[Physics, dict], bool] | None = None
    fallback: str | None = None
    skip: Callable[[Physics, dict], bool] | None = None
    move: str | None = None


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

    The plan is a list of states, but which state applies is re-checked against the physics at
    every step (module docstring), so the expert recovers from drops and can label states that
    another policy reached (``act`` on any state of the env, as DAgger's labeller does).

    Args:
        env: a Discoverse-L env (the unwrapped one is used; the expert reads its physics).
        pacing: ``None`` for the regular expert, or a :class:`Pacing` to randomize each state.
        rng: the generator pacing draws from (required with ``pacing``); seed it per episode.
        recover: go back when the physics undid a state's precondition or a finished move
            (default True); scripted perturbations (near misses) that deviate on purpose turn
            it off.
        floor: keep each state at least ``MIN_STATE_STEPS`` steps (default True: the
            demonstrations' QC rule); a labeller of another policy's states turns it off, so
            its label is the action for the state the physics shows, not a wait.
        follow: also go *forward* to what the physics shows done (default False: the
            demonstrations' expert only advances when its own state ends). A labeller of
            another policy's states turns it on: a learner that lifted the cube without coming
            to rest over it, as the expert does, is labelled "carry", not "approach". Which
            stages are done is judged by the ground-truth predicates, latched by a private
            :class:`~evovla_sb3.envs.ground_truth.StageTracker` that forgets everything from
            the state the expert falls back to (a drop is re-grasped, not skipped).
    """

    def __init__(
        self,
        env,
        pacing: Pacing | None = None,
        rng: np.random.Generator | None = None,
        recover: bool = True,
        floor: bool = True,
        follow: bool = False,
    ):
        if pacing is not None and rng is None:
            raise ValueError("ScriptedExpert(pacing=...) needs a seeded rng=np.random.Generator")
        self.env = env.unwrapped
        self.pacing, self.rng = pacing, rng
        self.recover, self.floor, self.follow = recover, floor, follow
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
        #: steps a state was kept only by the MIN_STATE_STEPS floor (its goal already met)
        self.floor_waits = 0
        #: times the expert went back to redo something (a drop, a knocked-off object)
        self.regressions = 0
        moves = getattr(self.env, "expert_moves", None)
        self._moves = {m.obj: m for m in moves()} if moves is not None else {}
        self._tracker = self._follow_tracker() if self.follow else None

    def _follow_tracker(self) -> StageTracker:
        stages = self.env.ground_truth_stages()
        plan, names = [s.name for s in self.plan], [s.name for s in stages]
        if plan != names:
            raise ValueError(
                f"ScriptedExpert(follow=True) needs {type(self.env).__name__}'s expert plan "
                f"aligned one to one with its ground-truth stages; plan {plan[:3]}..., stages "
                f"{names[:3]}... differ"
            )
        return StageTracker(stages)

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

    @property
    def state_name(self) -> str:
        return self.plan[self.index].name if self.index < len(self.plan) else "done"

    def _goal_met(self, state: ExpertState, phys: Physics, pos, yaw) -> bool:
        if state.done_when == "reached":
            # within tolerance and within one short last step of the target: every move ends
            # at rest (a visible stop, the event that ends a move's stage for discovery)
            err = np.linalg.norm(pos - phys.tcp)
            rot = np.linalg.norm(rotation_error(yaw_down(yaw), phys.arm.tcp_mat))
            done = err < min(state.tol, MIN_STEP) and rot < 0.05
        else:
            done = True
        if done and state.extra_done is not None:
            done = state.extra_done(phys, self.memory)
        return bool(done)

    def _advance_if_done(self, state: ExpertState, phys: Physics, pos, yaw) -> bool:
        if state.skip is not None and state.skip(phys, self.memory):
            return True
        met = self._goal_met(state, phys, pos, yaw)
        if self.floor and self.steps < MIN_STATE_STEPS:
            self.floor_waits += int(met)
            return False
        if self.steps >= state.max_steps:
            return True
        if met and self._held < self._extra:  # paced: linger at the target a little longer
            self._held += 1
            return False
        return met

    def _go_to(self, name: str) -> None:
        """Go back to state ``name`` (or, when an edited plan lacks it, to the first state of
        the same move)."""
        prefix = name.split("/", 1)[0] + "/"
        for match in (lambda n: n == name, lambda n: n.startswith(prefix)):
            for i, state in enumerate(self.plan):
                if match(state.name):
                    self.index, self.steps, self._entered = i, 0, False
                    self.regressions += 1
                    if self._tracker is not None:  # what follows the fallback is to redo
                        self._tracker.complete[i:] = False
                        self._tracker.furthest = min(self._tracker.furthest, i - 1)
                    return
        raise ValueError(f"expert plan has no state {name!r} to fall back to")

    def _resync(self, phys: Physics) -> None:
        """Go back when the physics undid what earlier states achieved (module docstring)."""
        if not self.recover or self.index >= len(self.plan):
            return
        state = self.plan[self.index]
        # an earlier, finished move (its rise passed) whose object was knocked off its place
        # is redone first
        done_moves: list[str] = []
        for prior in self.plan[: self.index]:
            move = self._moves.get(prior.move) if prior.move is not None else None
            if move is not None and prior.name == f"{move.prefix}/rise":
                done_moves.append(prior.move)
        for obj in done_moves:
            move = self._moves[obj]
            if not move.achieved(phys):
                self._go_to(f"{move.prefix}/approach")
                return
        if state.valid is not None and state.fallback is not None:
            if not state.valid(phys, self.memory):
                self._go_to(state.fallback)

    def act(self) -> np.ndarray:
        """Return the next 7-D action in [-1, 1]."""
        phys = self.env.physics
        self._resync(phys)
        if self._tracker is not None and self.index < len(self.plan):
            done = self._tracker.update(phys)
            if done >= self.index:  # the physics shows this state (and maybe more) done
                self.index, self.steps, self._entered = done + 1, 0, False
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
        # the profile is keyed to the remaining error (observable), not to the time in the
        # state: translation and rotation, each in units of its per-step limit, move along one
        # straight line in that 6-D space (so they end together), GAIN of the remaining error
        # per step, at least MIN_STEP until the last 2 MIN_STEP, capped at the state's speed
        error = np.concatenate(
            [
                (pos - phys.tcp) / MAX_TRANSLATION,
                rotation_error(yaw_down(yaw), phys.arm.tcp_mat) / MAX_ROTATION,
            ]
        )
        remaining = max(float(np.linalg.norm(error[:3])), float(np.linalg.norm(error[3:])))
        if remaining > 1e-9:
            cap = state.speed * self._speed
            floor = MIN_STEP / MAX_TRANSLATION
            if remaining > 2 * floor:
                step = min(cap, max(GAIN * remaining, floor))
            else:  # the last few mm at GAIN alone: the move visibly comes to rest
                step = min(cap, GAIN * remaining)
            action[:6] = error * (step / remaining)
        else:
            action[:6] = 0.0
        action[6] = state.grip(phys, self.steps)
        return action
