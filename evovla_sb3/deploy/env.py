"""A robot as a gymnasium env, every action through the safety monitor: what a deployment runs.

:class:`RobotEnv` is the one place where policy actions meet a
:class:`~evovla_sb3.deploy.robot.Robot`: ``step`` filters the action
(:meth:`SafetyMonitor.filter`), sends it, observes, and lets the monitor watch the
observation (:meth:`SafetyMonitor.check`, with the tag watchdog when a tag camera is
attached). A stop holds the robot still and ends the episode (``terminated``, with
``info["safety_stop"]``). Its spaces are the task's pixels spaces (``image``,
``wrist_image``, ``proprio``), so the training stack of :mod:`evovla_sb3.training.envs`
(normalization, shaping, PPO, evaluation) runs on it unchanged through an
:class:`~evovla_sb3.training.envs.EnvSource`.

``info`` holds ``is_success`` (the robot's judgement: the simulator's predicate, an operator on
a real robot), ``safety_stop`` (None or the reason), ``interventions`` (kinds logged this step),
``ee_pose`` (TCP position + wxyz quaternion, base frame, for POE), ``tag_image`` (with tags), and
the simulator's evaluation-only ``stage_complete`` when the robot knows it.

>>> from evovla_sb3.deploy.robot import SimRobot
>>> env = RobotEnv(SimRobot("stack", image_size=32))
>>> obs, info = env.reset(seed=0)
>>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
>>> sorted(obs), info["safety_stop"]
(['image', 'proprio', 'wrist_image'], None)
>>> env.close()
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

from evovla_sb3.deploy.provider import TAG_IMAGE_KEY
from evovla_sb3.deploy.robot import Robot, RobotObservation
from evovla_sb3.deploy.safety import SafetyMonitor

__all__ = ["InterventionLog", "RobotEnv"]


class InterventionLog:
    """Counts every clip and stop of a deployment by kind and appends them to ``path`` as JSON
    lines, with their episode.

    Args:
        path: the ``.jsonl`` file (its folder is created; an existing file is appended to), or
            None to count only.
    """

    def __init__(self, path: str | Path | None) -> None:
        self.path = None if path is None else Path(path)
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        self.counts: dict[str, int] = {}

    def write(self, episode: int, entries) -> None:
        for entry in entries:
            self.counts[entry.kind] = self.counts.get(entry.kind, 0) + 1
        if not entries or self.path is None:
            return
        with self.path.open("a") as f:
            for entry in entries:
                f.write(json.dumps({"episode": episode, **entry.to_json()}) + "\n")


class RobotEnv(gym.Env):
    """A :class:`Robot` behind the gymnasium API with a :class:`SafetyMonitor` on every step.

    Args:
        robot: the robot (e.g. :class:`~evovla_sb3.deploy.robot.SimRobot`).
        monitor: the safety monitor (default: ``SafetyMonitor()`` with the default limits).
        tags: an :class:`~evovla_sb3.deploy.provider.AprilTagPoseProvider` made with
            ``AprilTagPoseProvider.for_robot_env``, for the watchdog on lost tags (it stops
            when the tag camera sees none of the configured tags for ``max_lost_tag_steps``
            steps; one tag hidden under the gripper is normal), or None. Share it with the
            shaping's POE: each frame is detected once.
        max_episode_steps: episode cap, steps >= 1 (truncation).
        recorder: an :class:`~evovla_sb3.evaluation.video.EpisodeRecorder` for third-person and
            wrist video of every episode (``episode_<k>_<camera>.mp4``), or None.
        log: an :class:`InterventionLog` for the monitor's clips and stops, or None.
        on_step: optional ``(env, step)`` hook before each action (e.g. an operator event).
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        robot: Robot,
        monitor: SafetyMonitor | None = None,
        tags=None,
        max_episode_steps: int = 400,
        recorder=None,
        log: InterventionLog | None = None,
        on_step=None,
    ) -> None:
        self.robot = robot
        self.monitor = monitor or SafetyMonitor()
        self.tags = tags
        self.max_episode_steps = int(max_episode_steps)
        self.recorder, self.log, self.on_step = recorder, log, on_step
        self.observation_space = robot.observation_space
        self.action_space = gym.spaces.Box(-1.0, 1.0, (7,), np.float32)
        self.instruction = getattr(robot, "instruction", None)
        self.episode = 0  # index of the current episode (resets without a step do not count)
        self.steps = 0
        self.stops: list[str] = []  # the stop reason of every stopped episode, in order
        self.videos: list[str] = []
        self._last: RobotObservation | None = None
        self._logged = 0

    # -- gym API ----------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._finish_episode()
        self.robot.reset_by_operator(seed)
        self.monitor.reset()
        self.steps = 0
        self._last = self.robot.observe()
        self._capture()
        info = self._info(self._last, None, [])
        return self._obs(self._last), info

    def step(self, action):
        if self.on_step is not None:
            self.on_step(self, self.steps)
        safe = self.monitor.filter(action, self._last.ee_position)
        if safe.stop:
            self.robot.stop()
        else:
            self.robot.act(safe.action)
        obs = self.robot.observe()
        seen = None
        if self.tags is not None:  # the frame POE reads too: detected once (by content)
            seen = len(self.tags.poses(None, {TAG_IMAGE_KEY: obs.images[TAG_IMAGE_KEY]})) > 0
        reason = self.monitor.stopped if safe.stop else None
        reason = reason or self.monitor.check(obs, time.monotonic(), tags_needed=seen)
        if reason is not None and not safe.stop:
            self.robot.stop()  # hold still now; the policy sends nothing more this episode
            obs = self.robot.observe()
        self.steps += 1
        self._last = obs
        self._capture()
        new = self.monitor.log[self._logged :]
        self._logged = len(self.monitor.log)
        if self.log is not None:
            self.log.write(self.episode, new)
        info = self._info(obs, reason, [entry.kind for entry in new])
        success = bool(info["is_success"])
        if reason is not None:
            self.stops.append(reason)
        terminated = success or reason is not None
        truncated = not terminated and (
            self.steps >= self.max_episode_steps or self.robot.episode_over()
        )
        return self._obs(obs), float(success), terminated, truncated, info

    def close(self) -> None:
        self._finish_episode()
        self.robot.close()

    # -- helpers ----------------------------------------------------------------------------
    def _obs(self, obs: RobotObservation) -> dict:
        return {
            "image": obs.images["image"],
            "wrist_image": obs.images["wrist_image"],
            "proprio": np.asarray(obs.proprio, dtype=np.float32),
        }

    def _info(self, obs: RobotObservation, stop: str | None, kinds: list[str]) -> dict:
        info = {
            "is_success": bool(self.robot.success(obs)),
            "safety_stop": stop,
            "interventions": kinds,
            "ee_pose": np.concatenate([obs.ee_position, obs.ee_quaternion]),
        }
        if TAG_IMAGE_KEY in obs.images:
            info[TAG_IMAGE_KEY] = obs.images[TAG_IMAGE_KEY]
        if "stage_complete" in obs.info:  # the simulator's ground truth: evaluation only
            info["stage_complete"] = np.asarray(obs.info["stage_complete"], bool)
        return info

    def _capture(self) -> None:
        if self.recorder is not None:
            self.recorder.add(self.robot.camera_frames(self._last, self.recorder.size))

    def _finish_episode(self) -> None:
        if self.steps == 0:  # nothing happened since the last reset
            if self.recorder is not None:
                self.recorder.clear()
            return
        if self.recorder is not None:
            saved = self.recorder.save(f"episode_{self.episode:03d}")
            self.videos += [str(p) for p in saved]
        self.episode += 1
        self.steps = 0
