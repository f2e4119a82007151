"""Gripper-to-object relative pose ``z = psi(T_ee^-1 T_obj)`` for POE, batched over envs.

Conventions (section 10 of the design): positions in metres, quaternions wxyz (MuJoCo). The
end-effector pose is the TCP site of ``obs["proprio"]`` (``[7:10]`` position, ``[10:14]``
quaternion); an object pose is one 7-number block of ``obs["state"]``.

Frames. The paper's ``T_ee^-1 T_obj`` has rotation ``R_ee^T R_obj``; for our top-down gripper
(``GRIPPER_DOWN`` = diag(-1, 1, -1), i.e. pi about y: TCP z along -world z) and an upright object
that rotation is a half turn, exactly where the axis-angle map flips and a tiny wobble reads as a
jump of 2 pi in the 6-D vector (fake novelty). We therefore re-reference the *object* frame by the
same fixed half turn, ``T_c = (GRIPPER_DOWN, 0)``, i.e. we use the object's "grasp frame" (its z
pointing down into the object, the way the gripper approaches it):

    z = psi(T_ee^-1 T_obj T_c)

``T_c`` has no translation, so the translation part is the paper's one unchanged: the object's
position in the TCP frame (TCP z = approach direction, so an object 5 cm below a downward
gripper is at ``(0, 0, +0.05)``). The rotation part is the identity at the nominal top-down grasp
of an upright object at the gripper's yaw. Its axis-angle vector is expressed in the TCP frame;
since TCP z points down, an object turned counter-clockwise (seen from above) by ``d`` relative to
the gripper reads ``(0, 0, -d)``.

Symmetry folding. A cube looks the same every 90 deg about its own vertical (z) axis, a bar every
180 deg. With ``fold_yaw_symmetry = N`` the relative rotation is split into swing and twist about
the object's z axis and the twist is replaced by its equivalent in ``[-pi/N, pi/N)`` (right
multiplication by a multiple of ``2 pi / N`` about the object's z: a symmetry of the object, so
the folded pose is physically the same). ``N = 1`` disables folding. Only the object's own z
axis is folded (not the full 24-element cube group), so a cube lying on its side keeps its tilt.
"""

from __future__ import annotations

import numpy as np

from evovla_sb3.errors import EvoVLAError

#: TCP orientation of the nominal top-down grasp (same as ``evovla_sb3.envs.arm.GRIPPER_DOWN``).
GRIPPER_DOWN = np.diag([-1.0, 1.0, -1.0])
#: ``GRIPPER_DOWN`` as a wxyz quaternion: a half turn about y.
_Q_GRASP = np.array([0.0, 0.0, 1.0, 0.0])
_MIN_NORM = 1e-9


class InvalidPoseError(EvoVLAError, ValueError):
    """A pose array of the wrong shape, or one holding NaN, infinite or zero-norm quaternions."""


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of wxyz quaternions, broadcast over leading axes."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate (inverse of a unit quaternion), wxyz."""
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v (..., 3)`` by unit quaternions ``q (..., 4)``."""
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Axis-angle vector (rad, angle in [0, pi]) of unit quaternions, numerically safe near 0."""
    q = np.where(q[..., :1] < 0.0, -q, q)  # w >= 0: the shorter of the two equivalent rotations
    w, v = q[..., 0], q[..., 1:]
    s = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(s, w)
    # angle / sin(angle / 2) -> 2 / w as s -> 0 (w ~ 1 there)
    factor = np.where(s > 1e-12, angle / np.maximum(s, 1e-12), 2.0 / np.maximum(w, 1e-12))
    return v * factor[..., None]


