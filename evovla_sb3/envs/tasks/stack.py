"""Stack: put cube B on cube A, then cube C on cube B (18 ground-truth stages, cap 400 steps).

``StackReversed`` (``stack_reversed``) is the unseen variant of ``evovla deploy``'s fine-tuning
protocol: the same scene, the tower built the other way (B on C, then A on B).

Three 29 mm cubes start on a row across the table; each slides along the line (0.08, 0.06) m by
``u ~ U[-1, 1]`` (the DISCOVERSE randomization), rejecting cubes closer than 30 mm. The expert runs
the nine-state pick-and-place primitive twice (9 states per moved cube). Success: cube A upright
on the table, B and C upright within 20 mm of A in xy at one and two cube heights above it, the
gripper open and at least 3 cm clear of every cube.
"""

from __future__ import annotations

import numpy as np

from evovla_sb3.envs.base import DiscoverseEnv
from evovla_sb3.envs.pick_place import PickPlace
from evovla_sb3.envs.scene import SceneSpec

CUBE = 0.029  # m, edge length
CUBE_MASS = 0.05  # kg
NOMINAL_XY = {"cube_a": (0.33, -0.12), "cube_b": (0.33, 0.0), "cube_c": (0.33, 0.12)}  # m
SHIFT = np.array([0.08, 0.06])  # m, randomization direction scaled by u in [-1, 1]
MIN_SEPARATION = 0.03  # m
XY_TOL, Z_TOL = 0.02, 0.006  # m, success tolerances
COLOURS = {"cube_a": "0.80 0.15 0.15 1", "cube_b": "0.15 0.65 0.25 1", "cube_c": "0.15 0.30 0.80 1"}


class StackEnv(DiscoverseEnv):
    """Stack three cubes (``EvoVLA/Stack-v0``); see :class:`DiscoverseEnv` for the arguments."""

    task_name = "stack"
    instruction = "Stack the cubes: put the green cube on the red cube, then the blue cube on top."
    max_episode_steps = 400
    object_names = ("cube_a", "cube_b", "cube_c")
    #: the tower from the bottom up: the base stays, the others go on top in this order
    tower = ("cube_a", "cube_b", "cube_c")

    def scene(self) -> SceneSpec:
        h = CUBE / 2
        bodies = "\n".join(
            f'<body name="{n}" pos="{x} {y} {h}"><freejoint/>'
            f'<geom class="object" type="box" size="{h} {h} {h}" mass="{CUBE_MASS}" '
            f'rgba="{COLOURS[n]}"/></body>'
            for n, (x, y) in NOMINAL_XY.items()
        )
        return SceneSpec(objects=bodies)

    def randomize(self, rng: np.random.Generator) -> None:
        while True:
            xy = {n: np.add(p, rng.uniform(-1.0, 1.0) * SHIFT) for n, p in NOMINAL_XY.items()}
            pts = list(xy.values())
            gaps = [np.linalg.norm(p - q) for i, p in enumerate(pts) for q in pts[i + 1 :]]
            if min(gaps) >= MIN_SEPARATION:
                break
        for n, p in xy.items():
            self.physics.set_free_pose(n, (p[0], p[1], CUBE / 2))

    def _moves(self) -> list[PickPlace]:
        def on(base):
            return lambda ph: ph.pos(base) + (0.0, 0.0, CUBE)

        base, middle, top = self.tower
        return [
            PickPlace(middle, CUBE, on(base)),
            PickPlace(top, CUBE, on(middle), final=True),
        ]

    def expert_moves(self):
        return self._moves()

    def ground_truth_stages(self):
        return [stage for move in self._moves() for stage in move.stages()]

    def expert_plan(self):
        return [state for move in self._moves() for state in move.expert_states()]

    def task_success(self) -> bool:
        ph = self.physics
        base, middle, top = self.tower
        a = ph.pos(base)
        if abs(a[2] - CUBE / 2) > Z_TOL:
            return False
        for level, name in ((2, top), (1, middle)):  # the top cube fails first, cheaply
            p = ph.pos(name)
            if abs(p[2] - a[2] - level * CUBE) > Z_TOL or np.hypot(*(p[:2] - a[:2])) > XY_TOL:
                return False
        return all(ph.upright(n) for n in self.object_names)


class StackReversedEnv(StackEnv):
    """Stack in the other order (``EvoVLA/StackReversed-v0``): green on blue, then red on top."""

    task_name = "stack_reversed"
    instruction = "Stack the cubes: put the green cube on the blue cube, then the red cube on top."
    tower = ("cube_c", "cube_b", "cube_a")
