"""Near-miss policies: deterministic per seed, and each really makes its mistake."""

from __future__ import annotations

import numpy as np
import pytest

from evovla_sb3.envs.perturbations import (
    HoverPolicy,
    NearMissError,
    OpenEarlyPolicy,
    WrongObjectPolicy,
)
from evovla_sb3.evaluation.runner import run_episode


def rollout(env, policy, seed, steps):
    """Run ``steps`` steps; return actions, near-miss labels and per-step physics snapshots."""
    obs, _ = env.reset(seed=seed)
    policy.reset(env, seed)
    ph = env.unwrapped.physics
    actions, labels, snaps = [], [], []
    for _ in range(steps):
        action = policy.act(obs)
        obs, _, term, trunc, _ = env.step(action)
        actions.append(action)
        labels.append(policy.near_miss)
        snaps.append(
            {
                "tcp": ph.tcp.copy(),
                "opening": ph.opening,
                "pos": {n: ph.pos(n).copy() for n in env.unwrapped.object_names},
                "grasped": {n: ph.grasped(n) for n in env.unwrapped.object_names},
                "pads": {n: any(ph.pads_touching(n)) for n in env.unwrapped.object_names},
                "state": policy.state_name,
            }
        )
        assert not trunc
    return np.array(actions), labels, snaps


@pytest.mark.parametrize("cls", [HoverPolicy, OpenEarlyPolicy, WrongObjectPolicy])
def test_deterministic_per_seed(make, cls):
    env = make("stack", obs_mode="state")
    a1, l1, _ = rollout(env, cls(), 3, 120)
    a2, l2, _ = rollout(env, cls(), 3, 120)
    np.testing.assert_array_equal(a1, a2)
    assert l1 == l2
    # another seed draws another move or other parameters: the actions differ
    a3, _, _ = rollout(env, cls(), 4, 120)
    assert not np.array_equal(a1, a3)


def test_hover_never_closes_on_target(make):
    env = make("stack", obs_mode="state")
    for seed in (0, 1):
        policy = HoverPolicy()
        _, labels, snaps = rollout(env, policy, seed, 250)
        target = policy.target
        assert all(not s["pads"][target] and not s["grasped"][target] for s in snaps)
        hovering = [s for s in snaps if s["state"] == f"{target}/hover"]
        assert len(hovering) > 100  # it stays there for the rest of the episode
        assert min(s["opening"] for s in hovering) > 0.029 + 0.015  # open wider than the cube
        grasp_z = snaps[-1]["pos"][target][2]
        assert snaps[-1]["tcp"][2] > grasp_z + 0.02  # stopped >= 2 cm above the grasp point
        assert f"{target}/descend" in labels  # the hover frames are labelled
        assert set(labels) <= {None, f"{target}/descend"}


def test_wrong_object_grasps_another_object(make):
    env = make("stack", obs_mode="state")
    policy = WrongObjectPolicy(move=0)  # cube_b's move: grasps another cube instead
    _, labels, snaps = rollout(env, policy, 0, 200)
    assert policy.target == "cube_b" and policy.other != "cube_b"
    end = snaps[-1]
    assert end["grasped"][policy.other] and not end["grasped"]["cube_b"]
    assert end["pos"][policy.other][2] > snaps[0]["pos"][policy.other][2] + 0.03  # lifted
    np.testing.assert_allclose(end["pos"]["cube_b"], snaps[0]["pos"]["cube_b"], atol=0.003)
    assert {"cube_b/approach", "cube_b/close"} <= set(labels)


def test_open_early_drops_the_object_away_from_its_place(make):
    env = make("stack", obs_mode="state")
    policy = OpenEarlyPolicy(move=0)
    _, labels, snaps = rollout(env, policy, 0, 200)
    held = [s["grasped"]["cube_b"] for s in snaps]
    assert any(held) and not held[-1]  # grasped once, then let go
    first_label = labels.index("cube_b/release")
    # at the first labelled frame the fingers are open and the cube is no longer held
    assert snaps[first_label]["opening"] > 0.035 and not held[first_label]
    # the cube did not end on cube A (its place): it fell from the carry height
    a, b = snaps[-1]["pos"]["cube_a"], snaps[-1]["pos"]["cube_b"]
    assert not (np.hypot(*(b[:2] - a[:2])) < 0.01 and abs(b[2] - a[2] - 0.029) < 0.006)
    assert snaps[-1]["opening"] > 0.05


def test_usable_as_evaluation_policy(make):
    env = make("stack", obs_mode="state")
    result = run_episode(env, HoverPolicy(), seed=5)
    assert not result.success and result.length == env.unwrapped.max_episode_steps


def test_bad_move_index(make):
    env = make("stack", obs_mode="state")
    env.reset(seed=0)
    with pytest.raises(NearMissError, match="out of range"):
        HoverPolicy(move=5).reset(env, 0)
