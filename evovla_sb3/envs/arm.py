"""AIRBOT-Play-like 6-DoF arm with a parallel two-finger gripper, authored in MJCF from primitives.

The numbers follow the AIRBOT Play datasheet as DESIGN.md section 3 records them: shoulder height
0.1172 m, upper arm 0.270 m, forearm 0.290 m, wrist-to-TCP 0.236 m, reach ~0.65 m, and the joint
limits below. Every visual is a capsule, cylinder or box so that a 2-core CPU renders the scene at
hundreds of frames per second. Only the palm and the fingers collide: the links are visual-only,
which keeps `mj_step` cheap and is safe because the scripted workspace keeps the links clear of
the table.

Kinematics at the zero configuration: the arm points straight up. Negative ``joint2`` tilts the
upper arm towards +x (forward), positive ``joint3`` bends the elbow forward, positive ``joint5``
pitches the wrist forward, ``joint4`` and ``joint6`` roll about the link axis. The gripper closes
along the flange's y axis; the TCP site sits between the finger pads.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Joint names, in the order of the action/proprio vectors.
ARM_JOINTS = ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6")
FINGER_JOINTS = ("finger_left", "finger_right")

#: Joint limits (rad), AIRBOT Play.
JOINT_LIMITS = np.array(
    [
        [-3.151, 2.089],
        [-2.963, 0.181],
        [-0.094, 3.161],
        [-3.012, 3.012],
        [-1.859, 1.859],
        [-3.017, 3.017],
    ]
)

SHOULDER_HEIGHT = 0.1172  # m, base plate to joint2 axis
UPPER_ARM = 0.270  # m, joint2 to joint3
FOREARM = 0.290  # m, joint3 to joint5 (joint4 rolls along it)
WRIST_TO_TCP = 0.236  # m, joint5 axis to the point between the finger pads
FINGER_STROKE = 0.04  # m per finger; full opening 0.08 m
#: Fixed forward pitch (rad) of the flange relative to joint5's zero, so that the +-1.859 rad
#: wrist range covers top-down grasps from the table up to 0.25 m (a straight wrist cannot).
WRIST_PITCH_OFFSET = 0.6

#: Home joint configuration (rad): TCP at (0.30, 0, 0.20) m, pointing down (``GRIPPER_DOWN``).
HOME_QPOS = np.array([0.0, -0.0526, 1.3478, 0.0, 1.1412, 0.0])
#: TCP orientation for top-down grasps: flange z along -world z, fingers closing along world y.
GRIPPER_DOWN = np.diag([-1.0, 1.0, -1.0])
#: Reachable top-down workspace (m): x 0.25-0.40 up to z 0.25; keep objects inside it.

#: Position-servo gains (N m / rad and N m s / rad) per joint; gravity is compensated per body.
#: Stiff enough that a joint reaches ~97% of a commanded step within one 50 ms control period,
#: so an action's TCP delta is what the arm actually moves (measured in tests/test_controller.py).
_KP = (2000.0, 2000.0, 2000.0, 600.0, 600.0, 300.0)
_KV = (30.0, 30.0, 25.0, 6.0, 6.0, 3.0)
FINGER_KP = 600.0  # N/m: grip force ~ FINGER_KP * finger opening error (about 9 N on a 29 mm cube)
FINGER_KV = 10.0  # N s/m, the finger servos' velocity damping


@dataclass(frozen=True)
class ArmParts:
    """MJCF snippets that a scene splices into its worldbody, actuator and sensor sections."""

    body: str
    actuators: str
    defaults: str


def _link_capsule(name: str, length: float, radius: float, rgba: str) -> str:
    return (
        f'<geom name="{name}" class="visual" type="capsule" fromto="0 0 0 0 0 {length}" '
        f'size="{radius}" rgba="{rgba}"/>'
    )


def arm_parts(base_pos: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> ArmParts:
    """Return the arm's MJCF pieces with its base plate centred at ``base_pos`` (m, world frame)."""
    bx, by, bz = base_pos
    lo, hi = JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1]
    grey, dark, light = "0.55 0.57 0.60 1", "0.20 0.21 0.23 1", "0.85 0.86 0.88 1"
    finger_len = 0.05  # m, pad length along the approach axis
    tcp_z = WRIST_TO_TCP
    finger_z = tcp_z - finger_len / 2 + 0.01  # pads end 1 cm beyond the TCP
    body = f"""
    <body name="arm_base" pos="{bx} {by} {bz}">
      <geom class="visual" type="cylinder" size="0.06 0.03" pos="0 0 0.03" rgba="{dark}"/>
      <body name="link1" pos="0 0 0.06" gravcomp="1">
        <inertial pos="0 0 0.03" mass="0.8" diaginertia="0.002 0.002 0.001"/>
        <joint name="joint1" class="arm" axis="0 0 1" range="{lo[0]} {hi[0]}"/>
        <geom class="visual" type="cylinder" size="0.045 0.03" pos="0 0 0.03" rgba="{grey}"/>
        <body name="link2" pos="0 0 {SHOULDER_HEIGHT - 0.06}" gravcomp="1">
          <inertial pos="0 0 0.135" mass="1.0" diaginertia="0.008 0.008 0.001"/>
          <joint name="joint2" class="arm" axis="0 -1 0" range="{lo[1]} {hi[1]}"/>
          {_link_capsule("upper_arm", UPPER_ARM, 0.035, light)}
          <body name="link3" pos="0 0 {UPPER_ARM}" gravcomp="1">
            <inertial pos="0 0 0.1" mass="0.6" diaginertia="0.004 0.004 0.0005"/>
            <joint name="joint3" class="arm" axis="0 1 0" range="{lo[2]} {hi[2]}"/>
            {_link_capsule("forearm", 0.12, 0.03, light)}
            <body name="link4" pos="0 0 0.12" gravcomp="1">
              <inertial pos="0 0 0.08" mass="0.4" diaginertia="0.002 0.002 0.0003"/>
              <joint name="joint4" class="arm" axis="0 0 1" range="{lo[3]} {hi[3]}"/>
              {_link_capsule("forearm_roll", FOREARM - 0.12, 0.027, grey)}
              <body name="link5" pos="0 0 {FOREARM - 0.12}" gravcomp="1">
                <inertial pos="0 0 0.04" mass="0.3" diaginertia="0.0008 0.0008 0.0002"/>
                <joint name="joint5" class="arm" axis="0 1 0" range="{lo[4]} {hi[4]}"/>
                <geom class="visual" type="cylinder" size="0.03 0.03" euler="1.5708 0 0"
                      rgba="{dark}"/>
                <body name="link6" pos="0 0 0" euler="0 {WRIST_PITCH_OFFSET} 0" gravcomp="1">
                  <inertial pos="0 0 0.06" mass="0.4" diaginertia="0.0008 0.0008 0.0004"/>
                  <joint name="joint6" class="arm" axis="0 0 1" range="{lo[5]} {hi[5]}"/>
                  <geom class="visual" type="cylinder" size="0.028 0.05" pos="0 0 0.05"
                        rgba="{grey}"/>
                  <geom name="palm" class="grip" type="box" size="0.015 0.046 0.01"
                        pos="0 0 {finger_z - finger_len / 2 - 0.012}" rgba="{dark}"/>
                  <camera name="wrist" pos="0.065 0 0.10" mode="fixed" fovy="72"
                          xyaxes="0 -1 0 -0.866 0 -0.5"/>
                  <site name="tcp" pos="0 0 {tcp_z}" size="0.004" rgba="1 0 0 0"/>
                  <body name="finger_left" pos="0 0 {finger_z}" gravcomp="1">
                    <inertial pos="0 0.006 0" mass="0.03" diaginertia="1e-5 1e-5 1e-5"/>
                    <joint name="finger_left" class="finger" axis="0 1 0"/>
                    <geom name="pad_left" class="grip" type="box" size="0.01 0.005 {finger_len / 2}"
                          pos="0 0.005 0" rgba="{dark}"/>
                  </body>
                  <body name="finger_right" pos="0 0 {finger_z}" gravcomp="1">
                    <inertial pos="0 -0.006 0" mass="0.03" diaginertia="1e-5 1e-5 1e-5"/>
                    <joint name="finger_right" class="finger" axis="0 -1 0"/>
                    <geom name="pad_right" class="grip" type="box"
                          size="0.01 0.005 {finger_len / 2}" pos="0 -0.005 0" rgba="{dark}"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>"""
    actuators = "\n".join(
        f'<position name="act_{j}" joint="{j}" kp="{kp}" kv="{kv}" ctrlrange="{lo[i]} {hi[i]}"/>'
        for i, (j, kp, kv) in enumerate(zip(ARM_JOINTS, _KP, _KV, strict=True))
    )
    actuators += "\n" + "\n".join(
        f'<position name="act_{j}" joint="{j}" kp="{FINGER_KP}" kv="{FINGER_KV}" '
        f'ctrlrange="0 {FINGER_STROKE}" forcerange="-20 20"/>'
        for j in FINGER_JOINTS
    )
    defaults = f"""
    <default class="arm">
      <joint damping="2" armature="0.05" limited="true"/>
    </default>
    <default class="finger">
      <joint type="slide" range="0 {FINGER_STROKE}" damping="5" armature="0.01" limited="true"/>
    </default>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="1" density="0"/>
    </default>
    <default class="grip">
      <geom contype="2" conaffinity="1" condim="4" friction="1.5 0.02 0.002" group="2"
            solref="0.01 1" solimp="0.95 0.99 0.001" density="0"/>
    </default>"""
    return ArmParts(body=body, actuators=actuators, defaults=defaults)
