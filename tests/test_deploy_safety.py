"""Safety monitor: each rule by hand, and a fuzz run on the simulated robot with zero violations."""

from __future__ import annotations

import doctest
from dataclasses import replace

import numpy as np
import pytest

from evovla_sb3.deploy import robot as robot_mod
from evovla_sb3.deploy import safety as safety_mod
from evovla_sb3.deploy.robot import RobotObservation, SimRobot
from evovla_sb3.deploy.safety import SafetyError, SafetyLimits, SafetyMonitor

LIMITS = SafetyLimits()
T_SCALE, R_SCALE = 0.02, 0.1  # our controller's full scale per step


def observation(**kw) -> RobotObservation:
    base = dict(
        images={},
        proprio=np.zeros(14),
        ee_position=np.array([0.3, 0.0, 0.2]),
        ee_quaternion=np.array([1.0, 0, 0, 0]),
        joint_positions=np.zeros(6),
        joint_velocities=np.zeros(6),
        gripper_force=0.0,
        stamp=100.0,
    )
    return RobotObservation(**{**base, **kw})


def test_actions_are_clipped_by_norm_workspace_and_range():
    m = SafetyMonitor(LIMITS)
    ee = np.array([0.3, 0.0, 0.2])
    out = m.filter([3.0, 4.0, 0, 0, 0, 2.0, 1.5], ee)
    move = out.action[:3] * T_SCALE
    assert np.linalg.norm(move) == pytest.approx(LIMITS.max_step_translation)
    np.testing.assert_allclose(move / np.linalg.norm(move), [0.6, 0.8, 0.0])  # direction kept
    assert np.linalg.norm(out.action[3:6] * R_SCALE) == pytest.approx(LIMITS.max_step_rotation)
    assert out.action[6] == 1.0 and not out.stop
    assert {i.kind for i in m.log} == {"clip_translation", "clip_rotation", "clip_gripper"}
    # near the top of the box the goal is clamped workspace_margin inside it
    soft_top = LIMITS.workspace_high[2] - LIMITS.workspace_margin
    top = np.array([0.3, 0.0, soft_top - 0.002])
    m.reset()  # the goal re-anchors to this TCP
    up = m.filter([0, 0, 1.0, 0, 0, 0, 0], top)
    assert top[2] + up.action[2] * T_SCALE == pytest.approx(soft_top)
    assert m.goal[2] == pytest.approx(soft_top)
    # a TCP already outside the soft box is brought back at no more than the step limit
    outside = np.array([0.3, 0.0, LIMITS.workspace_high[2] + 0.05])
    m.reset()
    back = m.filter([0, 0, 1.0, 0, 0, 0, 0], outside)
    assert back.action[2] * T_SCALE == pytest.approx(-LIMITS.max_step_translation)


def test_non_finite_actions_stop_the_episode_until_reset():
    m = SafetyMonitor(LIMITS)
    out = m.filter([np.nan, 0, 0, 0, 0, 0, 0], np.zeros(3) + 0.2)
    assert out.stop and np.all(out.action == 0) and "not 7 finite" in m.stopped
    assert m.filter([0.1] * 7, np.zeros(3) + 0.2).stop  # stays stopped
    m.reset()
    assert not m.filter([0.1] * 7, np.array([0.3, 0, 0.2])).stop
    assert SafetyMonitor(LIMITS).filter([0.1] * 6, np.zeros(3)).stop  # wrong length


@pytest.mark.parametrize(
    ("obs", "now", "kind"),
    [
        ({"stamp": 100.0}, 101.0, "stop_stale_observation"),
        ({"joint_velocities": np.array([0, 0, 3.5, 0, 0, 0])}, 100.0, "stop_joint_velocity"),
        ({"gripper_force": 40.0}, 100.0, "stop_gripper_force"),
        ({"ee_position": np.array([0.3, 0.0, -0.02])}, 100.0, "stop_workspace"),
    ],
)
def test_each_watched_limit_stops_with_its_reason(obs, now, kind):
    m = SafetyMonitor(LIMITS)
    assert m.check(observation(), 100.0) is None
    reason = m.check(observation(**obs), now)
    assert reason.startswith(kind) and m.log[-1].kind == kind
    assert m.check(observation(), 100.0) == reason  # latched


