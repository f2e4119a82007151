"""The any-env path end to end on gymnasium's Pusher: demos, stages, evaluator, shaped vs plain PPO.

``EvoVLA/SparsePusher-v0`` is Pusher-v5 with a sparse success reward (1 on the step the cylinder
comes within 5 cm of the goal, which ends the episode), declared to the pipeline by an
``EnvAdapter`` as a user declares their env (``evovla_sb3/integrations/sparse_pusher.py``). This
script runs what the CLI runs, with the same functions:

1. ``evovla demos collect --env``: scripted-expert demonstrations into a Minari dataset, and
   uniform-random rollouts (``--policy evovla_sb3.data.env_demos:uniform_random``);
2. ``evovla stages discover``: the stage dictionary from the recorded poses (no task name);
3. ``evovla calibrate --negatives``: the compact evaluator from the demonstrations' frames,
   the random rollouts' frames as "nothing completed";
4. ``evovla train --env``: SB3 PPO with ``shape_env`` (shaped) and the same PPO on the env's own
   sparse reward (unshaped), ``--seeds`` each, the policy seeing the env's observation only.

Resumable: a finished trial (its ``report.json`` in ``--results``) is skipped, so a killed study
continues where it stopped; the learning curves (``learning_curves.png``) and the table
(``results.md``) are rebuilt from the finished trials each time.

Usage::

    python examples/pusher_any_env.py --work runs/pusher --results results/pusher_any_env \\
        --steps 30000 --seeds 3
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # see examples/gymnasium_pusher.py

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np

from evovla_sb3.data.env_demos import collect_env_demos, load_env_demos, uniform_random
from evovla_sb3.integrations.sparse_pusher import SPARSE_PUSHER_ADAPTER, SPARSE_PUSHER_ID
from evovla_sb3.rewards.calibration import CalibrationConfig
from evovla_sb3.rewards.env_calibration import MIN_OPTIMIZER_STEPS, calibrate_env
from evovla_sb3.stages.dictionary import load_dictionary
from evovla_sb3.stages.pose_events import discover_env
from evovla_sb3.stages.qc import check_dictionary
from evovla_sb3.training.env_training import EnvTrainConfig, plot_learning_curves, train_env

METHODS = ("shaped", "unshaped")


def prepare(work: Path, episodes: int, epochs: int, min_steps: int) -> tuple[Path, Path]:
    """Demonstrations, dictionary and evaluator in ``work`` (each kept once made).

    The evaluator also sees ``episodes // 2`` uniform-random rollouts as "nothing completed"
    (``calibrate_env(negatives=...)``): without them random torques advanced its tracker past
    the approach in 5 of 6 probe episodes without moving the cylinder.
    """
    demos_dir, dict_path, eval_path = work / "demos", work / "pusher.json", work / "pusher.pt"
    collect_env_demos(SPARSE_PUSHER_ID, episodes, demos_dir, seed=0, image_size=64)
    negatives_dir = work / "negatives"
    collect_env_demos(
        SPARSE_PUSHER_ID, max(1, episodes // 2), negatives_dir, seed=500, policy=uniform_random,
        policy_name="uniform_random", image_size=64,
    )  # fmt: skip
    demos = load_env_demos(demos_dir)
    if not dict_path.is_file():
        dictionary = discover_env(demos, SPARSE_PUSHER_ID, SPARSE_PUSHER_ADAPTER.instruction)
        problems = check_dictionary(dictionary)
        if problems:
            sys.exit(f"the discovered dictionary fails QC: {problems[0]}")
        dictionary.save(dict_path)
    if not eval_path.is_file():
        evaluator, report = calibrate_env(
            demos,
            load_dictionary(dict_path),
            CalibrationConfig(epochs=epochs),
            min_steps=min_steps,
            negatives=load_env_demos(negatives_dir),
        )
        evaluator.save(eval_path)
        print(f"evaluator held out: {json.dumps(report['heldout'])}")
    return dict_path, eval_path


def aggregate(results: Path, steps: int) -> None:
    """Learning curves and the table from every finished trial in ``results``."""
    runs: dict[str, list] = {m: [] for m in METHODS}
    rows = []
    for method in METHODS:
        for path in sorted(results.glob(f"{method}_s*/report.json")):
            report = json.loads(path.read_text())
            runs[method].append(report["evaluations"])
            final = report["final"]
            rows.append(
                f"| {method} | {report['config']['seed']} | {final['step']} | "
                f"{final['success_rate']:.0%} | {final['final_object_goal_distance']:.3f} | "
                f"{report['seconds']:.0f} |"
            )
    runs = {m: r for m, r in runs.items() if r}
    if not runs:
        return
    plot_learning_curves(runs, results / "learning_curves.png", "SparsePusher: success rate")
    plot_learning_curves(
        runs,
        results / "learning_curves_distance.png",
        "SparsePusher: final cylinder-goal distance (m)",
        key="final_object_goal_distance",
    )
    lines = [
        f"# Pusher, any-env path: shaped vs unshaped SB3 PPO ({steps} steps per run)",
        "",
        "| method | seed | steps | final SR | final cylinder-goal distance (m) | seconds |",
        "|---|---|---|---|---|---|",
        *rows,
        "",
    ]
    for method, seeds in runs.items():
        finals = [ev[-1] for ev in seeds]
        sr = np.mean([f["success_rate"] for f in finals])
        dist = np.mean([f["final_object_goal_distance"] for f in finals])
        lines.append(
            f"- {method}: {len(seeds)} seed(s), mean final SR {sr:.1%}, distance {dist:.3f} m"
        )
    (results / "results.md").write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work", type=Path, default=Path("runs/pusher"))
    parser.add_argument("--results", type=Path, default=Path("results/pusher_any_env"))
    parser.add_argument("--episodes", type=int, default=20, help="demonstrations")
    parser.add_argument("--steps", type=int, default=30_000, help="PPO steps per run")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--n-envs", type=int, default=4)
    parser.add_argument("--eval-every", type=int, default=5_000)
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--epochs", type=int, default=12, help="calibration epochs")
    parser.add_argument(
        "--min-steps", type=int, default=MIN_OPTIMIZER_STEPS, help="calibration's fewest steps"
    )
    parser.add_argument("--n-steps", type=int, default=512, help="PPO steps per env per rollout")
    args = parser.parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    args.results.mkdir(parents=True, exist_ok=True)
    dict_path, eval_path = prepare(args.work, args.episodes, args.epochs, args.min_steps)
    for seed in range(args.seeds):
        for method in METHODS:
            trial = args.results / f"{method}_s{seed}"
            if (trial / "report.json").is_file():
                continue
            config = EnvTrainConfig(
                env_id=SPARSE_PUSHER_ID,
                shaped=method == "shaped",
                dictionary=str(dict_path),
                evaluator=str(eval_path),
                total_steps=args.steps,
                n_envs=args.n_envs,
                seed=seed,
                eval_every=args.eval_every,
                eval_episodes=args.eval_episodes,
                ppo={"n_steps": args.n_steps, "batch_size": min(64, args.n_steps * args.n_envs)},
            )
            run = args.work / "runs" / trial.name
            report = train_env(config, run)
            trial.mkdir(exist_ok=True)
            for name in ("report.json", "evaluations.npz", "learning_curve.png"):
                shutil.copyfile(run / name, trial / name)
            print(f"{trial.name}: final SR {report['final']['success_rate']:.0%}")
            aggregate(args.results, args.steps)
    aggregate(args.results, args.steps)
    return 0


if __name__ == "__main__":
    sys.exit(main())
