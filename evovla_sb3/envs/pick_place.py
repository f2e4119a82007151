"""The pick-and-place primitive: nine expert states and the nine stages that judge them.

Stack, Jujube-Cup and Block Bridge are sequences of this primitive (plus a few task-specific
states), so the expert's waypoints and the stage predicates that judge them are written once, from
one :class:`PickPlace` spec, and cannot drift apart. The nine states, as DISCOVERSE's experts have
them:

====  =========  =================================================  ==============================
k     state      expert does                                        stage completes when
====  =========  =================================================  ==============================
0     approach   TCP to ``approach_height`` above the grasp point    TCP within 12 mm of that point
1     descend    TCP down to the grasp point                         TCP within 8 mm of it
2     close      fingers ramp closed onto the object's width        pads within 4 mm of the width
3     secure     fingers squeeze, ramping the grip force up          both pads touch, force high
4     lift       TCP up by ``lift_height``                           object 1 cm short of that
5     carry      object above its place position                     object within 12 mm in xy
6     lower      object down onto its place                          object within 6 mm of place
7     release    fingers ramp open                                  no pad contact, open 2.5 cm
8     rise       TCP up by ``rise_height``, slowly                   80% risen, 3 cm clear of it
====  =========  =================================================  ==============================

Positions are world-frame metres; yaws are radians about world z.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from evovla_sb3.envs.arm import FINGER_KP
from evovla_sb3.envs.expert import (
    CLOSED,
    RAMP_STEPS,
    ExpertState,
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
            near = np.linalg.norm(ph.tcp - above) < 0.012 and ph.opening > w + 0.015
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
            height = self.grasp_offset[2] + (0.0 if self.final else 0.8 * self.rise_height)
            above = ph.tcp[2] > ph.pos(self.obj)[2] + height
            return self._placed(ph) and bool(above) and ph.gripper_clear([self.obj], 0.03)

        preds = (approach, descend, close, secure, lift, carry, lower, release, rise)
        return [Stage(f"{p}/{n}", f) for n, f in zip(STATE_NAMES, preds, strict=True)]

    # -- expert states ---------------------------------------------------------------------------
    def expert_states(self, prefix: str | None = None) -> list[ExpertState]:
        """The nine expert states aligned with :meth:`stages`."""
        p = prefix or self.obj
        w, gy, py = self.width, self.grasp_yaw, self._place_yaw
        key = f"{p}/"

        def grasp_target(ph, mem):
            return self.grasp_point(ph), gy

        def hold(ph, mem):
            return mem[key + "hold"], mem.get(key + "hold_yaw", gy)

        def remember_hold(yaw):
            def enter(ph, mem):
                mem[key + "hold"] = ph.tcp.copy()
                mem[key + "hold_yaw"] = yaw

            return enter

        def lift_enter(ph, mem):
            mem[key + "lift"] = ph.tcp + (0.0, 0.0, self.lift_height)

        def carry_enter(ph, mem):
            mem[key + "in_hand"] = ph.tcp - ph.pos(self.obj)

        def placed_tcp(ph, mem):
            return self.place(ph) + mem[key + "in_hand"]

        def carry_target(ph, mem):
            target = placed_tcp(ph, mem)
            target[2] = max(mem[key + "lift"][2], target[2] + self.carry_clearance)
            return target, py

        def lower_target(ph, mem):
            return placed_tcp(ph, mem) + (0.0, 0.0, 0.002), py

        rising = {}  # this plan's opening at the start of the rise

        def rise_enter(ph, mem):
            mem[key + "rise"] = ph.tcp + (0.0, 0.0, self.rise_height)
            rising["opening"] = ph.opening

        def ramp(start: float, end: float):
            def grip(ph, steps):
                frac = min(1.0, steps / RAMP_STEPS)
                return opening_command(start + frac * (end - start))

            return grip

        def fixed(value):
            return lambda ph, steps: value

        pre_open = opening_command(w + 0.03)  # narrow pre-grasp opening spares neighbours
        above = ExpertState(
            f"{p}/approach",
            lambda ph, mem: (self.grasp_point(ph) + (0.0, 0.0, self.approach_height), gy),
            fixed(pre_open),
            tol=0.005,
            max_steps=80,
        )
        return [
            above,
            ExpertState(f"{p}/descend", grasp_target, fixed(pre_open), tol=0.003),
            ExpertState(
                f"{p}/close",
                hold,
                ramp(w + 0.03, w - 0.002),
                done_when="dwell",
                on_enter=remember_hold(gy),
            ),
            ExpertState(
                f"{p}/secure", hold, ramp(w - 0.002, w - min(w, SQUEEZE_DEPTH)), done_when="dwell"
            ),
            ExpertState(
                f"{p}/lift",
                lambda ph, mem: (mem[key + "lift"], gy),
                fixed(CLOSED),
                tol=0.006,
                on_enter=lift_enter,
            ),
            ExpertState(
                f"{p}/carry",
                carry_target,
                fixed(CLOSED),
                tol=0.004,
                on_enter=carry_enter,
                max_steps=80,
            ),
            ExpertState(f"{p}/lower", lower_target, fixed(CLOSED), tol=0.003),
            ExpertState(
                f"{p}/release",
                hold,
                ramp(w - 0.002, w + 0.03),
                done_when="dwell",
                on_enter=remember_hold(py),
            ),
            ExpertState(
                f"{p}/rise",
                lambda ph, mem: (mem[key + "rise"], py),
                # keep the fingers as they are: spreading them would reach the clearance too soon
                lambda ph, steps: opening_command(rising["opening"]),
                tol=0.006,
                on_enter=rise_enter,
                speed=self.rise_speed,
            ),
        ]
