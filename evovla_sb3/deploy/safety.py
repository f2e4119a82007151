"""The safety monitor between a policy and a robot: clip what can be clipped, stop otherwise.

Before every action (:meth:`SafetyMonitor.filter`):

* non-finite actions become "hold still" and the episode stops;
* the translation and rotation per step are clipped to ``max_step_translation`` /
  ``max_step_rotation`` (the action's norm, not per axis, so the direction is kept);
* the TCP goal the actions integrate to (the controller's goal: previous goal + translation,
  re-anchored to the measured TCP when they drift 3 cm apart) is clamped into the workspace box
  shrunk by ``workspace_margin``; the gripper command into [-1, 1].

After every observation (:meth:`SafetyMonitor.check`), the episode stops when a joint moves faster
than ``max_joint_velocity``, the gripper force exceeds ``max_gripper_force`` (where the robot
reports it), the observation is older than ``max_observation_age`` seconds (a stalled camera or
driver), the tags of the objects POE needs have been lost for ``max_lost_tag_steps`` steps in a
row, the TCP is outside the workspace box, or the operator pressed stop
(:meth:`SafetyMonitor.request_stop`). Every clip and stop is an :class:`Intervention` in
:attr:`SafetyMonitor.log` with its reason, the step and the action before and after.

>>> limits = SafetyLimits(workspace_low=(0.1, -0.3, 0.0), workspace_high=(0.5, 0.3, 0.4))
>>> monitor = SafetyMonitor(limits)
>>> safe = monitor.filter(np.array([5.0, 0, 0, 0, 0, 0, 1]), ee_position=np.array([0.3, 0, 0.2]))
>>> float(np.linalg.norm(safe.action[:3]) * monitor.translation_scale) <= 0.02 + 1e-12
True
>>> [i.kind for i in monitor.log]
['clip_translation']
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from evovla_sb3.envs.controller import GOAL_REANCHOR_POS, MAX_ROTATION, MAX_TRANSLATION
from evovla_sb3.errors import EvoVLAError

__all__ = ["Intervention", "SafeAction", "SafetyError", "SafetyLimits", "SafetyMonitor"]


class SafetyError(EvoVLAError, ValueError):
    """Safety limits that cannot be enforced (names the field and the fix)."""


@dataclass(frozen=True)
class SafetyLimits:
    """What the monitor enforces.

    Args:
        workspace_low, workspace_high: corners of the TCP's allowed box in the base frame, m.
            The default floor, 1.5 cm under the table top, puts the commanded floor (with the
            margin) 1.5 cm above it: our experts grasp 2.9 cm cubes with the TCP at 1.7 cm.
        workspace_margin: commands keep the TCP goal this far inside the box, m, >= 0. A
            blocked or contorted arm (pushing into the table, twisting at the same time) can sit
            up to the controller's re-anchoring distance (3 cm) from its goal, hence 0.03.
        max_step_translation: TCP translation per step, m, > 0 (the controller's full scale is
            0.02).
        max_step_rotation: TCP rotation per step, rad, > 0 (full scale 0.1).
        max_joint_velocity: any arm joint, rad/s, > 0.
        max_gripper_force: finger force, N, > 0 (checked only where the robot reports it).
        max_observation_age: s, > 0.
        max_lost_tag_steps: consecutive steps without the needed tags before stopping, >= 1.
            The default, 40 (2 s at 20 Hz), is 1.5x the longest gap with no tag detected that
            the scripted Stack expert causes with the default tag camera (21-27 steps measured
            over 6 episodes: the arm hides the cubes as it carries one over another).
    """

    workspace_low: tuple[float, float, float] = (0.05, -0.35, -0.015)
    workspace_high: tuple[float, float, float] = (0.60, 0.35, 0.45)
    workspace_margin: float = 0.03
    max_step_translation: float = 0.015
    max_step_rotation: float = 0.08
    max_joint_velocity: float = 3.0
    max_gripper_force: float = 30.0
    max_observation_age: float = 0.5
    max_lost_tag_steps: int = 40

    def __post_init__(self) -> None:
        low, high = np.asarray(self.workspace_low, float), np.asarray(self.workspace_high, float)
        if (
            low.shape != (3,)
            or high.shape != (3,)
            or not np.all(high - low > 2 * self.workspace_margin)
        ):
            raise SafetyError(
                f"workspace_low={self.workspace_low}, workspace_high={self.workspace_high}: need "
                f"three coordinates each with high - low > 2 x workspace_margin "
                f"({self.workspace_margin} m)"
            )
        positive = (
            "workspace_margin",
            "max_step_translation",
            "max_step_rotation",
            "max_joint_velocity",
            "max_gripper_force",
            "max_observation_age",
        )
        for name in positive:
            value = getattr(self, name)
            ok = value >= 0 if name == "workspace_margin" else value > 0
            if not (np.isfinite(value) and ok):
                raise SafetyError(f"SafetyLimits.{name}={value}: must be a finite number > 0")
        if self.max_lost_tag_steps < 1:
            raise SafetyError(f"max_lost_tag_steps={self.max_lost_tag_steps}: must be >= 1")

    @classmethod
    def load(cls, path) -> SafetyLimits:
        """Read limits from a TOML / JSON file of these fields (missing ones keep defaults)::

        workspace_low = [0.1, -0.3, 0.0]
        workspace_high = [0.5, 0.3, 0.4]
        max_lost_tag_steps = 20
        """
        from evovla_sb3.loading import InputFileError, read_mapping, typed_fields

        data = read_mapping(path, SafetyError, "safety limits file")
        try:
            return cls(**typed_fields(cls, data, str(path)))
        except InputFileError as err:  # e.g. a string where a number belongs
            raise SafetyError(str(err)) from err


@dataclass(frozen=True)
class Intervention:
    """One clip or stop, as logged."""

    step: int
    kind: str  # clip_translation, clip_rotation, clip_workspace, clip_gripper, stop_<reason>
    reason: str
    before: list | None = None
    after: list | None = None

    def to_json(self) -> dict:
        return {"step": self.step, "kind": self.kind, "reason": self.reason,
                "before": self.before, "after": self.after}  # fmt: skip


@dataclass
class SafeAction:
    """The action to send (``stop``: send nothing more this episode; hold still instead)."""

    action: np.ndarray
    stop: bool = False
    reasons: list[str] = field(default_factory=list)


class SafetyMonitor:
    """Filters actions and watches observations against :class:`SafetyLimits` (module doc).

    Args:
        limits: the limits.
        translation_scale: metres of TCP translation per unit of action (our tasks: 0.02).
        rotation_scale: radians of TCP rotation per unit of action (our tasks: 0.1).
    """

    def __init__(
        self,
        limits: SafetyLimits | None = None,
        translation_scale: float = MAX_TRANSLATION,
        rotation_scale: float = MAX_ROTATION,
    ) -> None:
        self.limits = limits or SafetyLimits()
        self.translation_scale, self.rotation_scale = (
            float(translation_scale),
            float(rotation_scale),
        )
        self.log: list[Intervention] = []
        self.step = 0
        self.stopped: str | None = None  # the reason, once stopped
        self.goal: np.ndarray | None = None  # the TCP goal the sent actions integrate to, m
        self._lost_steps = 0
        self._operator: str | None = None

    # -- before the action --------------------------------------------------------------------
    def filter(self, action, ee_position) -> SafeAction:
        """The safe version of ``action`` given the measured TCP position (base frame, m)."""
        lim = self.limits
        a = np.asarray(action, dtype=np.float64).reshape(-1).copy()
        before = a.tolist()
        if self.stopped is not None:
            return SafeAction(np.zeros(7), True, [self.stopped])
        if a.shape != (7,) or not np.all(np.isfinite(a)):
            self._stop("stop_bad_action", f"action {before} is not 7 finite numbers")
            return SafeAction(np.zeros(7), True, [self.stopped])
        reasons = []
        move = a[:3] * self.translation_scale  # m
        norm = float(np.linalg.norm(move))
        if norm > lim.max_step_translation:
            move *= lim.max_step_translation / norm
            reasons.append(("clip_translation", f"{norm:.4f} m > {lim.max_step_translation} m"))
        ee = np.asarray(ee_position, dtype=np.float64)
        # the controller integrates deltas onto its own goal, which can run ahead of a lagging
        # arm (envs/controller.py): the box applies to the same integrated goal, re-anchored to
        # the measured TCP when they drift apart as the controller does
        if self.goal is None or np.linalg.norm(self.goal - ee) > GOAL_REANCHOR_POS:
            self.goal = ee.copy()
        low = np.asarray(lim.workspace_low) + lim.workspace_margin
        high = np.asarray(lim.workspace_high) - lim.workspace_margin
        target = np.clip(self.goal + move, low, high)
        if not np.allclose(target, self.goal + move):
            wanted = np.round(self.goal + move, 4).tolist()
            reasons.append(("clip_workspace", f"target {wanted} outside "
                            f"{low.round(4).tolist()}..{high.round(4).tolist()}"))  # fmt: skip
            move = target - self.goal
            # a goal already past the soft box (an overshoot) is brought back at the step limit
            back = float(np.linalg.norm(move))
            if back > lim.max_step_translation:
                move *= lim.max_step_translation / back
        self.goal = self.goal + move
        rot = a[3:6] * self.rotation_scale
        angle = float(np.linalg.norm(rot))
        if angle > lim.max_step_rotation:
            rot *= lim.max_step_rotation / angle
            reasons.append(("clip_rotation", f"{angle:.4f} rad > {lim.max_step_rotation} rad"))
        grip = float(np.clip(a[6], -1.0, 1.0))
        if grip != a[6]:
            reasons.append(("clip_gripper", f"gripper {a[6]:.3f} outside [-1, 1]"))
        safe = np.concatenate([move / self.translation_scale, rot / self.rotation_scale, [grip]])
        for kind, reason in reasons:
            self.log.append(Intervention(self.step, kind, reason, before, safe.tolist()))
        return SafeAction(safe, False, [r for _, r in reasons])

    # -- after the observation ----------------------------------------------------------------
    def check(self, obs, now: float, tags_needed: bool | None = None) -> str | None:
        """Watch one :class:`~evovla_sb3.deploy.robot.RobotObservation`; the stop reason, or
        None. ``tags_needed``: whether the tags POE needs were seen this step (None: not
        watched)."""
        lim = self.limits
        self.step += 1
        if self.stopped is not None:
            return self.stopped
        if self._operator is not None:
            return self._stop("stop_operator", self._operator)
        age = now - obs.stamp
        if age > lim.max_observation_age:
            return self._stop("stop_stale_observation", f"observation {age:.3f} s old")
        speed = float(np.max(np.abs(obs.joint_velocities)))
        if speed > lim.max_joint_velocity:
            return self._stop("stop_joint_velocity", f"joint speed {speed:.2f} rad/s")
        if obs.gripper_force is not None and obs.gripper_force > lim.max_gripper_force:
            return self._stop("stop_gripper_force", f"gripper force {obs.gripper_force:.1f} N")
        ee = np.asarray(obs.ee_position)
        if np.any(ee < lim.workspace_low) or np.any(ee > lim.workspace_high):
            return self._stop("stop_workspace", f"TCP {np.round(ee, 4).tolist()} outside the box")
        if tags_needed is not None:
            self._lost_steps = 0 if tags_needed else self._lost_steps + 1
            if self._lost_steps >= lim.max_lost_tag_steps:
                return self._stop("stop_lost_tags", f"tags lost for {self._lost_steps} steps")
        return None

    def request_stop(self, reason: str = "operator stop") -> None:
        """The operator's stop button: the next :meth:`check` stops the episode."""
        self._operator = reason

    def reset(self) -> None:
        """A new episode: clears the stop, the watchdog and the step count (keeps the log)."""
        self.stopped, self._operator, self._lost_steps, self.step = None, None, 0, 0
        self.goal = None

    def _stop(self, kind: str, reason: str) -> str:
        self.stopped = f"{kind}: {reason}"
        self.log.append(Intervention(self.step, kind, reason))
        return self.stopped
