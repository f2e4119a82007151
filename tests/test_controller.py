"""End-effector controller: per-step scales, rotation, gripper mapping, joint limits."""

from __future__ import annotations

import numpy as np
import pytest

from evovla_sb3.envs.arm import FINGER_STROKE, JOINT_LIMITS
from evovla_sb3.envs.controller import MAX_ROTATION, MAX_TRANSLATION
from evovla_sb3.envs.expert import rotation_error, yaw_down


@pytest.fixture
def env(make):
    env = make("stack")
    env.reset(seed=0)
    return env


def _step(env, action, n):
    for _ in range(n):
        env.step(np.asarray(action, dtype=float))


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_translation_moves_tcp_by_commanded_delta(env, axis):
    phys = env.unwrapped.physics
    start = phys.tcp.copy()
    action = np.zeros(7)
    action[axis], action[6] = 0.5, 1.0
    _step(env, action, 8)
    _step(env, np.r_[np.zeros(6), 1.0], 4)  # let the servos settle
    moved = phys.tcp - start
    expected = 8 * 0.5 * MAX_TRANSLATION
    assert moved[axis] == pytest.approx(expected, rel=0.1)
    assert np.abs(np.delete(moved, axis)).max() < 0.1 * expected


def test_yaw_rotation_matches_command(env):
    phys = env.unwrapped.physics
    action = np.zeros(7)
    action[5], action[6] = 0.5, 1.0
    _step(env, action, 6)
    _step(env, np.r_[np.zeros(6), 1.0], 4)
    error = rotation_error(yaw_down(6 * 0.5 * MAX_ROTATION), phys.arm.tcp_mat)
    assert np.linalg.norm(error) < 0.05


@pytest.mark.parametrize("command,opening", [(-1.0, 0.0), (0.0, FINGER_STROKE), (1.0, 0.08)])
def test_gripper_command_sets_opening(env, command, opening):
    _step(env, np.r_[np.zeros(6), command], 10)
    assert env.unwrapped.physics.opening == pytest.approx(opening, abs=0.003)


def test_joint_targets_stay_within_limits(env):
    action = np.r_[1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    base = env.unwrapped
    for _ in range(80):
        env.step(action)
        ctrl = base.data.ctrl[base.physics.arm.arm_act]
        assert (ctrl >= JOINT_LIMITS[:, 0]).all() and (ctrl <= JOINT_LIMITS[:, 1]).all()
        assert np.isfinite(base.data.qpos).all()
