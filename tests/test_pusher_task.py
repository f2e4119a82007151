"""Pusher-v5's sparse success (PusherSuccess) and its scripted expert (PusherExpert).

Fast (a few seconds): five seeds the expert solves in 57-76 steps. The 50-seed figures of the
module docstring come from the same loop over seeds 0..49.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from evovla_sb3.errors import InvalidConfigError
from evovla_sb3.integrations.pusher_expert import (
    PusherExpert,
    make_pusher_expert,
    scripted_pusher_policy,
)
from evovla_sb3.integrations.pusher_task import (
    PUSHER_MAX_EPISODE_STEPS,
    PUSHER_SUCCESS_RADIUS,
    PusherSuccess,
    make_sparse_pusher,
)

#: seeds the expert solves quickly (measured: 57, 61, 67, 75, 76 steps)
SEEDS = (18, 45, 4, 48, 37)
INFO_KEYS = ("is_success", "object_goal_distance", "reward_dist", "reward_near", "reward_ctrl")


def run_expert(env, seed: int, expert: PusherExpert | None = None, steps: int | None = None):
    """One episode of the expert: actions, rewards, infos, phases, (terminated, truncated)."""
    obs, info = env.reset(seed=seed)
    expert = expert if expert is not None else PusherExpert(env)
    actions, rewards, infos, phases = [], [], [], []
    flags = (False, False)
    for _ in range(steps or PUSHER_MAX_EPISODE_STEPS):
        action = expert.act()
        obs, reward, terminated, truncated, info = env.step(action)
        actions.append(action)
        rewards.append(reward)
        infos.append(info)
        phases.append(expert.phase)
        flags = (terminated, truncated)
        if terminated or truncated:
            break
    return np.array(actions), np.array(rewards), infos, phases, flags


@pytest.fixture
def env():
    env = make_sparse_pusher(image_size=16)
    yield env
    env.close()


def test_defaults():
    assert 0.05 <= PUSHER_SUCCESS_RADIUS <= 0.08
    env = make_sparse_pusher(image_size=16)
    assert isinstance(env, PusherSuccess)
    assert env.spec.max_episode_steps == PUSHER_MAX_EPISODE_STEPS == 200
    assert env.radius == PUSHER_SUCCESS_RADIUS and env.terminate_on_success
    env.close()


@pytest.mark.parametrize("seed", SEEDS)
def test_expert_succeeds_with_a_sparse_reward_and_terminates(env, seed):
    _, info = env.reset(seed=seed)
    assert info["is_success"] is False and info["object_goal_distance"] > 0.17
    actions, rewards, infos, phases, (terminated, truncated) = run_expert(env, seed)
    assert terminated and not truncated, "the expert must succeed within the cap"
    assert len(actions) <= 100
    assert infos[-1]["is_success"] is True
    assert infos[-1]["object_goal_distance"] < PUSHER_SUCCESS_RADIUS
    # sparse: 0 on every step before success, 1.0 on the step it succeeds
    assert rewards[-1] == 1.0 and np.all(rewards[:-1] == 0.0)
    assert not any(i["is_success"] for i in infos[:-1])
    for i in infos:
        assert all(k in i for k in INFO_KEYS)
        assert isinstance(i["is_success"], bool) and isinstance(i["object_goal_distance"], float)
    # the actions are torques Pusher accepts; the phases went approach -> push
    assert actions.dtype == np.float32 and actions.shape[1] == 7
    assert np.all(np.abs(actions) <= 2.0) and np.all(np.isfinite(actions))
    assert set(phases) <= set(PusherExpert.PHASES)
    assert phases[0] == "approach" and "push" in phases


@pytest.mark.parametrize("seed", SEEDS)
def test_random_actions_do_not_succeed(seed):
    env = make_sparse_pusher(image_size=16, terminate_on_success=False)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    for _ in range(PUSHER_MAX_EPISODE_STEPS):
        _, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert reward == 0.0 and not info["is_success"] and not terminated
        if truncated:
            break
    assert truncated
    env.close()


def test_without_termination_the_reward_follows_success_and_the_expert_holds():
    env = make_sparse_pusher(image_size=16, terminate_on_success=False)
    _, rewards, infos, phases, (terminated, _) = run_expert(env, SEEDS[0], steps=90)
    assert not terminated and len(rewards) == 90
    success = np.array([i["is_success"] for i in infos])
    np.testing.assert_array_equal(rewards, success.astype(float))
    assert success[-1] and phases[-1] == "hold"
    assert infos[-1]["object_goal_distance"] < 0.5 * PUSHER_SUCCESS_RADIUS
    env.close()


def test_success_reads_the_simulator_and_the_radius(env):
    env.reset(seed=0)
    data = env.unwrapped.data
    goal = data.xpos[env.unwrapped.model.body("goal").id]
    assert env.object_goal_distance() == pytest.approx(
        float(np.linalg.norm(data.xpos[env.unwrapped.model.body("object").id, :2] - goal[:2]))
    )
    wide = PusherSuccess(make_sparse_pusher(image_size=16).env, radius=1.0)
    _, info = wide.reset(seed=0)
    assert info["is_success"] is True  # every start is within 1 m
    _, reward, terminated, _, _ = wide.step(np.zeros(7, dtype=np.float32))
    assert reward == 1.0 and terminated


def test_expert_is_deterministic(env):
    a1, _, i1, p1, _ = run_expert(env, SEEDS[1])
    a2, _, i2, p2, _ = run_expert(env, SEEDS[1])
    np.testing.assert_array_equal(a1, a2)
    assert p1 == p2 and i1[-1]["object_goal_distance"] == i2[-1]["object_goal_distance"]
    # noise is drawn from the generator it is given: same seed, same actions
    noisy = [
        run_expert(env, SEEDS[1], PusherExpert(env, rng=np.random.default_rng(3), noise_std=0.1))
        for _ in range(2)
    ]
    np.testing.assert_array_equal(noisy[0][0], noisy[1][0])
    assert not np.array_equal(noisy[0][0][:10], a1[:10])


def test_policy_helpers_serve_several_episodes(env):
    policy = scripted_pusher_policy(seed=0)
    for seed in SEEDS[:2]:  # one policy, two resets: it notices each new episode itself
        obs, _ = env.reset(seed=seed)
        for _ in range(PUSHER_MAX_EPISODE_STEPS):
            obs, _, terminated, truncated, info = env.step(policy(obs, env))
            if terminated or truncated:
                break
        assert info["is_success"]
    env.reset(seed=SEEDS[2])
    policy(None, env)
    assert policy.phase == "approach"
    act = make_pusher_expert(env, np.random.default_rng(0))  # EnvAdapter's expert factory
    action = act(None)
    assert action.shape == (7,) and action.dtype == np.float32


@pytest.mark.parametrize(
    "kwargs",
    [
        {"radius": 0.0},
        {"radius": -0.05},
        {"radius": float("nan")},
        {"radius": "0.05"},
        {"radius": True},
        {"radius": 2.0},
        {"terminate_on_success": "yes"},
        {"max_episode_steps": 0},
        {"max_episode_steps": 1.5},
        {"max_episode_steps": True},
        {"image_size": 8},
    ],
)
def test_bad_env_arguments_raise(kwargs):
    with pytest.raises(InvalidConfigError):
        make_sparse_pusher(**kwargs)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"kp": -1.0},
        {"kd": 0.0},
        {"noise_std": -0.1},
        {"push_height": 0.2},
        {"hold_fraction": 0.0},
        {"min_depth": 0.1},
        {"rng": 42},
        {"max_step": float("inf")},
    ],
)
def test_bad_expert_arguments_raise(kwargs):
    with pytest.raises(InvalidConfigError):
        PusherExpert(**kwargs)


def test_wrong_env_or_unbound_expert_raise():
    cartpole = gym.make("CartPole-v1")
    with pytest.raises(InvalidConfigError, match="MuJoCo"):
        PusherSuccess(cartpole)
    with pytest.raises(InvalidConfigError, match="MuJoCo"):
        PusherExpert(cartpole)
    with pytest.raises(InvalidConfigError, match="not bound"):
        PusherExpert().act()
    with pytest.raises(InvalidConfigError):
        scripted_pusher_policy(seed=-1)
    with pytest.raises(InvalidConfigError):
        PusherExpert().reset(rng="seed")
    swimmer = gym.make("Swimmer-v5")  # MuJoCo, but no cylinder and goal
    with pytest.raises(InvalidConfigError, match="no body 'object'"):
        PusherSuccess(swimmer)
