"""End-effector delta controller: 7-D action in [-1, 1] -> joint-position targets via DLS IK.

Action layout (all in the world frame, applied at the TCP site):

======  =====================================  ==============================
index   meaning                                 scale at |a| = 1
======  =====================================  ==============================
0-2     TCP translation delta (x, y, z)         ``MAX_TRANSLATION`` = 0.02 m
3-5     TCP rotation delta (axis-angle)         ``MAX_ROTATION`` = 0.1 rad
6       gripper: -1 closed, +1 fully open        finger target 0 .. 0.04 m
======  =====================================  ==============================

The controller keeps a TCP goal pose. Each control step (20 Hz) it moves the goal by the action,
``p* <- p* + dp`` and ``R* <- exp(dw) R*``, and solves for joint targets with a damped-least-squares
Newton step ``dq = J^T (J J^T + lambda^2 I)^-1 e`` on a scratch copy of the kinematics, warm-started
from the previous joint target. Integrating the goal (rather than adding the delta to the lagging
measured pose) means a zero action holds the pose exactly and deltas do not drift. When the arm
cannot follow (blocked by contact, at a joint limit) and the goal runs more than 3 cm / 0.3 rad
ahead, the goal is re-anchored to the measured pose, so nothing winds up. Joint targets move at
most ``MAX_JOINT_STEP`` from the measured angles and stay within the joint limits. Gravity is
compensated per body in the model and the servos are stiff, so the TCP moves by the commanded
delta within one control period (see ``tests/test_controller.py``).
"""

from __future__ import annotations

import mujoco
import numpy as np

from evovla_sb3.envs.arm import ARM_JOINTS, FINGER_JOINTS, FINGER_STROKE, JOINT_LIMITS

MAX_TRANSLATION = 0.02  # m per control step at |a| = 1 (0.4 m/s at 20 Hz)
MAX_ROTATION = 0.1  # rad per control step at |a| = 1 (2 rad/s at 20 Hz)
MAX_JOINT_STEP = 0.25  # rad per control step, any joint
DAMPING = 0.03  # DLS damping lambda (m-equivalent); keeps dq bounded near singularities
IK_ITERATIONS = 1  # Newton iterations per control step, warm-started from the last solution
GOAL_REANCHOR_POS = 0.03  # m: a goal this far from the measured TCP (blocked arm) is re-anchored
GOAL_REANCHOR_ROT = 0.3  # rad: likewise for orientation
_COS_REANCHOR = float(np.cos(GOAL_REANCHOR_ROT))
ACTION_DIM = 7


