"""Block Bridge: set two bars beside the arch, then stack three cubes on each (79 stages, cap 1000).

A static arch (two pillars and a lintel, 42 mm tall) stands at ``ARCH_XY``. Two bars
(30 x 60 x 30 mm) start lying with their long axis along x in the far row; each is grasped across
its 30 mm width at yaw 0, turned 90 deg about z while carried, and set down with its long axis
along y on either side of the arch (``BAR_TARGETS``), extending it into a bridge. Six 25 mm cubes
start in the near and far rows; three are stacked on each bar, grasped at yaw 90 deg (the wrist
stays turned after the second bar). Every object's xy is shifted uniformly by up to ``SHIFT`` and
its yaw by up to ``YAW_SHIFT``; the nominal layout keeps the open pads (1 cm thick, opening
width + 30 mm) and the palm clear of every neighbour under any shift (>= 5 mm measured).

Expert (79 states) and stages, one to one:

* ``bridge/survey`` (work): TCP above the arch, fingers open;
* ``bar_a/*``, ``bar_b/*``: the nine-state pick-and-place primitive (``approach`` ... ``rise``);
* ``bridge/inspect`` (work): TCP back above the arch with both bars in place, fingers open;
* ``cube_a1/*`` ... ``cube_b3/*``: the primitive six times, each cube onto the one below;
* ``<obj>/recentre`` (5 micro-adjustments, ``work=False``), between ``approach`` and ``descend``
  for every object picked from the far row, where the stretched arm arrives a few mm off: the
  TCP drops 15 mm and recentres to within 2 mm in xy.

That is 2 + 8 x 9 + 5 = 79 states, 74 of which do work. Success: both bars within 15 mm of their
targets in xy (6 mm in z), upright and aligned with y (10 deg); the cubes upright, within 15 mm
of their bar's centre in xy and 6 mm of their stacking height. The last two stages
(``cube_b3/release``, ``cube_b3/rise``) also hold whenever success does, and ``rise`` uses the
success clearance, so the last stage latches no later than the success step.
"""

from __future__ import annotations

import numpy as np

from evovla_sb3.envs.base import DiscoverseEnv
from evovla_sb3.envs.expert import OPEN, ExpertState, opening_command
from evovla_sb3.envs.ground_truth import Stage
from evovla_sb3.envs.physics import Physics
from evovla_sb3.envs.pick_place import PickPlace
from evovla_sb3.envs.scene import SceneSpec

BAR_HALF = (0.015, 0.03, 0.015)  # m, bar half-extents in its own frame (long axis = local y)
BAR_MASS = 0.05  # kg
CUBE = 0.025  # m, cube edge length
CUBE_MASS = 0.03  # kg
ARCH_XY = (0.33, 0.0)  # m, arch centre (static)
PILLAR_HALF = (0.015, 0.01, 0.015)  # m, half-extents of each pillar
PILLAR_Y = 0.03  # m, pillar centres at +-PILLAR_Y from the arch centre
LINTEL_HALF = (0.015, 0.04, 0.006)  # m, half-extents of the lintel on the pillars
#: m, bar centres once placed: either side of the arch, 20 mm beyond its ends
BAR_TARGETS = {"bar_a": (0.33, 0.09), "bar_b": (0.33, -0.09)}
#: m, nominal start xy; bars in the far row (x 0.40), cubes in the near (0.26) and far rows
NOMINAL_XY = {
    "bar_a": (0.40, 0.09),
    "bar_b": (0.40, -0.09),
    "cube_a1": (0.26, 0.045),
    "cube_a2": (0.26, 0.135),
    "cube_a3": (0.40, 0.165),
    "cube_b1": (0.26, -0.045),
    "cube_b2": (0.40, -0.165),
    "cube_b3": (0.40, -0.02),
}
STACKS = {"bar_a": ("cube_a1", "cube_a2", "cube_a3"), "bar_b": ("cube_b1", "cube_b2", "cube_b3")}
SHIFT = np.array([0.01, 0.005])  # m, uniform xy randomization half-range
YAW_SHIFT = 0.05  # rad, uniform yaw randomization half-range
APPROACH = 0.07  # m, pre-grasp height above the grasp point
FINAL_RISE_SPEED = 0.2  # of full speed: the last state still lasts >= 6 steps before success
LAST_CUBE = STACKS["bar_b"][-1]
RECENTRE_DROP = 0.032  # m, how far the recentring micro-adjustment lowers the TCP
CUBE_GRASP_DZ = 0.004  # m, TCP above a cube's centre at grasp (keeps the pads off the cube below)
SURVEY = np.array([0.33, 0.0, 0.12])  # m, TCP above the arch for survey/inspect
XY_TOL, Z_TOL, ALIGN_DEG = 0.015, 0.006, 10.0  # m, m, deg: success tolerances
COLOURS = {"bar": "0.20 0.62 0.30 1", "cube": "0.55 0.30 0.70 1", "arch": "0.62 0.60 0.56 1"}


