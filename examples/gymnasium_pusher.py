"""The full EvoVLA reward on gymnasium's Pusher-v5: build, roll out, report.

Builds ``make_pusher`` (one rendered 64x64 view, ``render_mode="rgb_array"``), wraps it in the
shaping stack (StageAlignedReward -> PoseCuriosity -> MemoryGatedProgress -> IntrinsicReward)
with the shipped 3-stage ``pusher`` dictionary, runs a seeded scripted arm motion (a joint PD
controller cycling through waypoints) or random torques, and prints each term's mean reward per
step and the POE forward loss at the start vs the end.

The default scorer is the compact evaluator's architecture (one view) with **random weights**:
the run is labelled UNCALIBRATED, and its stage rewards say nothing about the task.
``--evaluator CKPT`` loads a one-view compact evaluator trained by ``evovla calibrate`` for this
dictionary. The whole any-env path (demonstrations, a discovered dictionary, a calibrated
evaluator, shaped vs plain PPO) is ``examples/pusher_any_env.py`` (docs/any_env.md).
``--scorer openclip --pretrained PATH`` scores with a local open_clip checkpoint instead
(omitted: random weights, also uncalibrated).

Usage::

    python examples/gymnasium_pusher.py --steps 200
    python examples/gymnasium_pusher.py --steps 200 --scorer openclip --model ViT-B-32 \\
        --pretrained /path/to/open_clip_model.safetensors
"""

from __future__ import annotations

import os

# Measured on a shared 2-core CPU: OpenMP's default busy-waiting made each tiny world-model
# update ~25x slower (4 instead of ~100 shaped steps/s); passive waiting keeps both threads for
# the scorer. It must be set before torch loads OpenMP.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import sys
import time

import numpy as np
from _common import add_scorer_args, build_scorer, print_report

from evovla_sb3.integrations import load_integration_dictionary
from evovla_sb3.integrations.gymnasium_mujoco import (
    GymMujocoImageProvider,
    PusherPoseProvider,
    make_pusher,
)
from evovla_sb3.rewards.shaping import TERM_KEYS, ShapingConfig
from evovla_sb3.wrappers import shape_env

# joint targets (rad) within Pusher's ranges that the scripted motion cycles through
WAYPOINTS = np.array(
    [
        [-0.5, 0.3, 0.0, -0.8, 0.0, -0.4, 0.0],
        [0.3, 0.6, 0.3, -1.2, 0.3, -0.2, 0.3],
        [-0.2, 0.0, -0.3, -0.4, -0.3, -0.6, -0.3],
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    ]
)


def scripted_motion(obs, t: int, rng, noise: float = 0.1) -> np.ndarray:
    """Joint PD torques towards the current waypoint (10 steps each), plus seeded noise."""
    q, qd = obs["observation"][:7], obs["observation"][7:14]
    target = WAYPOINTS[(t // 10) % len(WAYPOINTS)]
    action = 2.0 * (target - q) - 0.5 * qd + noise * rng.standard_normal(7)
    return np.clip(action, -2.0, 2.0).astype(np.float32)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_scorer_args(parser)
    args = parser.parse_args(argv)
    if args.steps < 40:
        parser.error("--steps must be >= 40 (the start and end POE windows are 20 steps each)")

    dictionary = load_integration_dictionary("pusher")
    env = make_pusher(image_size=args.image_size)
    scorer, label = build_scorer(args, dictionary, 1, "Pusher")
    env = shape_env(
        env,
        scorer,
        dictionary,
        ShapingConfig(seed=args.seed),
        image_provider=GymMujocoImageProvider(),
        pose_provider=PusherPoseProvider(),
    )
    rng = np.random.default_rng(args.seed)
    obs, _ = env.reset(seed=args.seed)
    terms = {k: [] for k in TERM_KEYS}
    losses, stages, distances, t, episode_stage = [], [], [], 0, 0
    start = time.perf_counter()
    for _ in range(args.steps):
        if args.policy == "scripted":
            action = scripted_motion(obs, t, rng)
        else:
            action = rng.uniform(-2.0, 2.0, 7).astype(np.float32)
        obs, _, terminated, truncated, info = env.step(action)
        for key in TERM_KEYS:
            terms[key].append(info[key])
        losses.append(info["poe_loss"])
        episode_stage, t = max(episode_stage, info["stage"]), t + 1
        if terminated or truncated:
            stages.append(episode_stage)
            distances.append(-info["reward_dist"])  # cylinder-goal distance at the end (m)
            obs, _ = env.reset()
            t, episode_stage = 0, 0
    elapsed = time.perf_counter() - start
    env.close()

    env_line = (
        f"env: gymnasium Pusher-v5, 1 rendered view {args.image_size}x{args.image_size}, "
        f"{args.policy} policy, {args.steps} steps, {len(stages)} full episodes, final "
        f"cylinder-goal distances {np.round(distances, 3).tolist()} m"
    )
    print_report(label, env_line, args.steps, elapsed, terms, losses, stages, dictionary.num_stages)
    return 0


if __name__ == "__main__":
    sys.exit(main())
