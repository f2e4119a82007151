"""Path-robust ground truth: closure within a primitive, primitives in order, success is all."""

from __future__ import annotations

import numpy as np
import pytest

from evovla_sb3.envs.expert import ScriptedExpert
from evovla_sb3.envs.ground_truth import Stage, StageTracker, primitive_spans


def _stages(names, holding):
    """Stages whose predicates read the set ``holding`` (names that hold now)."""
    return [Stage(n, lambda ph, n=n: n in holding) for n in names]


NAMES = ["a/approach", "a/grasp", "a/place", "b/approach", "b/grasp", "b/place"]


def test_primitive_spans_are_runs_of_one_prefix():
    assert primitive_spans(_stages(NAMES, set())) == [(0, 2), (3, 5)]
    names = ["bridge/survey", "x/1", "x/2", "bridge/inspect"]
    assert primitive_spans(_stages(names, set())) == [(0, 0), (1, 2), (3, 3)]


def test_a_later_stage_completes_its_primitive_prefix():
    holding: set[str] = set()
    tracker = StageTracker(_stages(NAMES, holding))
    holding.add("a/grasp")  # grasped by a path that never met the approach waypoint
    assert tracker.update(None) == 1
    np.testing.assert_array_equal(tracker.complete, [1, 1, 0, 0, 0, 0])


def test_the_next_primitive_opens_only_after_the_last_stage_of_this_one():
    holding = {"b/grasp"}
    tracker = StageTracker(_stages(NAMES, holding))
    assert tracker.update(None) == -1  # b's stages wait for a's last stage
    holding.add("a/place")
    assert tracker.update(None) == 4  # a complete (closure), then b up to its grasp
    np.testing.assert_array_equal(tracker.complete, [1, 1, 1, 1, 1, 0])
    holding.clear()
    assert tracker.update(None) == 4  # latched


def test_success_completes_every_stage():
    tracker = StageTracker(_stages(NAMES, set()))
    assert tracker.update(None, success=True) == len(NAMES) - 1
    assert tracker.complete.all()


@pytest.mark.parametrize("task", ["stack", "jujube_cup"])
def test_another_path_to_the_goal_completes_every_stage(make, task):
    """The expert with every approach waypoint removed from its plan still succeeds, and the
    ground truth credits all stages (the first version reported stage_gt -1 here)."""
    env = make(task, obs_mode="state")
    env.reset(seed=4)
    expert = ScriptedExpert(env)
    expert.plan = [s for s in expert.plan if not s.name.endswith("/approach")]
    infos = []
    for _ in range(env.spec.max_episode_steps):
        _, _, terminated, truncated, info = env.step(expert.act())
        infos.append(info)
        if terminated or truncated:
            break
    assert info["is_success"], f"{task}: the expert without approaches failed"
    assert info["stage_gt"] == env.unwrapped.num_stages - 1 and info["stage_complete"].all()
    furthest = [i["stage_gt"] for i in infos]
    assert furthest == sorted(furthest)
    for i in infos:  # always a prefix
        np.testing.assert_array_equal(
            i["stage_complete"],
            np.arange(len(i["stage_complete"])) <= i["stage_gt"],
        )
