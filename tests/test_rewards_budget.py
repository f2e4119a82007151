"""Exploration budget: r_cur + r_prog pay at most a budget per stage of an episode."""

from __future__ import annotations

import numpy as np
import pytest

from evovla_sb3.errors import InvalidConfigError
from evovla_sb3.rewards.budget import ExplorationBudget
from evovla_sb3.rewards.shaping import ShapingConfig, combine


def test_the_excess_over_the_stage_budget_is_taken_back_until_the_stage_advances():
    budget = ExplorationBudget(2, budget=0.25)
    explore = np.array([0.1, 0.1])
    no = np.zeros(2, bool)
    paid = [explore + budget.step(explore, no) for _ in range(4)]
    np.testing.assert_allclose(np.array(paid)[:, 0], [0.1, 0.1, 0.05, 0.0])
    # env 1 advances on this step: the step is still charged to the old stage, the next one
    # opens a new budget; env 0 stays capped
    step = budget.step(explore, np.array([False, True]))
    np.testing.assert_allclose(explore + step, [0.0, 0.0])
    np.testing.assert_allclose(explore + budget.step(explore, no), [0.0, 0.1])
    budget.reset(np.array([True, False]))  # a new episode of env 0
    np.testing.assert_allclose(explore + budget.step(explore, no), [0.1, 0.1])


def test_the_budget_only_takes_back_and_negative_exploration_is_left_alone():
    budget = ExplorationBudget(1, budget=0.0)
    assert budget.step([0.3], [False])[0] == pytest.approx(-0.3)  # 0: exploration pays nothing
    assert budget.step([-0.2], [False])[0] == 0.0
    # the term enters the intrinsic reward like the others
    _, intrinsic = combine(0.0, 0.1, 0.3, 0.0, rho=0.6, r_budget=-0.3)
    assert float(intrinsic) == pytest.approx(0.1)


@pytest.mark.parametrize("bad", [-1.0, float("inf"), "0.5", True])
def test_bad_budgets_are_refused(bad):
    with pytest.raises(InvalidConfigError, match="exploration_budget"):
        ShapingConfig(exploration_budget=bad)


def test_the_budget_round_trips_through_the_config():
    cfg = ShapingConfig(exploration_budget=0.1)
    assert ShapingConfig.from_dict(cfg.to_dict()).exploration_budget == 0.1
    assert ShapingConfig().exploration_budget == 0.5  # ours; None is the paper's uncapped reward
    assert ShapingConfig(exploration_budget=None).exploration_budget is None
