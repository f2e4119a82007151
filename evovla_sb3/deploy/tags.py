"""AprilTag object poses: tag images, the camera and tag layout config, and the pose estimator.

On a real robot POE's object poses come from AprilTags (paper, "Limitations"): a calibrated
camera sees tags stuck on the objects, ``pupil-apriltags`` detects them and estimates each tag's
pose in the camera frame, and fixed transforms carry it to the object in the robot's base frame::

    T_base_obj = T_base_cam  @  T_cam_tag  @  inv(T_obj_tag)

* ``T_base_cam``: the camera's extrinsics (:class:`CameraModel`), in OpenCV axes (x right,
  y down, z along the optical axis);
* ``T_cam_tag``: the detection (AprilTag's tag frame: x right and y down as the tag image is
  printed, z into the tag);
* ``T_obj_tag``: where the tag sits on its object (:class:`TagSpec` offset).

Tags are of the ``tag36h11`` family. :func:`tag_image` draws one with OpenCV's
``cv2.aruco`` AprilTag 36h11 dictionary (the same codes): the 8x8-bit black-bordered code square
inside a 1-bit white border. A tag's *size* is the edge of the black square (what
``pupil-apriltags`` expects), 8/10 of the printed image's edge.

Configs load from TOML or JSON (:meth:`TagConfig.load`); every bad value raises
:class:`TagConfigError` naming the file, the key and the fix.

>>> img = tag_image(0, pixels_per_bit=4)
>>> img.shape, int(img[0, 0]), int(img[4, 4])
((40, 40), 255, 0)
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import json
import math
import os
import weakref
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from evovla_sb3.errors import EvoVLAError
from evovla_sb3.extras import require
from evovla_sb3.fileio import atomic_write_text

__all__ = [
    "MAX_TAGS",
    "TAG_FAMILY",
    "AprilTagPoseEstimator",
    "CameraModel",
    "TagConfig",
    "TagConfigError",
    "TagPose",
    "TagSpec",
    "pose_to_matrix",
    "rotation_error_deg",
    "tag_image",
]

TAG_FAMILY = "tag36h11"
#: how many ids the tag36h11 family has (ids 0 .. 586), hence the most tags a config holds
MAX_TAGS = 587
CODE_BITS = 8  # the black-bordered code square of tag36h11 (6x6 data bits + 1-bit black border)
PRINTED_BITS = CODE_BITS + 2  # with the 1-bit white border around it


class TagConfigError(EvoVLAError, ValueError):
    """A tag / camera config that cannot be used (names the file, key and fix)."""


def tag_image(tag_id: int, pixels_per_bit: int = 16) -> np.ndarray:
    """The printable ``tag36h11`` tag ``tag_id``: ``(10 b, 10 b)`` uint8 grayscale, ``b`` =
    ``pixels_per_bit``, the code square inside a white border one bit wide."""
    import cv2

    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    if not 0 <= int(tag_id) < len(dictionary.bytesList):
        raise TagConfigError(
            f"tag_id={tag_id}: tag36h11 has ids 0..{len(dictionary.bytesList) - 1}"
        )
    code = cv2.aruco.generateImageMarker(dictionary, int(tag_id), CODE_BITS * pixels_per_bit)
    return np.pad(code, pixels_per_bit, constant_values=255)


# -- rigid transforms ---------------------------------------------------------------------------
def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrix of a unit wxyz quaternion."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(m) -> np.ndarray:
    """Unit wxyz quaternion (w >= 0) of a rotation matrix."""
    import mujoco

    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(m, dtype=np.float64).ravel())
    return q if q[0] >= 0 else -q


def rotation_error_deg(qa, qb) -> float:
    """Angle (degrees) of the rotation between two wxyz orientations."""
    r = quat_to_matrix(qa).T @ quat_to_matrix(qb)
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))))


def pose_to_matrix(position, quaternion) -> np.ndarray:
    """4x4 homogeneous transform of a position and wxyz quaternion."""
    t = np.eye(4)
    t[:3, :3] = quat_to_matrix(quaternion)
    t[:3, 3] = np.asarray(position, dtype=np.float64)
    return t


def invert(t: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    out = np.eye(4)
    out[:3, :3] = t[:3, :3].T
    out[:3, 3] = -t[:3, :3].T @ t[:3, 3]
    return out


# -- config -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CameraModel:
    """A pinhole tag camera: intrinsics (px) and its pose in the robot's base frame.

    Args:
        width, height: image size, px (the tag camera needs its own resolution: >= 640x480
            for 2-3 cm tags at half a metre).
        fx, fy: focal lengths, px, > 0.
        cx, cy: principal point, px.
        position: camera centre in the base frame, m.
        quaternion: wxyz orientation of the camera frame (OpenCV axes: x right, y down, z along
            the optical axis) in the base frame.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quaternion: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)

    @classmethod
    def from_fovy(cls, width: int, height: int, fovy_deg: float, position, quaternion):
        """Square pixels, centred principal point, vertical field of view ``fovy_deg``."""
        f = 0.5 * height / math.tan(math.radians(fovy_deg) / 2)
        return cls(width, height, f, f, width / 2, height / 2, tuple(position), tuple(quaternion))

    @property
    def params(self) -> tuple[float, float, float, float]:
        """``(fx, fy, cx, cy)`` as ``pupil-apriltags`` wants them."""
        return (self.fx, self.fy, self.cx, self.cy)

    def base_from_camera(self) -> np.ndarray:
        return pose_to_matrix(self.position, self.quaternion)


