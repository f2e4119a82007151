"""The robot interface a deployment drives, and its simulated implementation on our tasks.

A :class:`Robot` has four verbs, :meth:`~Robot.observe` (cameras, arm state, a time stamp),
:meth:`~Robot.act` (one 7-D end-effector delta action of our tasks' layout, see
:mod:`evovla_sb3.envs.controller`: translation 2 cm and rotation 0.1 rad per step at |a| = 1,
gripper -1 closed .. +1 open), :meth:`~Robot.stop` (hold still now) and
:meth:`~Robot.reset_by_operator` (a person puts the scene back; in simulation, a reset), and
declares its ``observation_space`` (the task's pixels space), how success is judged
(:meth:`~Robot.success`: an operator on a real robot) and the frames it records
(:meth:`~Robot.camera_frames`). :class:`~evovla_sb3.deploy.env.RobotEnv` turns it into a
gymnasium env with the safety monitor on every step.

Adapter point for a real arm: subclass :class:`Robot`, fill :class:`RobotObservation` from the
SDK (joint encoders, the TCP pose from its forward kinematics, cameras, the gripper's force if
it reports one, the SDK's time stamp) and turn :meth:`Robot.act`'s delta into the SDK's
Cartesian command; the :class:`~evovla_sb3.deploy.safety.SafetyMonitor` sits between the policy
and :meth:`Robot.act` and needs nothing else. ``evovla deploy --robot mypkg.arm:MyRobot`` builds
it as ``MyRobot(task=..., image_size=..., tag_scene=None, seed=...)``.

>>> robot = SimRobot("stack", image_size=32)
>>> obs = robot.observe()
>>> obs.joint_positions.shape, obs.images["image"].shape
((6,), (32, 32, 3))
>>> robot.close()
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import cv2
import gymnasium as gym
import mujoco
import numpy as np

from evovla_sb3.envs import make_env
from evovla_sb3.envs.arm import FINGER_STROKE

__all__ = ["Robot", "RobotObservation", "SimRobot"]


@dataclass
class RobotObservation:
    """What the robot reports at one instant.

    Attributes:
        images: camera frames by name (``image``: third person, ``wrist_image``, and
            ``tag_image`` when a tag camera is attached), ``(H, W, 3)`` uint8.
        proprio: our tasks' 28-D proprioception for the policy
            (:data:`~evovla_sb3.envs.base.PROPRIO_LAYOUT`): 6 joint angles, finger opening, TCP
            position and wxyz quaternion (the first 14), then 6 joint velocities, the
            opening's velocity, the TCP's linear and angular velocity (base frame) and the
            summed gripper force (N, negative squeezing). A robot adapter must supply all 28;
            one whose gripper reports no force can only run policies trained with that entry
            held at 0.
        ee_position: TCP position in the base frame, m.
        ee_quaternion: TCP wxyz orientation in the base frame.
        joint_positions, joint_velocities: arm joints, rad and rad/s.
        gripper_force: finger force, N, or None when the robot does not report it.
        stamp: when it was measured, s (``time.monotonic`` clock).
        info: whatever else the implementation knows (the simulator's ``info`` dict).
    """

    images: dict[str, np.ndarray]
    proprio: np.ndarray
    ee_position: np.ndarray
    ee_quaternion: np.ndarray
    joint_positions: np.ndarray
    joint_velocities: np.ndarray
    gripper_force: float | None
    stamp: float
    info: dict = field(default_factory=dict)


class Robot(ABC):
    """A robot a policy can be deployed to (see the module docstring for the adapter point)."""

    control_hz: float = 20.0
    #: the task's pixels observation space (``image``, ``wrist_image``, ``proprio``)
    observation_space: gym.spaces.Dict
    instruction: str | None = None

    @abstractmethod
    def observe(self) -> RobotObservation:
        """The current observation (blocks until fresh data arrives)."""

    @abstractmethod
    def act(self, action: np.ndarray) -> None:
        """Send one 7-D action (already checked by the safety monitor)."""

    @abstractmethod
    def stop(self) -> None:
        """Stop moving now and hold the current pose."""

    @abstractmethod
    def reset_by_operator(self, seed: int | None = None) -> None:
        """Have the scene put back for a new episode (a person on a real robot)."""

    @abstractmethod
    def success(self, obs: RobotObservation) -> bool:
        """Whether the task is done now (a real robot asks its operator or a success detector)."""

    def episode_over(self) -> bool:
        """Whether the robot ended the episode on its own (e.g. the simulator's time limit)."""
        return False

    def camera_frames(self, obs: RobotObservation, size: tuple[int, int]) -> dict[str, np.ndarray]:
        """Third-person and wrist frames to record at ``size``, ``(H, W, 3)`` uint8, for the
        instant of ``obs`` (default: its images resized; no second read of the cameras)."""
        images = obs.images
        h, w = size
        return {
            "third_person": cv2.resize(images["image"], (w, h)),
            "wrist": cv2.resize(images["wrist_image"], (w, h)),
        }

    def close(self) -> None:  # noqa: B027 - optional
        """Release the robot's resources."""


class SimRobot(Robot):
    """One of our MuJoCo tasks behind the :class:`Robot` interface.

    Args:
        task: task name (``stack``, ``jujube_cup``, ``block_bridge``).
        image_size: side of the policy cameras, px.
        tag_scene: a :class:`~evovla_sb3.deploy.sim_tags.TagScene` to add AprilTags and a
            tag camera (its frame is ``images["tag_image"]``), or None.
        seed: seed of the first reset; each later :meth:`reset_by_operator` without a seed
            uses the next one.
    """

    def __init__(self, task: str, image_size: int = 64, tag_scene=None, seed: int = 0) -> None:
        edits = [tag_scene] if tag_scene is not None else []
        self.env = make_env(task, obs_mode="pixels", image_size=image_size, scene_edits=edits)
        self.base = self.env.unwrapped
        self.tag_scene = tag_scene
        self.task = task
        self._seed = int(seed)
        self.observation_space = self.env.observation_space
        self.instruction = self.base.instruction
        self._obs, self._info = self.env.reset(seed=self._seed)
        self.done = False
        self.steps = 0

    def observe(self) -> RobotObservation:
        arm, data = self.base.physics.arm, self.base.data
        images = {k: self._obs[k] for k in ("image", "wrist_image")}
        if self.tag_scene is not None:
            from evovla_sb3.deploy.sim_tags import TAG_CAMERA

            hw = (self.tag_scene.height, self.tag_scene.width)
            images["tag_image"] = self.base.render_camera(TAG_CAMERA, hw)
        proprio = np.asarray(self._obs["proprio"], dtype=np.float64)
        force = float(np.abs(data.actuator_force[arm.finger_act]).sum())
        return RobotObservation(
            images=images,
            proprio=self._obs["proprio"],
            ee_position=proprio[7:10].copy(),
            ee_quaternion=proprio[10:14].copy(),
            joint_positions=data.qpos[arm.qpos_idx].copy(),
            joint_velocities=data.qvel[arm.dof_idx].copy(),
            gripper_force=force,
            stamp=time.monotonic(),
            info=dict(self._info),
        )

    def act(self, action: np.ndarray) -> None:
        self._obs, _, terminated, truncated, self._info = self.env.step(
            np.asarray(action, dtype=np.float32)
        )
        self.done = bool(terminated or truncated)
        self.steps += 1

    def stop(self) -> None:
        # a zero action holds the controller's goal pose (envs/controller.py); the gripper
        # keeps its current opening
        hold = np.zeros(7, np.float32)
        opening = self.base.physics.arm.finger_opening
        hold[6] = np.clip(opening / FINGER_STROKE - 1.0, -1.0, 1.0)  # both fingers: 0 .. 2 x stroke
        self.act(hold)

    def reset_by_operator(self, seed: int | None = None) -> None:
        self._seed = self._seed + 1 if seed is None else int(seed)
        self._obs, self._info = self.env.reset(seed=self._seed)
        self.done = False
        self.steps = 0

    def success(self, obs: RobotObservation) -> bool:
        return bool(obs.info.get("is_success", False))

    def episode_over(self) -> bool:
        return self.done

    def camera_frames(self, obs: RobotObservation, size: tuple[int, int]) -> dict[str, np.ndarray]:
        # the simulator is still at obs's instant: render the cameras sharper than the policy's
        return {c: self.base.render_camera(c, size) for c in ("third_person", "wrist")}

    def occlude_tags(self, on: bool = True) -> None:
        """Put a panel in front of the tag camera (True) or park it away (False), as a person
        or the arm would block the view; needs a ``tag_scene``."""
        if self.tag_scene is None:
            raise ValueError("occlude_tags needs a SimRobot built with a tag_scene")
        self.tag_scene.place_occluder(self.base.model, self.base.data, on)
        mujoco.mj_kinematics(self.base.model, self.base.data)  # the next render sees it

    def close(self) -> None:
        self.env.close()