def fold_yaw(q: np.ndarray, n_fold: int) -> np.ndarray:
    """Replace the twist of ``q`` about its local z axis by its equivalent in [-pi/N, pi/N)."""
    if n_fold == 1:
        return q
    q = np.where(q[..., :1] < 0.0, -q, q)
    twist = 2.0 * np.arctan2(q[..., 3], q[..., 0])  # in [-pi, pi] since w >= 0
    # no defined twist when w = z = 0 (a pure half-turn swing): leave those untouched
    twist = np.where(np.hypot(q[..., 0], q[..., 3]) < _MIN_NORM, 0.0, twist)
    period = 2.0 * np.pi / n_fold
    folded = np.mod(twist + period / 2.0, period) - period / 2.0
    half = (folded - twist) / 2.0  # a multiple of period / 2
    zeros = np.zeros_like(half)
    return quat_mul(q, np.stack([np.cos(half), zeros, zeros, np.sin(half)], axis=-1))


def _check(name: str, x, width: int, n: int | None) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != width or (n is not None and a.shape[0] != n):
        rows = "n_envs" if n is None else str(n)
        raise InvalidPoseError(
            f"{name} has shape {a.shape}; expected ({rows}, {width}) (one row per env, all "
            f"inputs with the same number of rows): pass a batched array, e.g. x[None] for one env"
        )
    if not np.all(np.isfinite(a)):
        raise InvalidPoseError(f"{name} holds NaN or infinite values; every entry must be finite")
    return a


def relative_pose(
    ee_pos,
    ee_quat,
    obj_pos,
    obj_quat,
    fold_yaw_symmetry: int = 4,
) -> np.ndarray:
    """Relative pose ``z (n, 6)`` of each object in its env's gripper frame (see module doc).

    Args:
        ee_pos: ``(n, 3)`` TCP positions (m), world frame.
        ee_quat: ``(n, 4)`` TCP orientations, wxyz (need not be normalized).
        obj_pos: ``(n, 3)`` object positions (m).
        obj_quat: ``(n, 4)`` object orientations, wxyz.
        fold_yaw_symmetry: order N of the object's symmetry about its own z axis (4 for a cube,
            2 for a bar, 1 for none); the relative twist is folded into [-180/N, 180/N) deg.

    Returns:
        ``(n, 6)`` float64: ``[:, :3]`` the object's position in the TCP frame (m), ``[:, 3:]``
        the axis-angle vector (rad, norm <= pi) of the relative rotation, identity at the
        nominal top-down grasp.

    Raises:
        InvalidPoseError: wrong shapes, non-finite values, a zero quaternion, or
            ``fold_yaw_symmetry`` not an int >= 1.
    """
    if isinstance(fold_yaw_symmetry, bool) or not isinstance(fold_yaw_symmetry, int | np.integer):
        raise InvalidPoseError(
            f"fold_yaw_symmetry={fold_yaw_symmetry!r} must be an int >= 1 (4 cube, 2 bar, 1 none)"
        )
    if fold_yaw_symmetry < 1:
        raise InvalidPoseError(
            f"fold_yaw_symmetry={fold_yaw_symmetry} must be >= 1 (4 cube, 2 bar, 1 no folding)"
        )
    p_ee = _check("ee_pos", ee_pos, 3, None)
    n = p_ee.shape[0]
    q_ee = _check("ee_quat", ee_quat, 4, n)
    p_obj = _check("obj_pos", obj_pos, 3, n)
    q_obj = _check("obj_quat", obj_quat, 4, n)
    for name, q in (("ee_quat", q_ee), ("obj_quat", q_obj)):
        norm = np.linalg.norm(q, axis=1)
        if np.any(norm < _MIN_NORM):
            raise InvalidPoseError(f"{name} has a zero-norm row; quaternions must be wxyz, |q| > 0")
    q_ee = q_ee / np.linalg.norm(q_ee, axis=1, keepdims=True)
    q_obj = q_obj / np.linalg.norm(q_obj, axis=1, keepdims=True)

    inv_ee = quat_conj(q_ee)
    trans = quat_rotate(inv_ee, p_obj - p_ee)
    q_rel = quat_mul(quat_mul(inv_ee, q_obj), _Q_GRASP)
    q_rel = fold_yaw(q_rel, int(fold_yaw_symmetry))
    return np.concatenate([trans, quat_to_rotvec(q_rel)], axis=1)
