"""Sample efficiency: plain PPO vs BC + PPO vs full EvoVLA vs EvoVLA without hard negatives.

Not part of CI. A thin front end of ``evovla compare`` (:func:`evovla_sb3.study.run_study`):
it writes the study spec of its flags to ``OUT/study.spec.json`` and runs it, so the trials are
pinned to a commit, resumable (run the same command again after a kill) and aggregated into
``results/sample_efficiency/`` (results.json, results.md: final SR and HR per method with 95%
intervals over seeds, paired differences against ``bc_ppo``, steps until the SR exceeds the
BC-only SR by 10 points, learning curves). The issue's full protocol is ``--steps 200000
--seeds 0 1 2`` (about 2 hours of PPO per run on 2 CPU cores, so days in all: a GPU/many-core
job, ``--backend ray``); ``--steps 512 --seeds 0 --eval-episodes 2 --periodic-episodes 1
--bc-epochs 1`` is a smoke run of the script.

``no_hard_negatives`` trains its own evaluator (``evovla calibrate --no-hard-negatives``)
through the training cache, so it differs from ``evovla`` in both the evaluator and the score.

    python bench/sample_efficiency.py --steps 200000 --seeds 0 1 2 --out runs/sample_efficiency
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from evovla_sb3.errors import EvoVLAError
from evovla_sb3.study import run_study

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
    parser.add_argument("--out", default="runs/sample_efficiency", help="the study folder")
    parser.add_argument("--results", default="results/sample_efficiency")
    parser.add_argument("--cache", default=None)
    parser.add_argument("--backend", default="local", choices=["local", "ray"])
    parser.add_argument("--allow-dirty", action="store_true")
    args = parser.parse_args()
    spec = {
        "name": "sample_efficiency",
        "tasks": ["stack"],
        "seeds": args.seeds,
        "base": {
            "image_size": 64,
            "total_steps": args.steps,
            "eval_every": min(args.eval_every, args.steps),
            "eval_episodes": args.eval_episodes,
            "periodic_eval_episodes": args.periodic_episodes,
            "bc_epochs": args.bc_epochs,
        },
        "methods": {m: METHODS[m] for m in args.methods},
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "study.spec.json").write_text(json.dumps(spec, indent=1))
    try:
        summary = run_study(
            out / "study.spec.json",
            out,
            args.results,
            backend=args.backend,
            cache=args.cache,
            allow_dirty=args.allow_dirty,
        )
    except EvoVLAError as err:
        sys.exit(f"error: {err}")
    print(json.dumps({k: v for k, v in summary.items() if k != "results"}))
    sys.exit(1 if summary["failed"] else 0)


if __name__ == "__main__":
    main()
