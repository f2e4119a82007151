"""Jujube-Cup: drop the jujube into the cup, then carry the cup by its handle onto the plate.

19 ground-truth stages, cap 400 steps. A jujube (an ellipsoid, 42 x 24 x 21 mm, long axis along
x) and a 90 mm cup with a handle start on the table; each one's xy is shifted uniformly by up to
+-(0.05, 0.025) m (the DISCOVERSE randomization). The plate (141 mm across) is a static disc.

The cup is built from primitives: a bottom disc and a ring of ``N_WALL`` wall boxes (hollow, inner
radius 36 mm), with the handle a vertical tab sticking out towards the robot (-x), 18 mm thick
along y, so that the top-down gripper at yaw 0 pinches it across its thickness.

Expert (19 states) and stages, one to one:

* 0-8, ``jujube/*``: the pick-and-place primitive, placing the jujube 10 mm above the rim over
  the cup centre. It drops in on release, so ``release`` and ``rise`` judge the drop instead of
  a resting place: let go over the cup's opening, then inside it with the gripper above the rim
  and 3 cm clear of jujube and cup (which the drop alone cannot bring about);
* 9-18, ``cup/*``: the primitive on the handle (grasp point in the cup's frame; lift, carry and
  lower at half speed, carry and lower servoing the cup, which tilts a few degrees in the pinch)
  with the plate as the place, plus ``cup/open`` between ``release`` and ``rise``: the fingers
  open fully (> 5 cm, the success opening) before the gripper rises 15 cm.

Success: cup upright (own z within 10 deg of world z), its centre within 20 mm of the plate
centre in xy, the jujube inside it; the base class adds an open gripper 3 cm clear of both.
``cup/open`` and ``cup/rise`` hold whenever success does, so they latch no later than success.
"""

from __future__ import annotations

import numpy as np

from evovla_sb3.envs.arm import FINGER_STROKE
from evovla_sb3.envs.base import DiscoverseEnv
from evovla_sb3.envs.expert import ExpertState, grip_reached, grip_toward
from evovla_sb3.envs.ground_truth import Stage
from evovla_sb3.envs.physics import Physics
from evovla_sb3.envs.pick_place import PickPlace
from evovla_sb3.envs.scene import SceneSpec

JUJUBE_HALF = (0.021, 0.012, 0.0105)  # m, ellipsoid semi-axes (x long, y across the fingers)
JUJUBE_MASS = 0.015  # kg
CUP_RADIUS = 0.04  # m, outer radius of the wall
CUP_WALL = 0.004  # m, wall thickness
CUP_INNER = CUP_RADIUS - CUP_WALL  # m, inner radius (0.036)
CUP_HEIGHT = 0.09  # m, bottom face to rim
CUP_BOTTOM = 0.008  # m, thickness of the bottom disc
N_WALL = 16  # wall boxes in the ring
HANDLE_R = (0.038, 0.074)  # m, radial extent of the handle tab (towards -x)
HANDLE_Z = (0.035, 0.088)  # m, height of the tab above the cup bottom
#: m, tab thickness along y: the pinch width. The grip force grows with it, but it must stay under
#: 0.02 m so that PickPlace's release (opening w + 0.03) stays below the 0.05 m of ``cup/open``.
HANDLE_THICK = 0.018
#: the tab's contact: grippy and stiff, so the off-centre load creeps less in the pinch
HANDLE_CONTACT = 'friction="2.0 0.02 0.002" solimp="0.99 0.999 0.001"'
CUP_MASS = {"bottom": 0.03, "wall": 0.002, "handle": 0.01}  # kg each (0.072 kg in all)
CUP_SPEED = 0.5  # fraction of full speed while the cup hangs from its handle (less swing)
PLATE_RADIUS, PLATE_THICK = 0.0705, 0.006  # m
PLATE_XY = (0.33, 0.14)  # m, plate centre (static)
NOMINAL_XY = {"jujube": (0.30, -0.16), "cup": (0.35, 0.0)}  # m, centres before randomization
SHIFT = np.array([0.05, 0.025])  # m, uniform xy randomization half-range
GRASP_HANDLE = (-0.058, 0.0, 0.06)  # m, TCP from the cup origin (bottom centre), cup frame
JUJUBE_GRASP_DZ = 0.004  # m, TCP above the jujube centre (keeps the pads off the table)
DROP_CLEARANCE = 0.01  # m, jujube bottom above the rim at release
CLEARANCE = 0.03  # m, gripper clearance of the rise stages (= the success clearance)
FULL_OPEN = 2 * FINGER_STROKE  # m, pad opening the cup/open state ramps to (0.08)
WIDE_OPEN = 0.075  # m, opening that completes cup/open: late in its ramp, above success's 0.05
OPEN_RATE = 0.0045  # m per step the fingers open in cup/open (48 -> 80 mm in ~7 steps)
XY_TOL = 0.02  # m, cup-to-plate success tolerance
COLOURS = {"jujube": "0.55 0.12 0.08 1", "cup": "0.92 0.92 0.88 1", "plate": "0.55 0.70 0.85 1"}


