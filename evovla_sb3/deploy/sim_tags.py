"""AprilTags in the simulator: tag textures on our tasks' objects and a tag camera of its own.

:class:`TagScene` edits a task's model before it compiles (``make_env(task,
scene_edits=[scene])``): every box-shaped object gets a thin visual plate on its top face
textured with a ``tag36h11`` tag (:func:`~evovla_sb3.deploy.tags.tag_image`, drawn with
``cv2.aruco``), and a fixed ``tag_camera`` looks down at the table from ``distance`` metres at
``elevation`` degrees, rendered at its own resolution (>= 640x480: a 2-3 cm tag in the
policy's 64-128 px images is a few pixels wide). :meth:`TagScene.config` writes the
:class:`~evovla_sb3.deploy.tags.TagConfig` a real deployment would calibrate: intrinsics from
the camera's field of view, extrinsics from its pose (the world frame is the robot's base
frame), tag-to-object offsets from the plate placement. Tests compare the poses recovered from
rendered images with the simulator's true poses.

>>> scene = TagScene(distance=0.6)
>>> scene.width, scene.height
(640, 480)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import gymnasium as gym
import mujoco
import numpy as np

from evovla_sb3.deploy.tags import (
    PRINTED_BITS,
    CameraModel,
    TagConfig,
    TagConfigError,
    TagSpec,
    matrix_to_quat,
    tag_image,
)

__all__ = ["TAG_CAMERA", "TagCameraObservation", "TagScene"]

TAG_CAMERA = "tag_camera"
OCCLUDER = "tag_occluder"  # a mocap panel that can block the tag camera (SimRobot.occlude_tags)
OCCLUDER_PARKED = (0.0, 0.0, -2.0)  # m, under the floor: out of every camera's view
OCCLUDER_GAP = 0.05  # m, panel in front of the tag camera when it occludes
PLATE_HALF_THICKNESS = 0.0002  # m; the plate is visual only (no contacts)
# MuJoCo lays a 2D texture on a box's +z face with the image's columns running along -x and its
# rows along +y (found from detections; tests/test_deploy_tags.py checks the recovered
# orientation): in the object frame the tag's x (right as printed) is -x, its y (down as
# printed) +y, its z (into the tag) -z.
TAG_IN_OBJECT = np.diag([-1.0, 1.0, -1.0])


@dataclass
class TagScene:
    """Tag plates and a tag camera added to a task's model.

    Args:
        distance: tag camera to ``look_at`` distance, m, > 0.
        elevation: camera elevation above the table plane, degrees in (0, 90].
        azimuth: direction the camera looks *from*, degrees about z (0: from +x, beyond the
            objects, facing the robot).
        look_at: the point the camera looks at (world = base frame), m.
        width, height: tag camera resolution, px (>= 640x480 recommended).
        fovy: vertical field of view, degrees.
        fill: tag edge (printed, with its white border) as a fraction of the box's top edge.
        pixels_per_bit: texture resolution of the tag images.
    """

    distance: float = 0.6
    elevation: float = 70.0
    azimuth: float = 0.0
    look_at: tuple[float, float, float] = (0.33, 0.0, 0.0)
    width: int = 640
    height: int = 480
    fovy: float = 45.0
    fill: float = 0.95
    pixels_per_bit: int = 16

    # -- geometry ----------------------------------------------------------------------------
    def camera_frame(self) -> tuple[np.ndarray, np.ndarray]:
        """Camera centre and MuJoCo camera axes (columns: right, up, backward), world frame."""
        el, az = math.radians(self.elevation), math.radians(self.azimuth)
        target = np.asarray(self.look_at, dtype=np.float64)
        back = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        centre = target + self.distance * back
        up_hint = np.array([0.0, 0.0, 1.0]) if el < math.radians(89.9) else np.array([-1.0, 0, 0])
        right = np.cross(up_hint, back)
        right /= np.linalg.norm(right)
        up = np.cross(back, right)
        return centre, np.column_stack([right, up, back])

    def camera_model(self) -> CameraModel:
        """The tag camera as a calibrated pinhole (OpenCV axes: x right, y down, z forward)."""
        centre, axes = self.camera_frame()
        opencv = axes @ np.diag([1.0, -1.0, -1.0])
        return CameraModel.from_fovy(
            self.width, self.height, self.fovy, centre, matrix_to_quat(opencv)
        )

    # -- the model edit ----------------------------------------------------------------------
    def __call__(self, spec: mujoco.MjSpec) -> None:
        """Add the tag textures, plates and camera to ``spec`` (a ``scene_edits`` entry)."""
        self._tags = []
        for tag_id, (body, half) in enumerate(_box_objects(spec)):
            image = tag_image(tag_id, self.pixels_per_bit)
            png = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_GRAY2RGB))[1].tobytes()
            name = f"tag36h11_{tag_id}"
            spec.assets[f"{name}.png"] = png
            spec.add_texture(name=name, type=mujoco.mjtTexture.mjTEXTURE_2D, file=f"{name}.png")
            material = spec.add_material(name=name, specular=0.0, shininess=0.0)
            material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = name
            edge = 2 * min(half[0], half[1]) * self.fill  # printed edge, m
            body.add_geom(
                name=f"{name}_plate",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[edge / 2, edge / 2, PLATE_HALF_THICKNESS],
                pos=[0.0, 0.0, half[2] + PLATE_HALF_THICKNESS],
                material=name,
                contype=0,
                conaffinity=0,
                mass=0.0,
                group=1,
            )
            self._tags.append(
                TagSpec(
                    tag_id,
                    body.name,
                    edge * (PRINTED_BITS - 2) / PRINTED_BITS,  # the black square's edge
                    (0.0, 0.0, float(half[2] + 2 * PLATE_HALF_THICKNESS)),
                    tuple(matrix_to_quat(TAG_IN_OBJECT)),
                )
            )
        if not self._tags:
            raise TagConfigError(
                "TagScene found no free-jointed box objects to put tags on; it supports box-shaped "
                "objects (Stack's cubes, Block Bridge's blocks)"
            )
        centre, axes = self.camera_frame()
        spec.worldbody.add_camera(
            name=TAG_CAMERA, pos=centre, quat=matrix_to_quat(axes), fovy=self.fovy
        )
        panel = spec.worldbody.add_body(
            name=OCCLUDER, mocap=True, pos=OCCLUDER_PARKED, quat=matrix_to_quat(axes)
        )
        panel.add_geom(
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.1, 0.1, 0.002],
            rgba=[0.3, 0.3, 0.3, 1.0],
            contype=0,
            conaffinity=0,
            group=1,
        )
        glob = spec.visual.global_
        glob.offwidth, glob.offheight = (
            max(glob.offwidth, self.width),
            max(glob.offheight, self.height),
        )

    def place_occluder(self, model: mujoco.MjModel, data: mujoco.MjData, on: bool) -> None:
        """Move the occluding panel in front of the tag camera (``on``) or park it."""
        centre, axes = self.camera_frame()
        mocap = model.body_mocapid[model.body(OCCLUDER).id]
        data.mocap_pos[mocap] = centre - OCCLUDER_GAP * axes[:, 2] if on else OCCLUDER_PARKED

    def config(self) -> TagConfig:
        """The :class:`TagConfig` of the last model this scene edited."""
        tags = getattr(self, "_tags", None)
        if not tags:
            raise TagConfigError("TagScene.config() needs a model built with this scene first")
        return TagConfig(self.camera_model(), tuple(tags))


def _box_objects(spec: mujoco.MjSpec):
    """``(body, half_sizes)`` of free-jointed bodies whose first geom is a box, in order."""
    for body in spec.worldbody.bodies:
        if not any(j.type == mujoco.mjtJoint.mjJNT_FREE for j in body.joints):
            continue
        geoms = list(body.geoms)
        if geoms and geoms[0].type == mujoco.mjtGeom.mjGEOM_BOX:
            yield body, np.asarray(geoms[0].size, dtype=np.float64)


class TagCameraObservation(gym.ObservationWrapper):
    """Adds the tag camera's frame to a tagged env's observation as ``tag_image``.

    Args:
        env: an env of our tasks built with ``scene_edits=[scene]``.
        scene: the :class:`TagScene` it was built with (the camera's resolution).
    """

    def __init__(self, env: gym.Env, scene: TagScene) -> None:
        super().__init__(env)
        self.scene = scene
        space = gym.spaces.Box(0, 255, (scene.height, scene.width, 3), np.uint8)
        self.observation_space = gym.spaces.Dict(
            {**env.observation_space.spaces, "tag_image": space}
        )

    def observation(self, observation: dict) -> dict:
        frame = self.env.unwrapped.render_camera(TAG_CAMERA, (self.scene.height, self.scene.width))
        return {**observation, "tag_image": frame}
