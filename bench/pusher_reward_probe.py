"""Does the any-env shaping rank behaviours right on Pusher? Shaped return per scripted behaviour.

Runs ``EvoVLA/SparsePusher-v0`` under ``shape_env`` with a discovered dictionary and a
calibrated evaluator (``examples/pusher_any_env.py`` makes both in ``--work``) and, per
behaviour (the scripted expert, uniform random torques, Gaussian torques, idle, and any PPO
``model.zip`` given with ``--model``), prints over ``--episodes`` held-out seeds: the mean
shaped return ``r_e + rho * r_i``, the mean SAR stage reward, the highest tracker stage of each
episode and how far the cylinder moved. A stage the tracker reaches while the cylinder never
moved is a false advance (no ground truth is needed to see it on Pusher: every stage after the
approach moves the cylinder).

Usage::

    python bench/pusher_reward_probe.py --work runs/pusher --episodes 5 \\
        --model runs/pusher/runs/shaped_s0/model.zip
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from evovla_sb3.integrations.adapter import adapter_for, make_adapted_env
from evovla_sb3.integrations.pusher_expert import make_pusher_expert
from evovla_sb3.integrations.sparse_pusher import SPARSE_PUSHER_ID
from evovla_sb3.rewards.compact import CompactEvaluator
from evovla_sb3.rewards.shaping import ShapingConfig
from evovla_sb3.stages.dictionary import load_dictionary
from evovla_sb3.wrappers import shape_env

SEED0 = 2_000_000  # held out from the demonstrations (0..) and the evaluations (1,000,000..)
MOVED = 0.02  # m: the cylinder moved if it ended this far from its start


def _policy(kind: str, env, rng, model):
    if kind == "expert":
        return make_pusher_expert(env, rng)
    if kind == "uniform":
        return lambda obs: rng.uniform(-2.0, 2.0, 7).astype(np.float32)
    if kind == "gaussian":
        return lambda obs: np.clip(rng.normal(0.0, 1.0, 7), -2, 2).astype(np.float32)
    if kind == "idle":
        return lambda obs: np.zeros(7, np.float32)
    return lambda obs: model.predict(obs["observation"], deterministic=False)[0]


def probe(kind: str, env, episodes: int, model=None) -> dict:
    returns, stage_rewards, stages, moved = [], [], [], []
    for i in range(episodes):
        obs, info = env.reset(seed=SEED0 + i)
        rng = np.random.default_rng(SEED0 + i)
        act, start = _policy(kind, env, rng, model), info["poses"]["object"][:2].copy()
        total = stage = top = 0.0
        while True:
            obs, reward, terminated, truncated, info = env.step(act(obs))
            total, stage = total + reward, stage + info["reward_stage"]
            top = max(top, int(info["stage"]))
            if terminated or truncated:
                break
        returns.append(total)
        stage_rewards.append(stage)
        stages.append(int(top))
        moved.append(float(np.linalg.norm(info["poses"]["object"][:2] - start)))
    false = sum(s > 0 and m < MOVED for s, m in zip(stages, moved, strict=True))
    return {
        "behaviour": kind,
        "mean_shaped_return": float(np.mean(returns)),
        "mean_stage_reward": float(np.mean(stage_rewards)),
        "highest_stage": stages,
        "cylinder_moved_m": [round(m, 3) for m in moved],
        "episodes_past_stage_0_without_moving_it": int(false),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work", type=Path, default=Path("runs/pusher"))
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--model", type=Path, action="append", default=[])
    parser.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = parser.parse_args(argv)
    adapter = adapter_for(SPARSE_PUSHER_ID)
    env = shape_env(
        make_adapted_env(SPARSE_PUSHER_ID),
        CompactEvaluator.load(args.work / "pusher.pt"),
        load_dictionary(args.work / "pusher.json"),
        ShapingConfig(),
        image_provider=adapter.image_provider(),
        pose_provider=adapter.info_pose_provider(),
    )
    rows = [probe(k, env, args.episodes) for k in ("expert", "uniform", "gaussian", "idle")]
    if args.model:
        from stable_baselines3 import PPO

        for path in args.model:
            row = probe("model", env, args.episodes, PPO.load(path, device="cpu"))
            rows.append({**row, "behaviour": str(path)})
    env.close()
    for row in rows:
        print(json.dumps(row))
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
