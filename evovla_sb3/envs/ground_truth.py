"""Ground-truth stages: ordered completion predicates on physics state, for evaluation only.

A task declares its stages as a list of :class:`Stage` aligned with its scripted expert's states.
:class:`StageTracker` latches them in order: stage ``k`` completes the first step its predicate
holds after stage ``k - 1`` has completed, and stays complete. The env reports

* ``info["stage_gt"]``: index of the furthest stage completed in order (-1 before any);
* ``info["stage_complete"]``: bool array of length K (latched).

These keys are evaluation-only (DESIGN.md section 10): data collection moves them to the
``eval_only/`` part of a dataset, and nothing that trains may read them. ``EVAL_ONLY_INFO_KEYS``
names them so that every consumer strips the same set.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from evovla_sb3.envs.physics import Physics

EVAL_ONLY_INFO_KEYS = ("stage_gt", "stage_complete")


@dataclass(frozen=True)
class Stage:
    """One ground-truth stage.

    Args:
        name: short identifier, e.g. ``"cube_b/lift"``.
        predicate: returns True once the stage's physical condition holds.
        work: False for the micro-adjustment stages that do no task work (Block Bridge has 5).
    """

    name: str
    predicate: Callable[[Physics], bool]
    work: bool = True


class StageTracker:
    """Latches a task's stages in order, checking only the next pending one each step."""

    def __init__(self, stages: list[Stage]):
        self.stages = stages
        self.complete = np.zeros(len(stages), dtype=bool)
        self.furthest = -1

    def reset(self) -> None:
        self.complete[:] = False
        self.furthest = -1

    def update(self, physics: Physics) -> int:
        """Advance over every pending stage whose predicate holds now; return ``furthest``."""
        k = self.furthest + 1
        while k < len(self.stages) and self.stages[k].predicate(physics):
            self.complete[k] = True
            self.furthest = k
            k += 1
        return self.furthest
