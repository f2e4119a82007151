"""The scripted expert through `evovla deploy`'s robot loop: does the safety monitor let a good
policy succeed, and what does it clip?

The same ``RobotEnv`` as ``evovla deploy --robot sim`` (safety monitor with the default limits,
AprilTags and the 640x480 tag camera with its watchdog), driven by the scripted expert instead
of a checkpoint, on held-out seeds. Prints SR with its 95% interval, episode lengths, stops,
interventions by kind and the fraction of POE's target-pose requests without a visible tag,
beside the same expert without the monitor (plain env) on the same seeds.

    python bench/deploy_expert.py --task stack --episodes 20
"""

from __future__ import annotations

import argparse
import json
import time

import evovla_sb3  # noqa: F401  (before mujoco: rendering and thread settings)
from evovla_sb3.deploy.env import RobotEnv
from evovla_sb3.deploy.provider import AprilTagPoseProvider
from evovla_sb3.deploy.robot import SimRobot
from evovla_sb3.deploy.sim_tags import TagScene
from evovla_sb3.deploy.tags import AprilTagPoseEstimator
from evovla_sb3.envs import TASKS, make_env, task_class
from evovla_sb3.evaluation.checkpoint import EVAL_SEED_OFFSET
from evovla_sb3.evaluation.policies import ExpertPolicy
from evovla_sb3.evaluation.statistics import wilson


def run(task: str, episodes: int, monitored: bool) -> dict:
    scene = TagScene()
    robot = SimRobot(task, image_size=64, tag_scene=scene)
    tags = AprilTagPoseProvider.for_robot_env(AprilTagPoseEstimator(scene.config()))
    env = RobotEnv(robot, tags=tags) if monitored else None
    plain = None if monitored else make_env(task, obs_mode="pixels", image_size=64)
    names = task_class(task).object_names
    successes, lengths = [], []
    t0 = time.perf_counter()
    for i in range(episodes):
        seed = EVAL_SEED_OFFSET + i
        expert = ExpertPolicy()
        if monitored:
            obs, info = env.reset(seed=seed)
            expert.reset(robot.env, seed)
        else:
            obs, info = plain.reset(seed=seed)
            expert.reset(plain, seed)
        steps = 0
        while True:
            if monitored:
                obs, _, terminated, truncated, info = env.step(expert.act(obs))
                for name in names:  # what POE would ask for: each object's pose
                    tags(obs, info, name)
            else:
                obs, _, terminated, truncated, info = plain.step(expert.act(obs))
            steps += 1
            if terminated or truncated:
                break
        successes.append(bool(info["is_success"]))
        lengths.append(steps)
    out = {
        "monitored": monitored,
        "episodes": episodes,
        "success_rate": sum(successes) / episodes,
        "ci95": wilson(sum(successes), episodes),
        "mean_length": sum(lengths) / episodes,
        "wall_s": time.perf_counter() - t0,
    }
    if monitored:
        kinds = {}
        for entry in env.monitor.log:
            kinds[entry.kind] = kinds.get(entry.kind, 0) + 1
        requests = sum(lengths) * len(names)
        out.update(stops=env.stops, interventions=kinds, tag_lost_fraction=tags.lost / requests)
        env.close()
    else:
        plain.close()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="stack", choices=[t for t in TASKS if t != "jujube_cup"])
    parser.add_argument("--episodes", type=int, default=20)
    args = parser.parse_args()
    plain = run(args.task, args.episodes, monitored=False)
    monitored = run(args.task, args.episodes, monitored=True)
    for row in (plain, monitored):
        print(json.dumps(row))
    print(
        f"{args.task}: expert SR {plain['success_rate']:.2f} plain, "
        f"{monitored['success_rate']:.2f} through the monitor; mean length "
        f"{monitored['mean_length'] / plain['mean_length']:.2f}x; stops {len(monitored['stops'])}; "
        f"interventions {monitored['interventions']}; target tag hidden in "
        f"{monitored['tag_lost_fraction']:.1%} of requests"
    )


if __name__ == "__main__":
    main()
