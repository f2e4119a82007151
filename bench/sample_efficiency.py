"""Sample efficiency: plain PPO vs BC + PPO vs full EvoVLA vs EvoVLA without hard negatives.

Not part of CI. Each run is an ``evovla train`` (``evovla_sb3.training.pipeline.run_training``)
on Stack at 64x64 with the same budget; the table reports per method the final SR and HR (mean
over seeds), and the environment steps to 50% SR from the periodic evaluations (censored: "not
reached by N"), and a PNG of the SR learning curves. The issue's full protocol is
``--steps 200000 --seeds 0 1 2`` (about 2 hours of PPO per run on 2 CPU cores, so days in all:
a GPU/many-core job); ``--steps 512 --seeds 0 --eval-episodes 2 --periodic-episodes 1
--bc-epochs 1`` is a smoke run of the script.

``no_hard_negatives`` trains its own evaluator (``evovla calibrate --no-hard-negatives``)
through the training cache, so it differs from ``evovla`` in both the evaluator and the score.

    python bench/sample_efficiency.py --steps 200000 --seeds 0 1 2 --out runs/sample_efficiency
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import json  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from evovla_sb3.training.config import config_from_dict  # noqa: E402
from evovla_sb3.training.pipeline import run_training  # noqa: E402

METHODS = {
    "ppo": {"baseline": "ppo"},
    "bc_ppo": {"baseline": "bc_ppo"},
    "evovla": {"baseline": "evovla"},
    "evovla_no_hard_negatives": {"baseline": "evovla", "ablations": ["no_hard_negatives"]},
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=200_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    parser.add_argument("--eval-every", type=int, default=20_000)
    parser.add_argument("--eval-episodes", type=int, default=50, help="final evaluation")
    parser.add_argument("--periodic-episodes", type=int, default=10)
    parser.add_argument("--bc-epochs", type=int, default=20)
    parser.add_argument("--out", default="runs/sample_efficiency")
    parser.add_argument("--cache", default=None)
    args = parser.parse_args()
    out = Path(args.out)
    rows = {}
    for method in args.methods:
        runs = []
        for seed in args.seeds:
            cfg = config_from_dict(
                {
                    "task": "stack",
                    "image_size": 64,
                    "total_steps": args.steps,
                    "seed": seed,
                    "eval_every": min(args.eval_every, args.steps),
                    "eval_episodes": args.eval_episodes,
                    "periodic_eval_episodes": args.periodic_episodes,
                    "bc_epochs": args.bc_epochs,
                    **METHODS[method],
                },
                source="bench/sample_efficiency.py",
            )
            report = run_training(cfg, out / method / f"seed{seed}", cache=args.cache)
            runs.append(report)
        sr = [r["final"]["success_rate"] for r in runs]
        hr = [float("nan") if r["final"].get("hr") is None else r["final"]["hr"] for r in runs]
        reached = [r["sample_efficiency"] for r in runs]
        rows[method] = {
            "sr": sr,
            "hr": hr,
            "steps_to_50": reached,
            "curves": [r["learning_curve"] for r in runs],
        }
        hr_mean = float(np.nanmean(hr)) if np.isfinite(hr).any() else float("nan")
        print(
            f"{method:26s} SR {np.mean(sr):.3f} HR {hr_mean:.3f} "
            f"steps to 50% SR: {[s['text'] if not s['reached'] else s['steps'] for s in reached]}",
            flush=True,
        )
    out.mkdir(parents=True, exist_ok=True)
    (out / "sample_efficiency.json").write_text(json.dumps(rows, indent=2, default=str))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for method, row in rows.items():
        for k, curve in enumerate(row["curves"]):
            steps = [p["step"] for p in curve]
            ax.plot(
                steps,
                [p["success_rate"] for p in curve],
                label=method if k == 0 else None,
                color=f"C{list(rows).index(method)}",
            )
    ax.set_xlabel("environment steps")
    ax.set_ylabel("success rate")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "sample_efficiency.png", dpi=100)


if __name__ == "__main__":
    main()
