"""Scripted experts: success, stage order, state durations, idle baseline, bit-exact replay."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from conftest import ALL_TASKS, run_expert

from evovla_sb3.envs.expert import MIN_STATE_STEPS, ScriptedExpert

FAST_SEEDS = range(3)


def _check_stage_order(infos, num_stages):
    """stage_gt never decreases and stage_complete is always the prefix 0..stage_gt."""
    previous = -1
    for info in infos:
        gt = info["stage_gt"]
        assert gt >= previous
        np.testing.assert_array_equal(info["stage_complete"], np.arange(num_stages) <= gt)
        previous = gt


def test_expert_succeeds_with_every_stage_in_order(task, make):
    env = make(task)
    for seed in FAST_SEEDS:
        _, infos, _ = run_expert(env, seed)
        assert infos[-1]["is_success"], f"{task} expert failed on seed {seed}"
        assert len(infos) <= env.spec.max_episode_steps
        assert infos[-1]["stage_gt"] == env.unwrapped.num_stages - 1
        _check_stage_order(infos, env.unwrapped.num_stages)


def test_every_expert_state_lasts_at_least_six_steps(task, make):
    env = make(task)
    _, infos, states = run_expert(env, seed=0)
    runs = [(name, len(list(group))) for name, group in itertools.groupby(states)]
    assert len(runs) == env.unwrapped.num_stages  # one expert state per ground-truth stage
    assert [name for name, _ in runs] == env.unwrapped.stage_names
    short = [(name, n) for name, n in runs if n < MIN_STATE_STEPS]
    assert not short, f"states shorter than {MIN_STATE_STEPS} steps: {short}"


def test_idle_policy_completes_no_stage(task, make):
    env = make(task)
    env.reset(seed=0)
    idle = np.zeros(7)
    idle[6] = 1.0
    for _ in range(env.spec.max_episode_steps):
        _, reward, terminated, truncated, info = env.step(idle)
        if terminated or truncated:
            break
    assert truncated and not terminated
    assert info["stage_gt"] == -1 and not info["stage_complete"].any()
    assert not info["is_success"] and reward == 0.0


def test_replaying_expert_actions_reproduces_episode_bit_for_bit(task, make):
    env = make(task)
    actions, infos, _ = run_expert(env, seed=11)
    recorded = [env.reset(seed=11)[0]]
    for action in actions:
        recorded.append(env.step(action)[0])
    replay = make(task)
    obs, _ = replay.reset(seed=11)
    for step, action in enumerate(actions):
        for key in obs:
            np.testing.assert_array_equal(obs[key], recorded[step][key])
        obs, _, terminated, truncated, info = replay.step(action)
        assert info["stage_gt"] == infos[step]["stage_gt"]
    assert terminated and info["is_success"] == infos[-1]["is_success"]


@pytest.mark.slow
@pytest.mark.parametrize("task_name", ALL_TASKS)
def test_expert_success_rate_over_50_seeds(task_name, make):
    env = make(task_name)
    successes, lengths = [], []
    for seed in range(50):
        _, infos, _ = run_expert(env, seed)
        successes.append(infos[-1]["is_success"])
        lengths.append(len(infos))
        if infos[-1]["is_success"]:
            assert infos[-1]["stage_gt"] == env.unwrapped.num_stages - 1
    rate = float(np.mean(successes))
    print(
        f"{task_name}: success {rate:.0%}, length median {np.median(lengths):.0f} "
        f"[{min(lengths)}, {max(lengths)}]"
    )
    assert rate >= 0.95


def _run_with(env, seed, edit=None, cap=None, **expert_kwargs):
    """Run the expert, letting ``edit(expert, action, t)`` change each action; last info."""
    env.reset(seed=seed)
    expert = ScriptedExpert(env, **expert_kwargs)
    for t in range(cap or env.spec.max_episode_steps):
        action = expert.act()
        if edit is not None:
            edit(expert, action, t)
        _, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    return expert, info


@pytest.mark.parametrize(
    ("seed", "kwargs"), [(0, {}), (1, {}), (0, {"floor": False, "follow": True})]
)
def test_expert_regrasps_after_a_forced_drop(make, seed, kwargs):
    env = make("stack", obs_mode="state")
    forced = []

    def open_hand_while_carrying(expert, action, t):
        carrying = expert.state_name == "cube_b/carry" and expert.steps >= 3
        if (carrying and not forced) or 0 < len(forced) < 4:
            action[6] = 1.0  # the cube falls out of the hand
            forced.append(t)

    expert, info = _run_with(env, seed, open_hand_while_carrying, **kwargs)
    assert len(forced) == 4
    assert expert.regressions >= 1  # it noticed and went back to the approach
    assert info["is_success"] and info["stage_gt"] == env.unwrapped.num_stages - 1


def test_following_labeller_picks_up_where_another_policy_is(make):
    """A labeller started mid-episode labels the state the physics shows, not the first one."""
    env = make("stack", obs_mode="state")
    env.reset(seed=0)
    actor = ScriptedExpert(env)
    while not (actor.state_name == "cube_b/carry" and actor.steps >= 3):
        env.step(actor.act())  # the cube is grasped and lifted
    follower = ScriptedExpert(env, floor=False, follow=True)
    follower.act()
    assert follower.state_name == "cube_b/carry"
    plain = ScriptedExpert(env, floor=False)
    plain.act()
    assert plain.state_name == "cube_b/approach"  # only goes back, so it starts over
    # and it labels the rest of the episode through to success
    for _ in range(env.spec.max_episode_steps):
        _, _, terminated, truncated, info = env.step(follower.act())
        if terminated or truncated:
            break
    assert info["is_success"]


def test_expert_redoes_a_move_whose_object_was_knocked_off(make):
    env = make("stack", obs_mode="state")
    knocked = []

    def knock_cube_b_off(expert, action, t):
        if expert.state_name == "cube_c/descend" and not knocked:
            env.unwrapped.physics.set_free_pose("cube_b", (0.30, 0.20, 0.0145))
            knocked.append(t)

    expert, info = _run_with(env, 2, knock_cube_b_off)
    assert knocked and expert.regressions >= 1
    assert info["is_success"]


def test_gripper_states_end_on_measured_quantities(make):
    """Close ramps the measured finger target down and ends when it reaches the goal."""
    from evovla_sb3.envs.expert import measured_grip_target

    env = make("stack", obs_mode="state")
    env.reset(seed=0)
    expert = ScriptedExpert(env)
    targets = []
    while True:
        action = expert.act()
        if expert.state_name == "cube_b/secure":  # close just judged itself done
            final = measured_grip_target(env.unwrapped.physics)
            break
        if expert.state_name == "cube_b/close":
            targets.append(measured_grip_target(env.unwrapped.physics))
        env.step(action)
    steps = np.diff(targets)
    assert len(targets) >= 7 and np.all(steps <= 1e-4)  # monotone, rate-limited closing
    # it ended when the measured target reached the goal (0.5 mm), not after a step count
    assert abs(final - (0.029 - 0.002)) < 0.0006
