"""Reward probes: scripted behaviours through the full shaping stack, and the ranking check."""

from __future__ import annotations

import math

import pytest

from evovla_sb3.evaluation.probes import (
    BEHAVIOURS,
    ProbeRow,
    make_behaviour,
    probe_returns,
    ranking_violations,
)


def row(name: str, single: float, dual: float | None = None) -> ProbeRow:
    return ProbeRow(name, 1, single, single if dual is None else dual, 0.0)


def test_the_ranking_check_names_every_pair_in_the_wrong_order():
    rows = [row("expert", 2.0, 0.1), row("idle", 1.0), row("random", 3.0), row("partial", 0.5)]
    wrong = ranking_violations(rows)
    assert wrong == ["expert 2.000 <= random 3.000 (return_single)",
                     "partial 0.500 <= idle 1.000 (return_single)"]  # fmt: skip
    assert len(ranking_violations(rows, "return_dual")) == 3  # the expert below all three
    assert ranking_violations([row("expert", 1.0), row("idle", 0.0)]) == []


def test_unknown_behaviours_are_refused():
    with pytest.raises(ValueError, match="choose from expert, idle"):
        make_behaviour("dance")


@pytest.mark.usefixtures("one_torch_thread")
def test_probes_run_the_behaviours_through_the_shaping_stack():
    rows = probe_returns("stack", ("expert", "idle", "partial", "grasp_drop"), episodes=1,
                         max_episode_steps=200)  # fmt: skip
    by = {r.behaviour: r for r in rows}
    assert set(by) == {"expert", "idle", "partial", "grasp_drop"} <= set(BEHAVIOURS)
    expert, idle, partial, drop = (by[k] for k in ("expert", "idle", "partial", "grasp_drop"))
    assert expert.success_rate == 1.0 and expert.length < 200
    assert idle.length == partial.length == drop.length == 200  # none of them finishes
    # the tracker follows the expert through every stage, the partial policy through the first
    # move's, the grasp-and-drop policy up to its grasp, and idling nowhere
    assert expert.advances >= 17 > partial.advances >= 5 and idle.advances == 0
    assert 2 <= drop.advances < partial.advances
    for r in rows:
        assert math.isfinite(r.return_single) and math.isfinite(r.return_dual)
        assert r.intrinsic == pytest.approx(r.terms["reward_intrinsic"])
        parts = ("reward_stage", "reward_curiosity", "reward_progress", "reward_budget")
        assert r.intrinsic == pytest.approx(sum(r.terms[k] for k in parts), abs=1e-6)


@pytest.mark.usefixtures("one_torch_thread")
def test_with_the_exploration_budget_the_expert_outranks_every_probe_after_warm_up():
    """World models warmed on an expert episode find random motion surprising at every step:
    unbudgeted, its curiosity outpays the expert's success; the budget restores the order."""
    from evovla_sb3.rewards.shaping import ShapingConfig

    behaviours = ("expert", "random", "idle", "partial", "hover")
    kwargs = dict(episodes=1, warm_episodes=1, max_episode_steps=250)
    paper = ShapingConfig(exploration_budget=None)  # the paper's uncapped curiosity
    paper = probe_returns("stack", behaviours, shaping_config=paper, **kwargs)
    assert any(v.startswith("expert") and "<= random" in v for v in ranking_violations(paper))
    capped = probe_returns("stack", behaviours, **kwargs)  # the default shaping: budget 0.5
    assert ranking_violations(capped) == [] and ranking_violations(capped, "return_dual") == []
    by = {r.behaviour: r for r in capped}
    assert by["random"].terms["reward_budget"] < -10  # most of its curiosity taken back


@pytest.mark.usefixtures("one_torch_thread")
@pytest.mark.parametrize(
    "task, steps", [("stack", 200), ("jujube_cup", 250), ("block_bridge", 500)]
)
def test_the_default_shaping_ranks_the_expert_first_on_every_task(task, steps):
    """The probe suite at CI scale (one episode each, fresh models, a short cap; the full
    scale is ``bench/reward_probes.py``): over the same steps, the expert's discounted return
    beats doing nothing, random actions and hovering, in both returns."""
    rows = probe_returns(task, ("expert", "idle", "random", "hover"), episodes=1,
                         max_episode_steps=steps)  # fmt: skip
    assert ranking_violations(rows) == [] and ranking_violations(rows, "return_dual") == []
    by = {r.behaviour: r for r in rows}
    assert by["expert"].advances > by["hover"].advances > by["idle"].advances == 0