def _hover(ph: Physics, point: np.ndarray, tol: float = 0.015) -> bool:
    """TCP within ``tol`` of ``point`` with the fingers open wide."""
    return bool(np.linalg.norm(ph.tcp - point) < tol and ph.opening > 0.06)


class BlockBridgeEnv(DiscoverseEnv):
    """Two bars beside an arch, three cubes on each (``EvoVLA/BlockBridge-v0``); see
    :class:`DiscoverseEnv` for the arguments."""

    task_name = "block_bridge"
    instruction = (
        "Build the block bridge: place the two bars beside the arch, then stack three cubes on "
        "each bar."
    )
    #: the expert takes ~760 steps (its moves end at rest), ~880 with random pacing
    max_episode_steps = 1000
    object_names = ("bar_a", "bar_b", *STACKS["bar_a"], *STACKS["bar_b"])

    def scene(self) -> SceneSpec:
        ax, ay = ARCH_XY
        (px, py, pz), (lx, ly, lz) = PILLAR_HALF, LINTEL_HALF
        pillars = "".join(
            f'<geom class="fixture" type="box" size="{px} {py} {pz}" pos="0 {s * PILLAR_Y} {pz}" '
            f'rgba="{COLOURS["arch"]}"/>'
            for s in (-1, 1)
        )
        arch = (
            f'<body name="arch" pos="{ax} {ay} 0">{pillars}'
            f'<geom class="fixture" type="box" size="{lx} {ly} {lz}" pos="0 0 {2 * pz + lz}" '
            f'rgba="{COLOURS["arch"]}"/></body>'
        )
        bodies = [arch]
        for name, (x, y) in NOMINAL_XY.items():
            kind = "bar" if name in STACKS else "cube"
            half = BAR_HALF if kind == "bar" else (CUBE / 2,) * 3
            mass = BAR_MASS if kind == "bar" else CUBE_MASS
            bodies.append(
                f'<body name="{name}" pos="{x} {y} {half[2]}"><freejoint/>'
                f'<geom class="object" type="box" size="{half[0]} {half[1]} {half[2]}" '
                f'mass="{mass}" rgba="{COLOURS[kind]}"/></body>'
            )
        return SceneSpec(objects="\n".join(bodies))

    def randomize(self, rng: np.random.Generator) -> None:
        for name, xy in NOMINAL_XY.items():
            bar = name in STACKS
            x, y = np.add(xy, rng.uniform(-1.0, 1.0, 2) * SHIFT)
            # bars lie with their long axis (local y) along world x: a 90 deg turn about z
            yaw = rng.uniform(-YAW_SHIFT, YAW_SHIFT) + (np.pi / 2 if bar else 0.0)
            quat = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
            self.physics.set_free_pose(name, (x, y, BAR_HALF[2] if bar else CUBE / 2), quat)

    # -- the plan: moves, extra states and their stages ----------------------------------------
    def _moves(self) -> list[PickPlace]:
        def fixed(xy, z):
            point = np.array([*xy, z])
            return lambda ph: point

        def on(base, dz):
            return lambda ph: ph.pos(base) + (0.0, 0.0, dz)

        moves = [
            PickPlace(
                bar,
                2 * BAR_HALF[0],
                fixed(BAR_TARGETS[bar], BAR_HALF[2]),
                place_yaw=np.pi / 2,
                approach_height=APPROACH,
            )
            for bar in STACKS
        ]
        for bar, cubes in STACKS.items():
            below, dz = bar, BAR_HALF[2] + CUBE / 2
            for cube in cubes:
                last = cube == LAST_CUBE
                moves.append(
                    PickPlace(
                        cube,
                        CUBE,
                        on(below, dz),
                        grasp_offset=(0.0, 0.0, CUBE_GRASP_DZ),
                        grasp_yaw=np.pi / 2,
                        approach_height=APPROACH,
                        rise_speed=FINAL_RISE_SPEED if last else 0.3,
                        final=last,
                    )
                )
                below, dz = cube, CUBE
        return moves

    def _recentre(self, move: PickPlace) -> tuple[ExpertState, Stage]:
        """The micro-adjustment: drop ``RECENTRE_DROP`` and centre over the grasp point in xy."""
        height = move.approach_height - RECENTRE_DROP
        pre_open = opening_command(move.width + 0.03)

        def target(ph: Physics, mem: dict):
            return move.grasp_point(ph) + (0.0, 0.0, height), move.grasp_yaw

        def done(ph: Physics) -> bool:
            d = ph.tcp - move.grasp_point(ph)
            centred = np.hypot(d[0], d[1]) < 0.003 and abs(d[2] - height) < 0.005
            return bool(centred and ph.opening > move.width + 0.015)

        name = f"{move.obj}/recentre"
        state = ExpertState(
            name,
            target,
            lambda ph, steps: pre_open,
            tol=0.002,
            move=move.obj,
            fallback=f"{move.obj}/approach",
            valid=lambda ph, mem: bool(np.hypot(*(ph.tcp - move.grasp_point(ph))[:2]) < 0.03),
        )
        return state, Stage(name, done, work=False)

    def _hover_at_arch(self, name: str, yaw: float, bars_placed: bool) -> tuple[ExpertState, Stage]:
        def done(ph: Physics) -> bool:
            return _hover(ph, SURVEY) and (not bars_placed or all(self._bar_ok(b) for b in STACKS))

        state = ExpertState(name, lambda ph, mem: (SURVEY, yaw), lambda ph, steps: OPEN, tol=0.006)
        return state, Stage(name, done)

    def _script(self) -> list[tuple[ExpertState, Stage]]:
        """Expert states paired with their stages, in order."""
        script = [self._hover_at_arch("bridge/survey", 0.0, bars_placed=False)]
        for i, move in enumerate(self._moves()):
            if i == 2:
                script.append(self._hover_at_arch("bridge/inspect", np.pi / 2, bars_placed=True))
            pairs = list(zip(move.expert_states(), move.stages(), strict=True))
            if NOMINAL_XY[move.obj][0] > ARCH_XY[0]:  # far row: recentre before descending
                pairs.insert(1, self._recentre(move))
            script.extend(pairs)
        # the last two stages also hold whenever success does, so they latch by the success step
        for i in (-2, -1):
            state, stage = script[i]
            either = lambda ph, pred=stage.predicate: pred(ph) or self._success()  # noqa: E731
            script[i] = (state, Stage(stage.name, either))
        return script

    def expert_moves(self) -> list[PickPlace]:
        return self._moves()

    def ground_truth_stages(self) -> list[Stage]:
        return [stage for _, stage in self._script()]

    def expert_plan(self) -> list[ExpertState]:
        return [state for state, _ in self._script()]

    # -- success ---------------------------------------------------------------------------------
    def _bar_ok(self, bar: str) -> bool:
        ph = self.physics
        d = ph.pos(bar) - np.array([*BAR_TARGETS[bar], BAR_HALF[2]])
        aligned = abs(ph.mat(bar)[1, 1]) > np.cos(np.deg2rad(ALIGN_DEG))  # long axis along y
        return bool(np.hypot(d[0], d[1]) < XY_TOL and abs(d[2]) < Z_TOL and aligned)

    def task_success(self) -> bool:
        ph = self.physics
        for bar, cubes in STACKS.items():
            if not self._bar_ok(bar):
                return False
            base = ph.pos(bar)
            for level, cube in enumerate(cubes):
                d = ph.pos(cube) - base
                height = BAR_HALF[2] + CUBE / 2 + level * CUBE
                if abs(d[2] - height) > Z_TOL or np.hypot(d[0], d[1]) > XY_TOL:
                    return False
        return all(ph.upright(n) for n in self.object_names)  # last: the costliest check