@dataclass(frozen=True)
class TagSpec:
    """One tag on one object.

    Args:
        tag_id: tag36h11 id, unique in the config.
        object: name of the object it is stuck on (the pose provider's object names).
        size: edge of the tag's black square, m, > 0.
        position: tag centre in the object's frame, m.
        quaternion: wxyz orientation of the tag frame (x right, y down as printed, z into the
            tag) in the object's frame.
    """

    tag_id: int
    object: str
    size: float
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quaternion: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)

    def object_from_tag(self) -> np.ndarray:
        return pose_to_matrix(self.position, self.quaternion)


@dataclass(frozen=True)
class TagConfig:
    """The tag family, the tag camera and the tags (what a deployment's config file holds)."""

    camera: CameraModel
    tags: tuple[TagSpec, ...]
    family: str = TAG_FAMILY
    source: str = field(default="", compare=False)  # the file it came from, for errors

    def __post_init__(self) -> None:
        where = self.source or "tag config"
        if self.family != TAG_FAMILY:
            raise TagConfigError(
                f"{where}: family={self.family!r}; only {TAG_FAMILY!r} is supported"
            )
        cam = self.camera
        if cam.width < 1 or cam.height < 1 or not (cam.fx > 0 and cam.fy > 0):
            raise TagConfigError(
                f"{where}: camera width/height/fx/fy must be positive, got {cam.width}x"
                f"{cam.height}, fx={cam.fx}, fy={cam.fy}; calibrate the camera (e.g. OpenCV "
                "calibrateCamera) and copy its intrinsics"
            )
        if not self.tags:
            raise TagConfigError(f"{where}: tags is empty; add one [[tags]] entry per tag")
        ids = [t.tag_id for t in self.tags]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise TagConfigError(f"{where}: tag ids {dup} appear twice; every tag needs its own id")
        for t in self.tags:
            if not 0 <= t.tag_id < MAX_TAGS:
                raise TagConfigError(
                    f"{where}: tag_id={t.tag_id}: {TAG_FAMILY} ids are 0 .. {MAX_TAGS - 1}"
                )
            if not t.size > 0:
                raise TagConfigError(
                    f"{where}: tags.{t.tag_id}.size={t.size}: must be the black square's edge "
                    "in metres (> 0)"
                )
            for name, q in (("camera.quaternion", cam.quaternion), ("quaternion", t.quaternion)):
                if len(q) != 4 or not np.isfinite(q).all() or np.linalg.norm(q) < 1e-9:
                    raise TagConfigError(f"{where}: {name}={q}: must be a nonzero wxyz quaternion")

    @property
    def objects(self) -> list[str]:
        return list(dict.fromkeys(t.object for t in self.tags))

    def to_dict(self) -> dict[str, Any]:
        return {
            "family": self.family,
            "camera": asdict(self.camera),
            "tags": [asdict(t) for t in self.tags],
        }

    @classmethod
    def from_dict(cls, data: dict, source: str = "") -> TagConfig:
        """Validate a parsed tag config: keys, types (:func:`~evovla_sb3.loading.typed_fields`)
        and the rules of :meth:`__post_init__`."""
        from evovla_sb3.loading import InputFileError, typed_fields

        where = source or "tag config"
        if not isinstance(data, dict):
            raise TagConfigError(f"{where}: must hold a table with [camera] and [[tags]]")
        known = {"family", "camera", "tags"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise TagConfigError(f"{where}: unknown key(s) {unknown}; valid keys: {sorted(known)}")
        if "camera" not in data or "tags" not in data:
            raise TagConfigError(f"{where}: needs a [camera] table and a [[tags]] list")
        if not isinstance(data["tags"], list) or len(data["tags"]) > MAX_TAGS:
            raise TagConfigError(
                f"{where}: tags must be a list of at most {MAX_TAGS} [[tags]] tables (one per "
                f"{TAG_FAMILY} id)"
            )
        family = data.get("family", TAG_FAMILY)
        if not isinstance(family, str):
            raise TagConfigError(f"{where}: family must be the string {TAG_FAMILY!r}")
        try:
            camera = CameraModel(**typed_fields(CameraModel, data["camera"], f"{where}: camera"))
            tags = tuple(
                TagSpec(**typed_fields(TagSpec, t, f"{where}: tags[{i}]"))
                for i, t in enumerate(data["tags"])
            )
        except InputFileError as err:
            raise TagConfigError(
                f"{err}; camera keys: width, height, fx, fy, cx, cy, position, quaternion; tag "
                "keys: tag_id, object, size, position, quaternion"
            ) from err
        return cls(camera, tags, family, source)

    @classmethod
    def load(cls, path: str | Path) -> TagConfig:
        """Read a TOML (``.toml``) or JSON file."""
        from evovla_sb3.loading import read_mapping

        data = read_mapping(path, TagConfigError, "tag config (docs/deploy.md has an example)")
        return cls.from_dict(data, str(path))

    def save(self, path: str | Path) -> Path:
        """Write as JSON."""
        return atomic_write_text(path, json.dumps(self.to_dict(), indent=2) + "\n")


# -- estimation ---------------------------------------------------------------------------------
def _free_detector(detector) -> None:
    """Free a ``pupil_apriltags.Detector`` in the apriltag library's order.

    The library wants ``apriltag_detector_destroy`` first (it reads each family's decode table
    while clearing them) and the families after. ``Detector.__del__`` (pupil-apriltags 1.0.4)
    destroys the families first, a use-after-free that segfaulted a CI run as a detector was
    collected; freeing here and clearing the pointer leaves its ``__del__`` nothing to do.
    """
    ptr = getattr(detector, "tag_detector_ptr", None)
    if ptr is None:
        return
    lib = detector.libc
    lib.apriltag_detector_destroy.restype = None
    lib.apriltag_detector_destroy(ptr)
    for family, handle in detector.tag_families.items():
        destroy = getattr(lib, f"{family}_destroy")
        destroy.restype = None
        destroy(handle)
    detector.tag_detector_ptr = None


@dataclass(frozen=True)
class TagPose:
    """An object pose recovered from one tag detection (base frame)."""

    object: str
    tag_id: int
    position: np.ndarray  # (3,) m
    quaternion: np.ndarray  # (4,) wxyz
    decision_margin: float  # AprilTag's detection confidence
    camera_distance: float  # m, tag centre to camera


class AprilTagPoseEstimator:
    """Object poses in the base frame from one tag-camera image.

    Args:
        config: the :class:`TagConfig`.
        threads: detector threads, int >= 1.
        decimate: ``quad_decimate`` of the detector (1: full resolution; 2 is faster, coarser).
        min_margin: detections below this decision margin are ignored (false positives).

    >>> est = AprilTagPoseEstimator(TagConfig(
    ...     CameraModel.from_fovy(640, 480, 45, (0, 0, 0), (1, 0, 0, 0)),
    ...     (TagSpec(0, "cube", 0.02),)))
    >>> est.detect(np.full((480, 640, 3), 255, np.uint8))
    {}
    """

    def __init__(
        self, config: TagConfig, threads: int = 1, decimate: float = 1.0, min_margin: float = 20.0
    ) -> None:
        self.config = config
        self.threads, self.decimate = int(threads), float(decimate)
        self.detector = self._make_detector()
        self.min_margin = float(min_margin)
        self._tags = {t.tag_id: t for t in config.tags}
        self._base_cam = config.camera.base_from_camera()
        self._tag_obj = {t.tag_id: invert(t.object_from_tag()) for t in config.tags}

    def _make_detector(self):
        apriltags = require("pupil_apriltags", extra="deploy", feature="AprilTag detection")
        detector = apriltags.Detector(
            families=self.config.family, nthreads=self.threads, quad_decimate=self.decimate
        )
        weakref.finalize(self, _free_detector, detector)
        return detector

    # the detector holds a C pointer: copies and pickles (wrapper specs, subprocess VecEnvs)
    # carry the settings and build their own
    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "detector"}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.detector = self._make_detector()

    def detect(self, image: np.ndarray) -> dict[str, TagPose]:
        """Poses of the objects whose tags are seen in ``image`` (``(H, W, 3)`` RGB or
        ``(H, W)`` gray uint8 of the camera's size); the most confident tag per object."""
        cam = self.config.camera
        gray = np.asarray(image)
        if gray.ndim == 3:
            gray = np.ascontiguousarray(gray[..., :3].mean(axis=2).round().astype(np.uint8))
        if gray.shape != (cam.height, cam.width):
            raise TagConfigError(
                f"tag image is {gray.shape[1]}x{gray.shape[0]} but the camera model is "
                f"{cam.width}x{cam.height}; render or resize to the calibrated size"
            )
        out: dict[str, TagPose] = {}
        for size in sorted({t.size for t in self.config.tags}):
            with _c_output_muted():
                detections = self.detector.detect(gray, True, cam.params, size)
            for det in detections:
                spec = self._tags.get(int(det.tag_id))
                if spec is None or spec.size != size or det.decision_margin < self.min_margin:
                    continue
                cam_tag = np.eye(4)
                cam_tag[:3, :3], cam_tag[:3, 3] = det.pose_R, np.ravel(det.pose_t)
                base_obj = self._base_cam @ cam_tag @ self._tag_obj[spec.tag_id]
                pose = TagPose(
                    spec.object,
                    spec.tag_id,
                    base_obj[:3, 3].copy(),
                    matrix_to_quat(base_obj[:3, :3]),
                    float(det.decision_margin),
                    float(np.linalg.norm(cam_tag[:3, 3])),
                )
                best = out.get(spec.object)
                if best is None or pose.decision_margin > best.decision_margin:
                    out[spec.object] = pose
        return out


@contextlib.contextmanager
def _c_output_muted():
    """Send the process's C-level stdout and stderr to /dev/null while the block runs.

    The AprilTag library prints "Error, more than one new minima found." for every frame with
    an ambiguous planar pose (common for small, distant tags): hundreds of lines over the
    progress bars of a deployment. C stdio buffers, so it is flushed before the fds return.
    """
    libc = _libc()
    if libc is None:
        yield
        return
    libc.fflush(None)
    saved = [os.dup(1), os.dup(2)]
    quiet = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(quiet, 1)
        os.dup2(quiet, 2)
        yield
    finally:
        libc.fflush(None)
        for fd, copy in zip((1, 2), saved, strict=True):
            os.dup2(copy, fd)
            os.close(copy)
        os.close(quiet)


@functools.cache
def _libc():
    try:
        return ctypes.CDLL(None)
    except OSError:  # no C library handle on this platform: leave stdout alone
        return None
