"""The shaped reward's ranking of scripted behaviours, per task (evovla_sb3.evaluation.probes).

For every task: each behaviour's discounted return under the single-critic baselines'
``r_e + rho r_i`` and DualValuePPO's ``(1 - rho) r_e + rho r_i``, its intrinsic return and
terms, tracker advances and HR, through fresh reward models and through models warmed on
expert episodes; then the pairs the reward orders the wrong way.

    python bench/reward_probes.py --tasks stack --episodes 3 [--warm 3] [--paper | --budget B]
        [--ablation no_poe] [--json out.json]
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from evovla_sb3.envs import DISCOVERSE_L  # noqa: E402
from evovla_sb3.evaluation.probes import (  # noqa: E402
    BEHAVIOURS,
    probe_returns,
    ranking_violations,
)
from evovla_sb3.rewards.budget import DEFAULT_BUDGET  # noqa: E402
from evovla_sb3.rewards.shaping import ABLATIONS, ShapingConfig  # noqa: E402


def table(task: str, label: str, rows) -> Table:
    out = Table(title=f"{task}: {label}")
    for column in ("behaviour", "SR", "length", "G single", "G dual", "intrinsic", "r_stage",
                   "r_cur", "r_prog", "advances", "HR (above)"):  # fmt: skip
        out.add_column(column, justify="right")
    for r in rows:
        t = r.terms
        out.add_row(
            r.behaviour,
            f"{r.success_rate:.2f}",
            f"{r.length:.0f}",
            f"{r.return_single:.3f}",
            f"{r.return_dual:.3f}",
            f"{r.intrinsic:.3f}",
            f"{t.get('reward_stage', 0):.3f}",
            f"{t.get('reward_curiosity', 0):.3f}",
            f"{t.get('reward_progress', 0):.3f}",
            f"{r.advances:.1f}",
            "-" if r.hr is None else f"{r.hr:.2f} ({r.above_theta})",
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(DISCOVERSE_L), choices=DISCOVERSE_L)
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--warm", type=int, default=3, help="expert episodes warming the models")
    parser.add_argument("--behaviours", nargs="+", default=list(BEHAVIOURS), choices=BEHAVIOURS)
    parser.add_argument("--ablation", action="append", default=[], choices=ABLATIONS)
    parser.add_argument(
        "--budget",
        type=float,
        default=DEFAULT_BUDGET,
        help="exploration budget per stage (default: the shaping's default)",
    )
    parser.add_argument("--paper", action="store_true",
                        help="the paper's uncapped reward (no exploration budget)")  # fmt: skip
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    console = Console()
    budget = None if args.paper else args.budget
    config = ShapingConfig.ablation(*args.ablation, exploration_budget=budget)
    out = {
        "episodes": args.episodes,
        "warm": args.warm,
        "ablations": args.ablation,
        "exploration_budget": budget,
        "tasks": {},
    }
    for task in args.tasks:
        out["tasks"][task] = {}
        for label, warm in (("fresh models", 0), (f"after {args.warm} expert episodes", args.warm)):
            t0 = time.perf_counter()
            rows = probe_returns(task, args.behaviours, args.episodes, shaping_config=config,
                                 warm_episodes=warm)  # fmt: skip
            console.print(table(task, label, rows))
            wrong = {k: ranking_violations(rows, k) for k in ("return_single", "return_dual")}
            for key, items in wrong.items():
                console.print(f"{key}: " + ("ranked right" if not items else "; ".join(items)))
            out["tasks"][task][f"warm{warm}"] = {
                "rows": [r.to_json() for r in rows],
                "violations": wrong,
                "seconds": round(time.perf_counter() - t0, 1),
            }
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
