"""Scene composition: arena (table, light, cameras) + arm + a task's objects -> one MJCF model.

A task contributes only its objects (bodies with free joints or static fixtures) and optional
assets; the arena and the arm are shared, so the three Discoverse-L tasks differ in one short
file each. The world frame has its origin on the table top under the arm base, x pointing away
from the robot, z up.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import mujoco

from evovla_sb3.envs.arm import arm_parts

TIMESTEP = 0.002  # s, physics step
CONTROL_HZ = 20  # control steps per second
N_SUBSTEPS = round(1.0 / (CONTROL_HZ * TIMESTEP))  # physics steps per control step (25)

TABLE_HALF = (0.5, 0.6, 0.02)  # m, table half-extents; its top is the plane z = 0
TABLE_CENTRE_X = 0.25  # m
TABLE_HEIGHT = 0.75  # m, floor to table top


@dataclass
class SceneSpec:
    """What a task adds to the arena.

    Args:
        objects: MJCF ``<body>`` elements placed in the worldbody (free-jointed or fixed).
        assets: extra ``<asset>`` children (textures, materials).
        third_person: ``pos`` and ``xyaxes`` strings of the fixed third-person camera.
    """

    objects: str
    assets: str = ""
    third_person: tuple[str, str] = ("0.62 0.0 0.40", "0 1 0 -0.789 0 0.614")
    extra_defaults: str = ""
    keyframes: list[str] = field(default_factory=list)


def object_defaults() -> str:
    """Defaults for manipulated objects: they collide with the table, each other and the gripper."""
    return """
    <default class="object">
      <!-- condim 3: object-object and object-table contacts need no torsional friction; a
           contact takes the larger condim of its pair, so grasps (pads: 4) keep it -->
      <geom contype="1" conaffinity="3" condim="3" friction="1.0 0.02 0.002"
            solref="0.01 1" solimp="0.95 0.99 0.001" group="0"/>
    </default>
    <default class="fixture">
      <geom contype="1" conaffinity="3" condim="3" friction="1.0 0.005 0.0001" group="0"/>
    </default>"""


def build_xml(spec: SceneSpec, model_name: str = "discoverse_l") -> str:
    """Return the full MJCF document for the arena, the arm and ``spec``'s objects."""
    arm = arm_parts()
    tx, ty, tz = TABLE_HALF
    cam_pos, cam_axes = spec.third_person
    return f"""<mujoco model="{model_name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="elliptic" impratio="1"
          jacobian="sparse">
    <flag warmstart="enable"/>
  </option>
  <visual>
    <global offwidth="640" offheight="480"/>
    <!-- CPU rendering budget (measured, bench/env_throughput.py): no shadows, no multisampling,
         coarse tessellation of round primitives, no textures: ~1.5x the frames of the defaults -->
    <quality shadowsize="0" offsamples="0" numslices="12" numstacks="6"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
  </visual>
  <asset>
    <material name="table" rgba="0.60 0.53 0.44 1" specular="0" shininess="0"/>
    {spec.assets}
  </asset>
  <default>
    {arm.defaults}
    {object_defaults()}
    {spec.extra_defaults}
  </default>
  <worldbody>
    <light name="top" pos="0.3 0 1.5" dir="0 0 -1" diffuse="0.5 0.5 0.5" castshadow="false"/>
    <geom name="floor" type="plane" size="3 3 0.05" pos="0 0 {-TABLE_HEIGHT}" rgba="0.3 0.3 0.32 1"
          contype="0" conaffinity="0"/>
    <geom name="table" type="box" size="{tx} {ty} {tz}" pos="{TABLE_CENTRE_X} 0 {-tz}"
          material="table" contype="0" conaffinity="0"/>
    <!-- the table top collides as a plane: box-plane contacts cost a fraction of box-box ones -->
    <geom name="table_top" type="plane" size="{tx} {ty} 0.05" pos="{TABLE_CENTRE_X} 0 0"
          rgba="0 0 0 0" contype="1" conaffinity="3" condim="3" friction="1.0 0.005 0.0001"/>
    <camera name="third_person" pos="{cam_pos}" xyaxes="{cam_axes}" fovy="72"/>
    {arm.body}
    {spec.objects}
  </worldbody>
  <actuator>
    {arm.actuators}
  </actuator>
</mujoco>"""


def build_model(spec: SceneSpec, edits: Sequence[Callable[[mujoco.MjSpec], None]] = ()):
    """Compile ``spec`` into an ``MjModel``; each of ``edits`` may change the parsed
    ``MjSpec`` first (e.g. :class:`~evovla_sb3.deploy.sim_tags.TagScene` adds AprilTags)."""
    if not edits:
        return mujoco.MjModel.from_xml_string(build_xml(spec))
    mjspec = mujoco.MjSpec.from_string(build_xml(spec))
    for edit in edits:
        edit(mjspec)
    # compiled from the edited spec's XML rather than by mjspec.compile(), so the model does not
    # depend on the spec's lifetime (one CI run aborted as a test's spec-compiled model was freed)
    return mujoco.MjModel.from_xml_string(mjspec.to_xml(), assets=dict(mjspec.assets))
