"""Named physics accessors shared by tasks, stage predicates and experts.

Everything here reads ``MjData`` by name (resolved once to ids), so task files speak in terms of
"cube_a's position" or "is the left pad touching the jujube" instead of array offsets.
"""

from __future__ import annotations

import mujoco
import numpy as np

from evovla_sb3.envs.controller import EEController


class Physics:
    """Read-only views of one model/data pair, plus the arm controller.

    Args:
        model: compiled scene.
        data: its ``MjData``.
        objects: names of the free-jointed bodies the task manipulates (order of ``obs["state"]``).
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, objects: tuple[str, ...]):
        self.model, self.data = model, data
        self.arm = EEController(model, data)
        self.objects = objects
        self.body_ids = {n: model.body(n).id for n in objects}
        self.free_qpos = {n: model.jnt_qposadr[model.body(n).jntadr[0]] for n in objects}
        self.free_dof = {n: model.jnt_dofadr[model.body(n).jntadr[0]] for n in objects}
        self._state_idx = np.array(
            [adr + k for n in objects for adr in [self.free_qpos[n]] for k in range(7)], dtype=int
        )
        self.pad_geoms = (model.geom("pad_left").id, model.geom("pad_right").id)
        self.gripper_geoms = (*self.pad_geoms, model.geom("palm").id)
        # geom ids of each body (fixtures included), for contact and clearance queries
        self._body_geoms: dict[str, np.ndarray] = {}
        self._ids: dict[str, int] = {}
        self.initial_pos: dict[str, np.ndarray] = {}  # object positions at reset (set by the env)
        self._vel6 = np.zeros(6)

    # -- object state ------------------------------------------------------------------------
    def body_id(self, name: str) -> int:
        bid = self._ids.get(name)
        if bid is None:
            bid = self._ids[name] = self.model.body(name).id
        return bid

    def pos(self, name: str) -> np.ndarray:
        """World position (m) of body ``name``."""
        return self.data.xpos[self.body_id(name)]

    def mat(self, name: str) -> np.ndarray:
        """World rotation matrix (3x3) of body ``name``."""
        return self.data.xmat[self.body_id(name)].reshape(3, 3)

    def set_free_pose(self, name: str, pos, quat=(1.0, 0.0, 0.0, 0.0)) -> None:
        """Teleport free body ``name`` to ``pos`` (m) and ``quat`` (wxyz), at rest."""
        adr = self.free_qpos[name]
        self.data.qpos[adr : adr + 3] = pos
        self.data.qpos[adr + 3 : adr + 7] = quat
        dof = self.free_dof[name]
        self.data.qvel[dof : dof + 6] = 0.0

    def object_state(self, out: np.ndarray) -> np.ndarray:
        """Fill ``out`` (n_objects * 7) with each object's position and wxyz quaternion."""
        np.take(self.data.qpos, self._state_idx, out=out)
        return out

    def upright(self, name: str, tol_deg: float = 10.0) -> bool:
        """True if one of the body's axes is within ``tol_deg`` of world z (a face is down)."""
        return float(np.abs(self.mat(name)[2]).max()) > np.cos(np.deg2rad(tol_deg))

    def body_z_axis_up(self, name: str, tol_deg: float = 10.0) -> bool:
        """True if the body's own z axis is within ``tol_deg`` of world +z (cup-like upright)."""
        return float(self.mat(name)[2, 2]) > np.cos(np.deg2rad(tol_deg))

    # -- gripper -----------------------------------------------------------------------------
    @property
    def tcp(self) -> np.ndarray:
        return self.arm.tcp_pos

    @property
    def opening(self) -> float:
        return self.arm.finger_opening

    @property
    def opening_velocity(self) -> float:
        """Rate of change of the pad-to-pad opening (m/s)."""
        return float(self.data.qvel[self.arm.finger_dof_idx].sum())

    @property
    def grip_force_signed(self) -> float:
        """Summed finger actuator force (N): negative while the fingers squeeze, ~0 when free.

        It is what a real gripper's motor current reports, so it is part of ``proprio``.
        """
        return float(self.data.actuator_force[self.arm.finger_act].sum())

    def tcp_velocity(self, out: np.ndarray) -> np.ndarray:
        """Fill ``out`` (6) with the TCP's world linear (m/s) then angular (rad/s) velocity."""
        mujoco.mj_objectVelocity(
            self.model, self.data, mujoco.mjtObj.mjOBJ_SITE, self.arm.site_id, self._vel6, 0
        )
        out[:3], out[3:] = self._vel6[3:], self._vel6[:3]
        return out

    def body_geoms(self, name: str) -> np.ndarray:
        if name not in self._body_geoms:
            bid = self.model.body(name).id
            self._body_geoms[name] = np.flatnonzero(self.model.geom_bodyid == bid)
        return self._body_geoms[name]

    def pads_touching(self, name: str) -> tuple[bool, bool]:
        """Whether the left and right finger pads are in contact with body ``name``."""
        geoms = self.body_geoms(name)
        left = right = False
        for c in self.data.contact[: self.data.ncon]:
            g1, g2 = c.geom1, c.geom2
            for pad, other in ((g1, g2), (g2, g1)):
                if other in geoms:
                    if pad == self.pad_geoms[0]:
                        left = True
                    elif pad == self.pad_geoms[1]:
                        right = True
        return left, right

    def grasped(self, name: str) -> bool:
        """Both pads touch ``name``."""
        left, right = self.pads_touching(name)
        return left and right

    def any_gripper_contact(self, name: str) -> bool:
        """Any gripper geom (pads, palm) touches body ``name``."""
        geoms = self.body_geoms(name)
        for c in self.data.contact[: self.data.ncon]:
            if (c.geom1 in self.gripper_geoms and c.geom2 in geoms) or (
                c.geom2 in self.gripper_geoms and c.geom1 in geoms
            ):
                return True
        return False

    def gripper_clear(self, names, distance: float) -> bool:
        """Every gripper geom (pads, palm) at least ``distance`` (m) from every geom of ``names``.

        Asks MuJoCo with ``distmax = distance``. In MuJoCo 3.9 ``mj_geomDistance`` sometimes
        reports 0 for box pairs closer than ``distmax`` but never errs on a pair farther apart
        than it, so a yes/no question at exactly the threshold is answered correctly.
        """
        m, d = self.model, self.data
        return all(
            mujoco.mj_geomDistance(m, d, gg, int(g), distance, None) >= distance
            for name in names
            for g in self.body_geoms(name)
            for gg in self.gripper_geoms
        )
