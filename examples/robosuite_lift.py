"""The full EvoVLA reward on robosuite's Lift (Panda, OSC_POSE): build, roll out, report.

Builds ``make_robosuite_lift`` (two 64x64 cameras), wraps it in the shaping stack
(StageAlignedReward -> PoseCuriosity -> MemoryGatedProgress -> IntrinsicReward) with the
shipped 4-stage ``lift`` dictionary, runs a seeded scripted lifter (or random actions) and
prints each term's mean reward per step and the POE forward loss at the start vs the end.

No evaluator has been calibrated on Lift yet, so the default scorer is the compact evaluator's
architecture with **random weights**: the run is labelled UNCALIBRATED, and its stage rewards
say nothing about the task (POE and the memory do not depend on the scorer's calibration).
``--scorer openclip --pretrained PATH`` scores with a local open_clip checkpoint instead
(``--pretrained`` omitted: random weights, also uncalibrated); ``--evaluator CKPT`` loads a
compact evaluator trained by ``evovla calibrate``.

Usage::

    python examples/robosuite_lift.py --steps 200
    python examples/robosuite_lift.py --steps 200 --scorer openclip --model ViT-B-32 \\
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
from evovla_sb3.integrations.robosuite_env import (
    RobosuiteImageProvider,
    RobosuitePoseProvider,
    make_robosuite_lift,
)
from evovla_sb3.rewards.shaping import TERM_KEYS, ShapingConfig
from evovla_sb3.wrappers import shape_env


def scripted_lift(obs, t: int, rng, noise: float = 0.05) -> np.ndarray:
    """Above the cube, down around it, close, lift: a P-controller on the grip-site position."""
    eef, cube = obs["robot0_eef_pos"], obs["cube_pos"]
    if t < 15:
        target, grip = cube + [0.0, 0.0, 0.10], -1.0
    elif t < 25:
        target, grip = cube, -1.0
    elif t < 31:
        target, grip = cube, 1.0
    else:
        target, grip = cube + [0.0, 0.0, 0.15], 1.0
    action = np.zeros(7)
    action[:3] = np.clip(10.0 * (target - eef), -1.0, 1.0)  # OSC input 1 = a 5 cm offset
    action[6] = grip
    action[:6] += noise * rng.standard_normal(6)
    return np.clip(action, -1.0, 1.0).astype(np.float32)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_scorer_args(parser)
    parser.add_argument("--horizon", type=int, default=50, help="steps per episode")
    args = parser.parse_args(argv)
    if args.steps < 40:
        parser.error("--steps must be >= 40 (the start and end POE windows are 20 steps each)")

    dictionary = load_integration_dictionary("lift")
    env = make_robosuite_lift(image_size=args.image_size, seed=args.seed, horizon=args.horizon)
    scorer, label = build_scorer(args, dictionary, 2, "Lift")
    env = shape_env(
        env,
        scorer,
        dictionary,
        ShapingConfig(seed=args.seed),
        image_provider=RobosuiteImageProvider(),
        pose_provider=RobosuitePoseProvider(),
    )
    rng = np.random.default_rng(args.seed)
    obs, _ = env.reset(seed=args.seed)
    terms = {k: [] for k in TERM_KEYS}
    losses, stages, successes, t, episode_stage, lifted = [], [], 0, 0, 0, False
    start = time.perf_counter()
    for _ in range(args.steps):
        if args.policy == "scripted":
            action = scripted_lift(obs, t, rng)
        else:
            action = rng.uniform(-1.0, 1.0, 7).astype(np.float32)
        obs, _, terminated, truncated, info = env.step(action)
        for key in TERM_KEYS:
            terms[key].append(info[key])
        losses.append(info["poe_loss"])
        episode_stage, lifted, t = (
            max(episode_stage, info["stage"]),
            lifted or info["success"],
            t + 1,
        )
        if terminated or truncated:
            stages.append(episode_stage)
            successes += lifted
            obs, _ = env.reset()
            t, episode_stage, lifted = 0, 0, False
    elapsed = time.perf_counter() - start
    env.close()

    env_line = (
        f"env: robosuite Lift (Panda, OSC_POSE), 2 views {args.image_size}x{args.image_size}, "
        f"{args.policy} policy, {args.steps} steps, {len(stages)} full episodes, "
        f"cube lifted in {successes}"
    )
    print_report(label, env_line, args.steps, elapsed, terms, losses, stages, dictionary.num_stages)
    return 0


if __name__ == "__main__":
    sys.exit(main())
