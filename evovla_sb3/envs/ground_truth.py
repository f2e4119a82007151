"""Ground-truth stages: ordered completion predicates on physics state, for evaluation only.

A task declares its stages as a list of :class:`Stage` aligned with its scripted expert's states.
Consecutive stages whose names share the part before ``/`` form a *primitive* (``cube_b/*``: the
nine stages of one pick-and-place). :class:`StageTracker` judges outcomes, not the expert's path:

* a stage completes the first step its predicate holds while its primitive is open, and stays
  complete; completing it marks every earlier stage of the same primitive complete (grasped
  implies approached, whatever path the hand took);
* a primitive opens once the previous primitive's last stage is complete (primitives stay in
  task order);
* success marks every stage complete.

So ``stage_complete`` is always a prefix, and ``stage_gt`` is its last index. The env reports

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


def primitive_spans(stages: list[Stage]) -> list[tuple[int, int]]:
    """``(first, last)`` stage indices of each primitive: runs of one name prefix (``a/...``)."""
    spans: list[tuple[int, int]] = []
    for k, stage in enumerate(stages):
        group = stage.name.split("/", 1)[0]
        if spans and stages[spans[-1][0]].name.split("/", 1)[0] == group:
            spans[-1] = (spans[-1][0], k)
        else:
            spans.append((k, k))
    return spans


class StageTracker:
    """Latches a task's stages by the closure rules of the module docstring.

    Each step it checks the open primitive's pending stages (at most one primitive's worth of
    predicates), latest first, so a later stage that holds completes the primitive's prefix.
    """

    def __init__(self, stages: list[Stage]):
        self.stages = stages
        self.complete = np.zeros(len(stages), dtype=bool)
        self.furthest = -1
        self._end_of = np.zeros(len(stages), dtype=int)  # last index of each stage's primitive
        for first, last in primitive_spans(stages):
            self._end_of[first : last + 1] = last

    def reset(self) -> None:
        self.complete[:] = False
        self.furthest = -1

    def update(self, physics: Physics, success: bool = False) -> int:
        """Complete what the physics shows achieved (``success``: everything); return
        ``furthest``."""
        n = len(self.stages)
        if success:
            self.complete[:] = True
            self.furthest = n - 1
            return self.furthest
        while self.furthest + 1 < n:
            first = self.furthest + 1
            last = int(self._end_of[first])
            hit = next(
                (k for k in range(last, first - 1, -1) if self.stages[k].predicate(physics)), None
            )
            if hit is None:
                break
            self.complete[first : hit + 1] = True
            self.furthest = hit
            if hit < last:  # the primitive is not finished: the next one stays closed
                break
        return self.furthest