class _HandlePick(PickPlace):
    """PickPlace for an object held off-centre: the grasp offset turns with the object (the handle
    yaws with the cup), and lift, carry and lower go at ``CUP_SPEED`` (the pinch lets it tilt a
    few degrees while it hangs from its handle; PickPlace servos the object through its current
    in-hand offset)."""

    def grasp_point(self, phys: Physics) -> np.ndarray:
        return phys.pos(self.obj) + phys.mat(self.obj) @ np.asarray(self.grasp_offset)

    def expert_states(self, prefix: str | None = None) -> list[ExpertState]:
        # carry and lower already servo the object through its current in-hand offset
        states = super().expert_states(prefix)
        for state in states[4:7]:  # lift, carry, lower: gently
            state.speed = CUP_SPEED
        return states


def jujube_in_cup(ph: Physics) -> bool:
    """Jujube centre inside the cup: within the inner radius, between the bottom and the rim."""
    local = ph.mat("cup").T @ (ph.pos("jujube") - ph.pos("cup"))
    return bool(np.hypot(local[0], local[1]) < CUP_INNER and 0.0 < local[2] < CUP_HEIGHT)


class JujubeCupEnv(DiscoverseEnv):
    """Jujube into the cup, cup onto the plate (``EvoVLA/JujubeCup-v0``); see the base class."""

    task_name = "jujube_cup"
    instruction = "Put the jujube into the cup, then place the cup on the plate."
    max_episode_steps = 400
    object_names = ("jujube", "cup")

    def scene(self) -> SceneSpec:
        jx, jy = NOMINAL_XY["jujube"]
        cx, cy = NOMINAL_XY["cup"]
        rgba = COLOURS["cup"]
        r_mid, half_h = CUP_RADIUS - CUP_WALL / 2, (CUP_HEIGHT - CUP_BOTTOM / 2) / 2
        tangential = CUP_RADIUS * np.tan(np.pi / N_WALL)  # half-width closing the ring outside
        walls = "".join(
            f'<geom class="object" type="box" size="{CUP_WALL / 2} {tangential:.5f} {half_h}" '
            f'pos="{r_mid * np.cos(a):.5f} {r_mid * np.sin(a):.5f} {CUP_BOTTOM / 2 + half_h}" '
            f'euler="0 0 {a:.5f}" mass="{CUP_MASS["wall"]}" rgba="{rgba}"/>'
            for a in 2 * np.pi * np.arange(N_WALL) / N_WALL
        )
        (r0, r1), (z0, z1) = HANDLE_R, HANDLE_Z
        handle = (
            f'<geom name="cup_handle" class="object" type="box" {HANDLE_CONTACT} '
            f'size="{(r1 - r0) / 2} {HANDLE_THICK / 2} {(z1 - z0) / 2}" '
            f'pos="{-(r0 + r1) / 2} 0 {(z0 + z1) / 2}" mass="{CUP_MASS["handle"]}" rgba="{rgba}"/>'
        )
        ex, ey, ez = JUJUBE_HALF
        px, py = PLATE_XY
        objects = f"""
    <body name="plate" pos="{px} {py} 0">
      <geom class="fixture" type="cylinder" size="{PLATE_RADIUS} {PLATE_THICK / 2}"
            pos="0 0 {PLATE_THICK / 2}" rgba="{COLOURS["plate"]}"/>
    </body>
    <body name="jujube" pos="{jx} {jy} {ez}"><freejoint/>
      <geom class="object" type="ellipsoid" size="{ex} {ey} {ez}" mass="{JUJUBE_MASS}"
            rgba="{COLOURS["jujube"]}"/>
    </body>
    <body name="cup" pos="{cx} {cy} 0"><freejoint/>
      <geom class="object" type="cylinder" size="{CUP_RADIUS} {CUP_BOTTOM / 2}"
            pos="0 0 {CUP_BOTTOM / 2}" mass="{CUP_MASS["bottom"]}" rgba="{rgba}"/>
      {walls}
      {handle}
    </body>"""
        return SceneSpec(objects=objects)

    def randomize(self, rng: np.random.Generator) -> None:
        for name, z in (("jujube", JUJUBE_HALF[2]), ("cup", 0.0)):
            x, y = np.add(NOMINAL_XY[name], rng.uniform(-1.0, 1.0, 2) * SHIFT)
            self.physics.set_free_pose(name, (x, y, z))

    # -- the two moves -----------------------------------------------------------------------
    def _jujube_move(self) -> PickPlace:
        def above_rim(ph: Physics) -> np.ndarray:
            return ph.pos("cup") + (0.0, 0.0, CUP_HEIGHT + DROP_CLEARANCE + JUJUBE_HALF[2])

        return PickPlace(
            "jujube",
            2 * JUJUBE_HALF[1],
            above_rim,
            grasp_offset=(0.0, 0.0, JUJUBE_GRASP_DZ),
            lift_height=0.10,
            achieved_fn=jujube_in_cup,
        )

    def _cup_move(self) -> PickPlace:
        def on_plate(ph: Physics) -> np.ndarray:
            return np.array([*PLATE_XY, PLATE_THICK])

        # a 15 cm rise keeps the final state >= 6 steps long before the 3 cm clearance is reached
        return _HandlePick(
            "cup",
            HANDLE_THICK,
            on_plate,
            grasp_offset=GRASP_HANDLE,
            rise_height=0.15,
            place_tol=XY_TOL,
            final=True,
        )

    def expert_moves(self) -> list[PickPlace]:
        return [self._jujube_move(), self._cup_move()]

    def ground_truth_stages(self) -> list[Stage]:
        jujube, cup = self._jujube_move(), self._cup_move()
        w = jujube.width

        def dropped(ph: Physics) -> bool:  # let go over the cup's opening
            left, right = ph.pads_touching("jujube")
            local = ph.mat("cup").T @ (ph.pos("jujube") - ph.pos("cup"))
            over = np.hypot(local[0], local[1]) < CUP_INNER
            return bool(over and not (left or right) and ph.opening > w + 0.025)

        release_z = CUP_HEIGHT + DROP_CLEARANCE + JUJUBE_HALF[2] + JUJUBE_GRASP_DZ  # TCP, cup frame

        def risen(ph: Physics) -> bool:  # jujube in the cup, gripper well above the rim and clear
            above = ph.tcp[2] > ph.pos("cup")[2] + release_z + 0.8 * jujube.rise_height
            return (
                jujube_in_cup(ph) and bool(above) and ph.gripper_clear(self.object_names, CLEARANCE)
            )

        def opened(ph: Physics) -> bool:  # cup on the plate, fingers off it and wide open
            left, right = ph.pads_touching("cup")
            return cup._placed(ph) and not (left or right) and ph.opening > WIDE_OPEN

        j, c = jujube.stages(), cup.stages()
        return [
            *j[:7],
            Stage("jujube/release", dropped),
            Stage("jujube/rise", risen),
            *c[:8],
            Stage("cup/open", opened),
            c[8],
        ]

    def expert_plan(self) -> list[ExpertState]:
        cup = self._cup_move().expert_states()

        def remember(ph, mem):
            mem["cup/open"] = ph.tcp.copy()

        open_wide = ExpertState(
            "cup/open",
            lambda ph, mem: (mem["cup/open"], 0.0),
            grip_toward(FULL_OPEN, rate=OPEN_RATE),
            done_when="hold",
            extra_done=grip_reached(FULL_OPEN),
            on_enter=remember,
            move="cup",
        )
        return [*self._jujube_move().expert_states(), *cup[:8], open_wide, cup[8]]

    def task_success(self) -> bool:
        ph = self.physics
        offset = ph.pos("cup")[:2] - np.asarray(PLATE_XY)
        return np.hypot(*offset) < XY_TOL and ph.body_z_axis_up("cup") and jujube_in_cup(ph)