def _rotvec_to_mat(rotvec: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix of an axis-angle vector (rad)."""
    angle = float(np.linalg.norm(rotvec))
    if angle < 1e-12:
        return np.eye(3)
    quat, mat = np.zeros(4), np.zeros(9)
    mujoco.mju_axisAngle2Quat(quat, rotvec / angle, angle)
    mujoco.mju_quat2Mat(mat, quat)
    return mat.reshape(3, 3)


def _contiguous(idx: np.ndarray, what: str) -> slice:
    """``idx`` as a slice; the arm is authored first in the model so its indices are a range."""
    if not np.array_equal(idx, np.arange(idx[0], idx[0] + len(idx))):
        raise ValueError(f"{what} indices {idx.tolist()} are not contiguous")
    return slice(int(idx[0]), int(idx[0]) + len(idx))


class EEController:
    """Maps 7-D end-effector actions to actuator controls for one model/data pair.

    Args:
        model: the compiled scene (must contain the arm of :mod:`evovla_sb3.envs.arm`).
        data: its ``MjData``.
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData):
        self.model, self.data = model, data
        self.site_id = model.site("tcp").id
        joints = [model.joint(j) for j in ARM_JOINTS]
        self.qpos_idx = np.array([j.qposadr[0] for j in joints])
        self.dof_idx = np.array([j.dofadr[0] for j in joints])
        self.finger_qpos_idx = np.array([model.joint(j).qposadr[0] for j in FINGER_JOINTS])
        self.finger_dof_idx = np.array([model.joint(j).dofadr[0] for j in FINGER_JOINTS])
        self.arm_act = np.array([model.actuator(f"act_{j}").id for j in ARM_JOINTS])
        self.finger_act = np.array([model.actuator(f"act_{j}").id for j in FINGER_JOINTS])
        self._scratch = mujoco.MjData(model)  # kinematics of candidate joint targets
        self._goal_pos = np.zeros(3)
        self._goal_mat = np.eye(3)
        self._anchored = False
        self._arm = _contiguous(self.qpos_idx, "arm qpos")
        self._act = _contiguous(self.arm_act, "arm actuators")
        if not np.array_equal(self.dof_idx, self.qpos_idx):
            raise ValueError("the arm's joints must be hinges whose dofs match their qpos slots")
        self._jac = np.zeros((6, model.nv))
        self._err, self._sol = np.zeros(6), np.zeros(6)
        self._quat, self._rot = np.zeros(4), np.zeros(3)
        self._damp = DAMPING**2 * np.eye(6)

    # -- named accessors ---------------------------------------------------------------------
    @property
    def tcp_pos(self) -> np.ndarray:
        """TCP position (m, world frame)."""
        return self.data.site_xpos[self.site_id]

    @property
    def tcp_mat(self) -> np.ndarray:
        """TCP orientation as a 3x3 rotation matrix (columns: flange axes in world frame)."""
        return self.data.site_xmat[self.site_id].reshape(3, 3)

    @property
    def arm_qpos(self) -> np.ndarray:
        return self.data.qpos[self.qpos_idx]

    @property
    def finger_opening(self) -> float:
        """Distance between the finger pads (m), 0 .. 0.08."""
        return float(self.data.qpos[self.finger_qpos_idx].sum())

    # -- control -----------------------------------------------------------------------------
    def reset(self, qpos: np.ndarray, finger: float = FINGER_STROKE) -> None:
        """Place the arm at ``qpos`` (rad) with the fingers at ``finger`` (m each), at rest."""
        self.data.qpos[self.qpos_idx] = qpos
        self.data.qpos[self.finger_qpos_idx] = finger
        self.data.qvel[self.dof_idx] = 0.0
        self.data.ctrl[self.arm_act] = qpos
        self.data.ctrl[self.finger_act] = finger
        self._anchored = False  # the goal pose is taken from the first measured pose

    def _goal_drifted(self, tcp_pos: np.ndarray, tcp_mat: np.ndarray) -> bool:
        """True when the arm could not follow the goal (contact, limits): re-anchor, no windup."""
        delta = self._goal_pos - tcp_pos
        if delta @ delta > GOAL_REANCHOR_POS**2:
            return True
        # trace(G T^T) = 1 + 2 cos(angle between the goal and measured orientations)
        return (self._goal_mat.ravel() @ tcp_mat - 1.0) * 0.5 < _COS_REANCHOR

    def apply(self, action: np.ndarray) -> None:
        """Write actuator targets for a validated action in [-1, 1]^7 (clipped, not checked)."""
        a = np.clip(action, -1.0, 1.0)
        m, d, s, sid, arm = self.model, self.data, self._scratch, self.site_id, self._arm
        tcp_pos, tcp_mat = d.site_xpos[sid], d.site_xmat[sid]
        if not self._anchored or self._goal_drifted(tcp_pos, tcp_mat):
            self._goal_pos[:] = tcp_pos
            self._goal_mat[:] = tcp_mat.reshape(3, 3)
            d.ctrl[self._act] = d.qpos[arm]
            self._anchored = True
        self._goal_pos += a[:3] * MAX_TRANSLATION
        if a[3:6].any():
            self._goal_mat[:] = _rotvec_to_mat(a[3:6] * MAX_ROTATION) @ self._goal_mat
        # one Newton step from the previous joint target, which already solves the previous goal
        s.qpos[:] = d.qpos
        s.qpos[arm] = d.ctrl[self._act]
        mujoco.mj_kinematics(m, s)
        mujoco.mj_comPos(m, s)
        err = self._err
        err[:3] = self._goal_pos - s.site_xpos[sid]
        mujoco.mju_mat2Quat(self._quat, (self._goal_mat @ s.site_xmat[sid].reshape(3, 3).T).ravel())
        mujoco.mju_quat2Vel(self._rot, self._quat, 1.0)
        err[3:] = self._rot
        mujoco.mj_jacSite(m, s, self._jac[:3], self._jac[3:], sid)
        jac = self._jac[:, arm]
        gram = jac @ jac.T + self._damp  # J J^T + lambda^2 I, symmetric positive definite
        mujoco.mju_cholFactor(gram, 0.0)
        mujoco.mju_cholSolve(self._sol, gram, err)
        q = s.qpos[arm] + jac.T @ self._sol
        q0 = d.qpos[arm]
        lo = np.maximum(q0 - MAX_JOINT_STEP, JOINT_LIMITS[:, 0])
        hi = np.minimum(q0 + MAX_JOINT_STEP, JOINT_LIMITS[:, 1])
        d.ctrl[self._act] = np.clip(q, lo, hi)
        d.ctrl[self.finger_act] = (a[6] + 1.0) * 0.5 * FINGER_STROKE
