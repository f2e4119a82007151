"""RobotEnv: the simulated robot under the safety monitor as a gymnasium env (expert, stops)."""

from __future__ import annotations

import doctest

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from evovla_sb3.deploy import env as env_mod
from evovla_sb3.deploy.env import InterventionLog, RobotEnv
from evovla_sb3.deploy.provider import AprilTagPoseProvider
from evovla_sb3.deploy.robot import SimRobot
from evovla_sb3.deploy.safety import SafetyLimits, SafetyMonitor
from evovla_sb3.deploy.sim_tags import TagScene
from evovla_sb3.deploy.tags import AprilTagPoseEstimator
from evovla_sb3.envs import make_env
from evovla_sb3.evaluation.policies import ExpertPolicy


def test_doctest():
    assert doctest.testmod(env_mod).failed == 0


def test_spaces_match_the_task_and_pass_the_gymnasium_checker():
    env = RobotEnv(SimRobot("stack", image_size=32), max_episode_steps=20)
    assert (
        env.observation_space
        == make_env("stack", obs_mode="pixels", image_size=32).observation_space
    )
    check_env(env, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("task", ["stack", "stack_reversed"])
def test_expert_succeeds_through_the_monitor_and_stays_in_the_box(task, tmp_path):
    log = InterventionLog(tmp_path / "log.jsonl")
    robot = SimRobot(task, image_size=32)
    env = RobotEnv(robot, log=log)
    obs, _ = env.reset(seed=3)
    expert = ExpertPolicy()
    expert.reset(robot.env, 3)
    low, high = np.array(SafetyLimits().workspace_low), np.array(SafetyLimits().workspace_high)
    while True:
        obs, reward, terminated, truncated, info = env.step(expert.act(obs))
        tcp = info["ee_pose"][:3]
        assert np.all(tcp >= low) and np.all(tcp <= high)
        if terminated or truncated:
            break
    assert info["is_success"] and reward == 1.0 and terminated
    assert info["safety_stop"] is None and env.stops == []
    # the expert moves at the controller's full 2 cm: the monitor's 1.5 cm clips some steps
    lines = (tmp_path / "log.jsonl").read_text().splitlines()
    assert len(lines) == sum(log.counts.values()) > 0
    assert set(log.counts) == {"clip_translation"}
    env.close()


def test_occluded_tags_stop_the_episode_after_the_watchdog_steps():
    scene = TagScene()
    robot = SimRobot("stack", image_size=32, tag_scene=scene)
    tags = AprilTagPoseProvider.for_robot_env(AprilTagPoseEstimator(scene.config()))
    limits = SafetyLimits(max_lost_tag_steps=4)

    def occlude(env, step):
        env.robot.occlude_tags(step >= 3)

    env = RobotEnv(robot, SafetyMonitor(limits), tags=tags, on_step=occlude)
    env.reset(seed=0)
    assert len(tags.poses(None, env._info(robot.observe(), None, []))) == 3  # all 3 cubes seen
    hold = np.zeros(7)
    hold[6] = 1.0
    terminated = truncated = False
    while not (terminated or truncated):
        _, _, terminated, truncated, info = env.step(hold)
    assert terminated and not info["is_success"]
    assert env.steps == 3 + limits.max_lost_tag_steps  # lost from the 4th step on, 4 in a row
    assert info["safety_stop"].startswith("stop_lost_tags")
    assert env.stops == [info["safety_stop"]]
    env.close()


def test_a_non_finite_action_holds_still_and_stops():
    robot = SimRobot("stack", image_size=32)
    env = RobotEnv(robot)
    env.reset(seed=0)
    before = robot.observe().ee_position
    _, _, terminated, _, info = env.step(np.full(7, np.nan))
    assert terminated and info["safety_stop"].startswith("stop_bad_action")
    np.testing.assert_allclose(robot.observe().ee_position, before, atol=2e-3)
    env.close()
