"""POE's pose provider on a robot: objects from AprilTags, the end effector from the arm.

:class:`AprilTagPoseProvider` is a :class:`~evovla_sb3.wrappers.providers.PoseProvider`: the
gripper pose comes from an observation slice (what the arm reports), the target object's from
the tags in the tag camera's frame (:class:`~evovla_sb3.deploy.tags.AprilTagPoseEstimator`).
When the target's tag is not seen (occluded by the arm, out of view) it returns None and POE
skips that transition. One detection per frame: the wrappers may ask for two targets of the
same observation (a stage advance switches the target), and the frame is detected once.

In the simulator, :class:`~evovla_sb3.deploy.sim_tags.TagCameraObservation` puts the tag
camera's frame into the observation as ``tag_image``::

    scene = TagScene()
    env = TagCameraObservation(make_env("stack", obs_mode="pixels", scene_edits=[scene]), scene)
    provider = AprilTagPoseProvider(AprilTagPoseEstimator(scene.config()))
    env = shape_env(env, scorer, dictionary, pose_provider=provider)
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from typing import Any

import numpy as np

from evovla_sb3.deploy.tags import AprilTagPoseEstimator, TagPose
from evovla_sb3.wrappers.providers import MissingPoseError, Pose, PoseProvider

__all__ = ["TAG_IMAGE_KEY", "AprilTagPoseProvider"]

TAG_IMAGE_KEY = "tag_image"


class AprilTagPoseProvider(PoseProvider):
    """End-effector pose from ``obs[ee[0]][ee[1]:ee[1] + 7]`` (position, wxyz quaternion),
    target pose from the AprilTags in ``image(obs, info)``.

    Args:
        estimator: the tag camera's :class:`AprilTagPoseEstimator`.
        ee: ``(key, start)`` of the gripper pose in the observation (our tasks: the TCP pose
            at ``proprio[7:14]``), or ``(obs, info) -> 7 numbers``.
        image: ``(obs, info) -> frame``; default ``obs["tag_image"]``.
        default: object used when a stage names no target (default: the config's first).
        symmetry: object name -> yaw symmetry order folded by POE (missing names: 1).
    """

    reads_observation = True

    def __init__(
        self,
        estimator: AprilTagPoseEstimator,
        ee: tuple[str, int] | Callable[[Any, dict], np.ndarray] = ("proprio", 7),
        image: Callable[[Any, dict], np.ndarray] | None = None,
        default: str | None = None,
        symmetry: dict[str, int] | None = None,
    ) -> None:
        self.estimator = estimator
        self.ee = ee
        self.image = image or (lambda obs, info: obs[TAG_IMAGE_KEY])
        self.default = default or estimator.config.objects[0]
        self.symmetry = dict(symmetry or {})
        self._frame_key: int | None = None
        self._poses: dict[str, TagPose] = {}
        self.detections = 0  # frames detected so far (one per distinct observation)
        self.lost = 0  # requests whose target tag was not seen

    @classmethod
    def for_robot_env(cls, estimator: AprilTagPoseEstimator, **kwargs) -> AprilTagPoseProvider:
        """Reads a :class:`~evovla_sb3.deploy.env.RobotEnv`'s ``info``: the raw TCP pose
        ``ee_pose`` and the ``tag_image`` (the policy's ``proprio`` is normalized by then)."""
        return cls(
            estimator,
            ee=lambda obs, info: info["ee_pose"],
            image=lambda obs, info: info[TAG_IMAGE_KEY],
            **kwargs,
        )

    def yaw_symmetry(self, target: str | None) -> int:
        return self.symmetry.get(target or self.default, 1)

    def poses(self, obs: Any, info: dict) -> dict[str, TagPose]:
        """Every object pose seen in this observation's tag frame (detected once per frame)."""
        frame = np.ascontiguousarray(self.image(obs, info))
        key = zlib.crc32(frame)  # by content: VecEnv buffers are reused in place
        if key != self._frame_key:
            self._poses = self.estimator.detect(frame)
            self._frame_key = key
            self.detections += 1
        return self._poses

    def __call__(self, obs: Any, info: dict, target: str | None) -> tuple[Pose, Pose] | None:
        name = target or self.default
        if name not in self.estimator.config.objects:
            raise MissingPoseError(
                f"no tag is configured for object {name!r}; the tag config covers "
                f"{self.estimator.config.objects}: add a [[tags]] entry for it"
            )
        seen = self.poses(obs, info).get(name)
        if seen is None:
            self.lost += 1
            return None
        if callable(self.ee):
            ee = np.asarray(self.ee(obs, info), dtype=np.float64)
        else:
            key, start = self.ee
            ee = np.asarray(obs[key][start : start + 7], dtype=np.float64)
        return (ee[:3], ee[3:7]), (seen.position, seen.quaternion)
