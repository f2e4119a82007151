"""The pick-and-place primitive: nine expert states and the nine stages that judge them.

Stack, Jujube-Cup and Block Bridge are sequences of this primitive (plus a few task-specific
states), so the expert's waypoints and the stage predicates that judge them are written once, from
one :class:`PickPlace` spec, and cannot drift apart. The nine states, as DISCOVERSE's experts have
them:

====  =========  =================================================  ==============================
k     state      expert does                                        stage completes when
====  =========  =================================================  ==============================
0     approach   TCP to ``approach_height`` above the grasp point    TCP within 6 mm of that point
1     descend    TCP down to the grasp point                         TCP within 8 mm of it
2     close      finger target closes 4 mm/step onto the width       pads within 4 mm of the width
3     secure     finger target squeezes until the force is high      both pads touch, force high
4     lift       TCP up to ``lift_height`` above the grasp point     object 1 cm short of that
5     carry      object above its place position                     object within 12 mm in xy
6     lower      object down onto its place                          object within 6 mm of place
7     release    finger target opens until the pads are apart        no pad contact, open 2.5 cm
8     rise       TCP up by ``rise_height``, slowly                   80% risen (or 5 cm clear)
                                                                     and 3 cm clear of it
====  =========  =================================================  ==============================

Every state ends on measured quantities (the TCP at rest within tolerance, the finger target
reached with the fingers at rest, the grip force), and its target is a function of the current
poses; a failed precondition sends the expert back to the move's approach
(:class:`~evovla_sb3.envs.expert.ScriptedExpert`). Ground truth closes over a primitive: a later
stage implies the earlier ones (:mod:`~evovla_sb3.envs.ground_truth`).

Positions are world-frame metres; yaws are radians about world z.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from evovla_sb3.envs.arm import FINGER_KP
from evovla_sb3.envs.expert import (
    CLOSED,
    CORRIDOR_XY,
    ExpertState,
    grip_reached,
    grip_toward,
    measured_grip_target,
    opening_command,
    rotation_error,
    yaw_down,
)
from evovla_sb3.envs.ground_truth import Stage
from evovla_sb3.envs.physics import Physics

STATE_NAMES = (
    "approach",
    "descend",
    "close",
    "secure",
    "lift",
    "carry",
    "lower",
    "release",
    "rise",
)
SQUEEZE_DEPTH = 0.024  # m, how far below the object's width the secure state drives the fingers
#: fraction of the full squeeze force (FINGER_KP x depth) that counts as a secure grasp: reached
#: late in the secure state's ramp, so the stage ends about when the expert's state does
GRIP_FORCE_FRACTION = 0.85
#: m above the grasp point below which an approach climbs back up rather than moving sideways:
#: the pads end 1 cm below the TCP, so they stay ~2 cm above a 3 cm object's top
APPROACH_FLOOR = 0.045
#: m, the approach stage completes within this of the pre-grasp point: close to where the
#: expert's move comes to rest, so the stage ends with the physical stop discovery sees
APPROACH_GT_TOL = 0.006
APPROACH_NEAR_XY = 0.02  # m: within this of the pre-grasp point in xy, the hand is "over" it
#: control steps the squeeze takes to reach the secure force (its rate follows from the depth
#: needed, so thin handles and cubes alike take this long)
SECURE_STEPS = 7
RELEASE_RATE = 0.008  # m/step of the release: from the squeeze to the pre-grasp opening in ~7


@dataclass(frozen=True)
class PickPlace:
    """Move one object to a place.

    Args:
        obj: body name of the object.
        width: object extent along the closing axis (m).
        place: ``physics -> position`` of the object's centre once placed (m, world).
        grasp_offset: TCP position relative to the object's centre at grasp (m, world frame).
        grasp_yaw: gripper yaw while grasping (rad).
        place_yaw: gripper yaw while placing (rad); ``None`` keeps ``grasp_yaw``.
        approach_height: height of the pre-grasp point above the grasp point (m).
        lift_height: lift after grasping (m).
        carry_clearance: object bottom clearance above the place while carrying (m).
        rise_height: retreat after release (m).
        rise_speed: fraction of full speed for the retreat; slow enough that the state lasts >= 6
            steps before the 3 cm clearance of the final stage (and success) is reached.
        place_tol: xy tolerance (m) of the lower/release stages.
        final: the task's last move: its rise stage completes at the success clearance alone.
        achieved_fn: ``physics -> bool``, whether the move's result still stands (the expert
            redoes the move when it stops holding); ``None``: the object is near its place
            (twice the place tolerance in xy, 1 cm in z) and out of the hand.
        name: prefix of the state and stage names; ``None``: the object's name.
    """

    obj: str
    width: float
    place: Callable[[Physics], np.ndarray]
    grasp_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    grasp_yaw: float = 0.0
    place_yaw: float | None = None
    approach_height: float = 0.10
    lift_height: float = 0.07
    carry_clearance: float = 0.04
    rise_height: float = 0.06
    rise_speed: float = 0.3
    place_tol: float = 0.01
    final: bool = False
    achieved_fn: Callable[[Physics], bool] | None = None
    name: str | None = None

    @property
    def prefix(self) -> str:
        return self.name or self.obj

    def near_place(self, phys: Physics) -> bool:
        """The object is near its place (twice the place tolerance in xy, 1 cm in z)."""
        delta = phys.pos(self.obj) - self.place(phys)
        return bool(np.hypot(delta[0], delta[1]) < 2 * self.place_tol and abs(delta[2]) < 0.01)

    def over_place(self, phys: Physics) -> bool:
        """The object is over its place: near it in xy, at most 1 cm above it."""
        delta = phys.pos(self.obj) - self.place(phys)
        return bool(np.hypot(delta[0], delta[1]) < 2 * self.place_tol and delta[2] < 0.01)

    def achieved(self, phys: Physics) -> bool:
        """The move's result stands: the object is (still) placed and not in the hand."""
        if self.achieved_fn is not None:
            return bool(self.achieved_fn(phys))
        return self.near_place(phys) and not phys.grasped(self.obj)

    # -- geometry ------------------------------------------------------------------------------
    def grasp_point(self, phys: Physics) -> np.ndarray:
        return phys.pos(self.obj) + np.asarray(self.grasp_offset)

    @property
    def _place_yaw(self) -> float:
        return self.grasp_yaw if self.place_yaw is None else self.place_yaw

    def _placed(self, phys: Physics, z_tol: float = 0.006) -> bool:
        delta = phys.pos(self.obj) - self.place(phys)
        return bool(np.hypot(delta[0], delta[1]) < self.place_tol and abs(delta[2]) < z_tol)

    def _grip_force(self, phys: Physics) -> float:
        return float(np.abs(phys.data.actuator_force[phys.arm.finger_act]).sum())

    @staticmethod
    def _aligned(phys: Physics, yaw: float, tol: float = 0.1) -> bool:
        """The gripper points down at ``yaw`` within ``tol`` (rad)."""
        return float(np.linalg.norm(rotation_error(yaw_down(yaw), phys.arm.tcp_mat))) < tol

    @property
    def _secure_force(self) -> float:
        """Summed finger force (N) that marks a secure grasp of this object."""
        return GRIP_FORCE_FRACTION * FINGER_KP * min(self.width, SQUEEZE_DEPTH)

    # -- ground-truth stages ---------------------------------------------------------------------
    def stages(self, prefix: str | None = None) -> list[Stage]:
        """The nine ground-truth stages, named ``"<prefix>/<state>"``."""
        p = prefix or self.obj
        w = self.width

        def approach(ph: Physics) -> bool:
            above = self.grasp_point(ph) + (0.0, 0.0, self.approach_height)
            near = np.linalg.norm(ph.tcp - above) < APPROACH_GT_TOL and ph.opening > w + 0.015
            return bool(near) and self._aligned(ph, self.grasp_yaw)

        def descend(ph: Physics) -> bool:
            return bool(np.linalg.norm(ph.tcp - self.grasp_point(ph)) < 0.008)

        def close(ph: Physics) -> bool:
            near = np.linalg.norm(ph.tcp - self.grasp_point(ph)) < 0.012
            return bool(near and ph.opening < w + 0.004)

        def secure(ph: Physics) -> bool:
            return ph.grasped(self.obj) and self._grip_force(ph) > self._secure_force

        def lift(ph: Physics) -> bool:
            lifted = ph.initial_pos[self.obj][2] + self.lift_height - 0.01
            return bool(ph.pos(self.obj)[2] > lifted and ph.grasped(self.obj))

        def carry(ph: Physics) -> bool:
            delta = ph.pos(self.obj) - self.place(ph)
            above = np.hypot(delta[0], delta[1]) < 0.012 and delta[2] > 0.01
            return bool(above) and self._aligned(ph, self._place_yaw)

        def lower(ph: Physics) -> bool:
            return self._placed(ph) and ph.grasped(self.obj)

        def release(ph: Physics) -> bool:
            left, right = ph.pads_touching(self.obj)
            return self._placed(ph) and not (left or right) and ph.opening > w + 0.025

        def rise(ph: Physics) -> bool:
            # a task's last rise uses only the success clearance, so that its last stage and its
            # success land on the same step; the others also want most of the rise done
            # (or, whatever path the hand leaves by, 5 cm clear of the object)
            height = self.grasp_offset[2] + (0.0 if self.final else 0.8 * self.rise_height)
            above = ph.tcp[2] > ph.pos(self.obj)[2] + height
            if not (self._placed(ph) and ph.gripper_clear([self.obj], 0.03)):
                return False
            return bool(above) or ph.gripper_clear([self.obj], 0.05)

        preds = (approach, descend, close, secure, lift, carry, lower, release, rise)
        return [Stage(f"{p}/{n}", f) for n, f in zip(STATE_NAMES, preds, strict=True)]

    # -- expert states ---------------------------------------------------------------------------
    def expert_states(self, prefix: str | None = None) -> list[ExpertState]:
        """The nine expert states aligned with :meth:`stages`.

        Grippers move by :func:`~evovla_sb3.envs.expert.grip_toward` and end on the measured
        finger target or force. Each state's precondition sends the expert back to this move's
        approach when it fails: descend needs the TCP over the object, close and secure the TCP
        at it, lift, carry and lower the object in hand, release the object at its place, rise
        the move achieved (placed, out of the hand).
        """
        p = prefix or self.prefix
        w, gy, py = self.width, self.grasp_yaw, self._place_yaw
        key = f"{p}/"
        approach = f"{p}/approach"
        pre_open = w + 0.03  # m, narrow pre-grasp opening spares neighbours

        def grasp_target(ph, mem):
            return self.grasp_point(ph), gy

        def centre_target(ph, mem):
            """Over the grasp point at the hand's height: centre, do not push down."""
            return np.array([*self.grasp_point(ph)[:2], ph.tcp[2]]), gy

        def hold(ph, mem):
            return mem[key + "hold"], mem.get(key + "hold_yaw", gy)

        def remember_hold(yaw):
            def enter(ph, mem):
                mem[key + "hold"] = ph.tcp.copy()
                mem[key + "hold_yaw"] = yaw

            return enter

        # targets are functions of what is observable now (the object's and its place's poses,
        # the TCP), not of where the hand was when the state began: the expert labels a state a
        # learner reached as it would its own
        def lift_z(ph) -> float:
            return ph.initial_pos[self.obj][2] + self.grasp_offset[2] + self.lift_height

        def lift_target(ph, mem):
            return np.array([ph.tcp[0], ph.tcp[1], lift_z(ph)]), gy

        def placed_tcp(ph, mem):
            return self.place(ph) + (ph.tcp - ph.pos(self.obj))  # the current in-hand offset

        def carry_target(ph, mem):
            target = placed_tcp(ph, mem)
            target[2] = max(lift_z(ph), target[2] + self.carry_clearance)
            return target, py

        def lower_target(ph, mem):
            return placed_tcp(ph, mem) + (0.0, 0.0, 0.002), py

        def rise_target(ph, mem):
            z = self.place(ph)[2] + self.grasp_offset[2] + self.rise_height
            return np.array([ph.tcp[0], ph.tcp[1], z]), py

        def in_corridor(ph, mem):
            """TCP over the grasp point, between it and the pre-grasp height, fingers open."""
            d = ph.tcp - self.grasp_point(ph)
            over = np.hypot(d[0], d[1]) < CORRIDOR_XY and 0.004 < d[2] < self.approach_height
            return bool(over and ph.opening > w + 0.015 and self._aligned(ph, gy, 0.05))

        def at_object(ph, mem):
            return bool(np.linalg.norm(ph.tcp - self.grasp_point(ph)) < 0.02)

        def in_hand(ph, mem):
            left, right = ph.pads_touching(self.obj)
            return left or right

        def secured(ph, mem):
            return ph.grasped(self.obj) and self._grip_force(ph) > self._secure_force

        def fixed(value):
            return lambda ph, steps: value

        squeeze = w - min(w, SQUEEZE_DEPTH)
        # from the close's goal (2 mm inside the object) to the secure depth in SECURE_STEPS
        secure_rate = (GRIP_FORCE_FRACTION * min(w, SQUEEZE_DEPTH) - 0.002) / (SECURE_STEPS - 0.5)
        released = grip_reached(pre_open)

        def approach_target(ph, mem):
            # above the grasp point; a hand already lower and nearly over the object (a
            # learner's, or after a drop), clear of the object's top, corrects xy at its own
            # height instead of climbing back
            target = self.grasp_point(ph) + (0.0, 0.0, self.approach_height)
            floor = self.grasp_point(ph)[2] + APPROACH_FLOOR
            near = np.hypot(*(ph.tcp - target)[:2]) < APPROACH_NEAR_XY
            if near and floor < ph.tcp[2] < target[2]:
                target[2] = ph.tcp[2]
            return target, gy

        states = [
            ExpertState(
                approach,
                approach_target,
                grip_toward(pre_open, rate=1.0),
                tol=0.005,
                max_steps=80,
                skip=in_corridor,
            ),
            ExpertState(
                f"{p}/descend",
                grasp_target,
                grip_toward(pre_open, rate=1.0),
                tol=0.003,
                valid=lambda ph, mem: bool(np.hypot(*(ph.tcp - self.grasp_point(ph))[:2]) < 0.015),
            ),
            ExpertState(
                f"{p}/close",
                centre_target,
                grip_toward(w - 0.002),
                done_when="hold",
                extra_done=grip_reached(w - 0.002),
                valid=at_object,
            ),
            ExpertState(
                f"{p}/secure",
                centre_target,
                grip_toward(squeeze, rate=secure_rate),
                done_when="hold",
                extra_done=secured,
                valid=at_object,
            ),
            ExpertState(
                f"{p}/lift",
                lift_target,
                fixed(CLOSED),
                tol=0.006,
                valid=in_hand,
            ),
            ExpertState(
                f"{p}/carry",
                carry_target,
                fixed(CLOSED),
                tol=0.004,
                max_steps=80,
                valid=in_hand,
            ),
            ExpertState(f"{p}/lower", lower_target, fixed(CLOSED), tol=0.003, valid=in_hand),
            ExpertState(
                f"{p}/release",
                hold,
                grip_toward(pre_open, rate=RELEASE_RATE),
                done_when="hold",
                extra_done=lambda ph, mem: (
                    released(ph, mem) and not any(ph.pads_touching(self.obj))
                ),
                on_enter=remember_hold(py),
                # let go only over the object's place (it may drop below it: the jujube)
                valid=lambda ph, mem: self.over_place(ph) or self.achieved(ph),
            ),
            ExpertState(
                f"{p}/rise",
                rise_target,
                # keep the fingers where they are (the measured target): spreading them would
                # reach the clearance too soon
                lambda ph, steps: opening_command(measured_grip_target(ph)),
                tol=0.006,
                speed=self.rise_speed,
                valid=lambda ph, mem: self.achieved(ph),
            ),
        ]
        for state in states[1:]:
            state.fallback = approach
        for state in states:
            state.move = self.obj
        return states