def test_unreported_force_is_not_checked_and_lost_tags_trip_the_watchdog():
    m = SafetyMonitor(replace(LIMITS, max_lost_tag_steps=3))
    assert m.check(observation(gripper_force=None), 100.0, tags_needed=True) is None
    assert m.check(observation(), 100.0, tags_needed=False) is None
    assert m.check(observation(), 100.0, tags_needed=True) is None  # seen again: counter resets
    for _ in range(2):
        assert m.check(observation(), 100.0, tags_needed=False) is None
    assert m.check(observation(), 100.0, tags_needed=False).startswith("stop_lost_tags")


def test_operator_stop_and_bad_limits():
    m = SafetyMonitor(LIMITS)
    m.request_stop("e-stop pressed")
    assert m.check(observation(), 100.0) == "stop_operator: e-stop pressed"
    with pytest.raises(SafetyError, match="workspace"):
        SafetyLimits(workspace_low=(0, 0, 0), workspace_high=(0.01, 1, 1))
    with pytest.raises(SafetyError, match="max_step_translation"):
        SafetyLimits(max_step_translation=0.0)


@pytest.mark.parametrize("module", [safety_mod, robot_mod])
def test_module_doctests(module):
    result = doctest.testmod(module)
    assert result.attempted >= 3 and result.failed == 0


def test_fuzz_thousands_of_random_and_adversarial_actions_on_the_sim_robot():
    """Nothing the monitor lets through exceeds a step limit or leaves the workspace."""
    robot = SimRobot("stack", image_size=16)
    monitor = SafetyMonitor(LIMITS)
    rng = np.random.default_rng(0)
    low, high = np.array(LIMITS.workspace_low), np.array(LIMITS.workspace_high)
    violations, stops, sent, speeds, heights = [], 0, 0, [], []
    obs = robot.observe()
    for t in range(2500):
        kind = t % 5
        if kind == 0:
            action = rng.uniform(-1, 1, 7)
        elif kind == 1:
            action = rng.uniform(-50, 50, 7)  # far out of range
        elif kind in (2, 3):  # push hard towards a face of the box for a while
            direction = np.zeros(7)
            direction[(t // 50) % 3] = 1.0 if (t // 150) % 2 else -1.0
            action = 20.0 * direction + rng.normal(0, 0.5, 7)
        else:
            action = rng.uniform(-1, 1, 7)
            if rng.random() < 0.05:
                action[rng.integers(7)] = rng.choice([np.nan, np.inf, -np.inf])
        safe = monitor.filter(action, obs.ee_position)
        if safe.stop:
            stops += 1
            robot.stop()
            robot.reset_by_operator()
            monitor.reset()
            obs = robot.observe()
            continue
        move = safe.action[:3] * T_SCALE
        if np.linalg.norm(move) > LIMITS.max_step_translation + 1e-9:
            violations.append((t, "translation"))
        if np.linalg.norm(safe.action[3:6] * R_SCALE) > LIMITS.max_step_rotation + 1e-9:
            violations.append((t, "rotation"))
        if np.any(monitor.goal < low) or np.any(monitor.goal > high):
            violations.append((t, "commanded goal outside the workspace"))
        robot.act(safe.action)
        sent += 1
        obs = robot.observe()
        speeds.append(float(np.max(np.abs(obs.joint_velocities))))
        heights.append(float(obs.ee_position[2]))
        if np.any(obs.ee_position < low) or np.any(obs.ee_position > high):
            violations.append((t, "TCP outside the workspace", obs.ee_position.round(4).tolist()))
        if speeds[-1] > LIMITS.max_joint_velocity:
            violations.append((t, "joint velocity"))
        if robot.done:
            robot.reset_by_operator()
            monitor.reset()
            obs = robot.observe()
    robot.close()
    print(f"sent {sent}, stops {stops}, max joint speed {max(speeds):.2f} rad/s, lowest TCP "
          f"{min(heights) * 1000:.1f} mm")  # fmt: skip
    assert min(heights) > 0.0  # the box's floor is under the table top: never into the table
    assert sent > 2000 and stops > 10  # the NaN / inf actions stopped their episodes
    assert violations == [], violations[:10]
    kinds = {i.kind for i in monitor.log}
    assert {"clip_translation", "clip_workspace", "clip_gripper", "stop_bad_action"} <= kinds
