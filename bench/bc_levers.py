"""BC levers, one by one: success rate of the cloned policy per configuration (no PPO).

Each trial is an ordinary ``evovla train`` run with ``total_steps = 0`` (BC, then the final
evaluation on the 50 held-out seeds) of the ``bc_ppo`` baseline (``evovla_obs``: the ``evovla``
one, whose policy also sees the SAR tracker's stage and the LHM memory), DAgger off, plus the
overrides that name the lever; the bundle is then also evaluated with the other executor
(first action / temporal ensemble), on the same seeds. A
trial's result (SR with its 95% interval for both executors, per-stage pass rates, wall time
per phase, DAgger rounds) is written to ``<results>/<task>/<trial>.json`` as soon as it
finishes; a rerun skips finished trials, so the study resumes where it stopped. The table at the end
reads every finished trial of the task.

    python bench/bc_levers.py --task stack --trials bc demos50 dagger --results results/bc_levers
    python bench/bc_levers.py --list          # the trials and their overrides
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from evovla_sb3.evaluation.checkpoint import evaluate_bundle
from evovla_sb3.training.config import config_from_dict
from evovla_sb3.training.pipeline import run_training

# DAgger off and the first-action executor unless a trial says otherwise: the settings the
# trials were measured under (TrainConfig now defaults to 4 DAgger rounds and the ensemble)
BASE = {
    "baseline": "bc_ppo",
    "total_steps": 0,
    "eval_episodes": 50,
    "bc_eval_episodes": 50,
    "dagger_rounds": 0,
    "executor": "first",
    "dagger_executor": "first",
}
# (a trial may override the baseline: evovla_obs clones onto the evovla policy's observation)
DAGGER = {"dagger_rounds": 3, "dagger_episodes": 12, "dagger_epochs": 8, "dagger_beta_decay": 0.5}
EVOVLA = {"baseline": "evovla", "demos": 50}  # the evovla baseline's observation
PRIVILEGED = {"demos": 50, "privileged": True, "bc_epochs": 60}
#: name -> (what it tests, overrides on BASE)
TRIALS: dict[str, tuple[str, dict]] = {
    "bc": ("the first version's BC: 20 demos, 20 epochs", {"demos": 20, "bc_epochs": 20}),
    "demos50": ("50 demonstrations", {"demos": 50, "bc_epochs": 20}),
    "epochs60": ("50 demos, 60 epochs (longer BC)", {"demos": 50, "bc_epochs": 60}),
    "shift4": ("50 demos, random-shift augmentation 4 px", {"demos": 50, "bc_shift": 4}),
    "dagger": ("50 demos + DAgger 3 x 12 episodes", {"demos": 50, **DAGGER}),
    "dagger_shift4": ("DAgger + random shift 4 px", {"demos": 50, "bc_shift": 4, **DAGGER}),
    "dagger_px96": ("DAgger at 96 px", {"demos": 50, "image_size": 96, **DAGGER}),
    "evovla_obs": (
        "50 demos, the evovla baseline's observation (+ SAR stage, LHM memory, instruction)",
        EVOVLA,
    ),
    "evovla_obs_pose": (
        "evovla_obs, the policy reading proprio's pose only (no velocities)",
        {**EVOVLA, "policy_velocities": False},
    ),
    "evovla_obs_epochs60": ("evovla_obs with 60 BC epochs", {**EVOVLA, "bc_epochs": 60}),
    "evovla_obs_epochs40": ("evovla_obs with 40 BC epochs", {**EVOVLA, "bc_epochs": 40}),
    "evovla_obs_px96": (
        "evovla_obs at 96 px (about 7 mm per pixel in the third-person view)",
        {**EVOVLA, "image_size": 96},
    ),
    "evovla_obs_px96_epochs60": (
        "evovla_obs at 96 px with 60 BC epochs",
        {**EVOVLA, "image_size": 96, "bc_epochs": 60},
    ),
    "evovla_obs_dagger": ("evovla_obs + DAgger 3 x 12", {**EVOVLA, **DAGGER}),
    "evovla_obs_px96_dagger": (
        "evovla_obs at 96 px + DAgger 3 x 12",
        {**EVOVLA, "image_size": 96, **DAGGER},
    ),
    "evovla_obs_dagger5": (
        "evovla_obs + DAgger 5 x 12",
        {**EVOVLA, **DAGGER, "dagger_rounds": 5},
    ),
    "evovla_obs_dagger4_beta05": (
        "evovla_obs + DAgger 4 x 12, the expert acting in half the steps of every round",
        {**EVOVLA, **DAGGER, "dagger_rounds": 4, "dagger_beta_decay": 1.0},
    ),
    "evovla_obs_dagger4_beta05_epochs4": (
        "evovla_obs_dagger4_beta05 with 4 BC epochs per refit (the BC phase within 12 minutes)",
        {**EVOVLA, **DAGGER, "dagger_rounds": 4, "dagger_beta_decay": 1.0, "dagger_epochs": 4},
    ),
    "evovla_obs_dagger_ensemble": (
        "evovla_obs + DAgger 3 x 12 rolled out by the temporal ensemble",
        {**EVOVLA, **DAGGER, "executor": "ensemble", "dagger_executor": "ensemble"},
    ),
    "evovla_obs_small": (
        "evovla_obs with 20 demos and 20 evaluation episodes (Block Bridge within a session)",
        {**EVOVLA, "demos": 20, "eval_episodes": 20, "bc_eval_episodes": 20},
    ),
    "privileged": ("privileged state (proprio + object poses), MLP", PRIVILEGED),
    "privileged_epochs150": ("privileged with 150 BC epochs", {**PRIVILEGED, "bc_epochs": 150}),
    "privileged_epochs300": ("privileged with 300 BC epochs", {**PRIVILEGED, "bc_epochs": 300}),
    "privileged_demos100": ("privileged with 100 demos", {**PRIVILEGED, "demos": 100}),
    "privileged_demos100_epochs150": (
        "privileged with 100 demos and 150 BC epochs",
        {**PRIVILEGED, "demos": 100, "bc_epochs": 150},
    ),
    "privileged_vel": (
        "privileged, the policy reading proprio's velocities too",
        {**PRIVILEGED, "policy_velocities": True},
    ),
    "privileged_dagger": (
        "privileged state + DAgger 3 x 12",
        {**PRIVILEGED, **DAGGER, "dagger_epochs": 20},
    ),
    "privileged_epochs150_dagger": (
        "privileged, 150 BC epochs + DAgger 3 x 12",
        {**PRIVILEGED, "bc_epochs": 150, **DAGGER, "dagger_epochs": 20},
    ),
    "privileged_epochs150_dagger_ensemble": (
        "privileged, 150 BC epochs + DAgger 3 x 12 rolled out by the temporal ensemble",
        {
            **PRIVILEGED,
            "bc_epochs": 150,
            **DAGGER,
            "dagger_epochs": 20,
            "executor": "ensemble",
            "dagger_executor": "ensemble",
        },
    ),
}


def run_trial(task: str, name: str, results: Path, runs: Path, cache: Path, console) -> dict:
    path = results / task / f"{name}.json"
    if path.exists():
        return json.loads(path.read_text())
    what, overrides = TRIALS[name]
    config = config_from_dict({**BASE, **overrides, "task": task})
    out = runs / task / name
    t0 = time.perf_counter()
    report = run_training(config, out, cache=cache, console=console)
    wall = time.perf_counter() - t0
    # both executors on the same held-out seeds; the run's own final evaluation is one of them
    evals = {config.executor: report["final"]}
    for executor in ("first", "ensemble"):
        if executor not in evals:
            evals[executor] = evaluate_bundle(
                out / "final", task, config.eval_episodes, _eval_seed(config), executor=executor
            )[0]
    final, ensemble = evals["first"], evals["ensemble"]
    row = {
        "task": task,
        "trial": name,
        "what": what,
        "overrides": overrides,
        "success_rate": final["success_rate"],
        "success_rate_ci95": final["success_rate_ci95"],
        "stage_progress": final["stage_progress"],
        "ensemble_success_rate": ensemble["success_rate"],
        "ensemble_success_rate_ci95": ensemble["success_rate_ci95"],
        "ensemble_stage_progress": ensemble["stage_progress"],
        "episodes": final["episodes"],
        "wall_time_s": report["wall_time_s"],
        "trial_wall_s": round(wall, 1),
        "dagger": report["bc"].get("dagger", []),
        "bc_samples": report["bc"].get("samples"),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(row, indent=1) + "\n")
    return row


def _eval_seed(config) -> int:
    from evovla_sb3.evaluation.checkpoint import EVAL_SEED_OFFSET

    return config.seed + EVAL_SEED_OFFSET


def _first_failure(progress) -> str:
    """The first stage that fewer than half of the episodes passed."""
    for k, p in enumerate(progress or []):
        if p < 0.5:
            return f"stage {k} ({p:.2f})"
    return "-"


def table(task: str, results: Path) -> Table:
    out = Table(title=f"BC levers on {task}: 50 held-out episodes each (no PPO)")
    for col in ("trial", "what", "SR first [95%]", "SR ensemble [95%]", "fails at", "BC s"):
        out.add_column(col, justify="right" if col.startswith(("SR", "BC")) else "left")
    for path in sorted((results / task).glob("*.json")):
        r = json.loads(path.read_text())
        lo, hi = r["success_rate_ci95"]
        elo, ehi = r["ensemble_success_rate_ci95"]
        out.add_row(
            r["trial"],
            r["what"],
            f"{r['success_rate']:.0%} [{lo:.0%}, {hi:.0%}]",
            f"{r['ensemble_success_rate']:.0%} [{elo:.0%}, {ehi:.0%}]",
            _first_failure(r["stage_progress"]),
            f"{r['wall_time_s']['bc']:.0f}",
        )
    return out


def markdown(results: Path) -> str:
    """Every finished trial of every task as a Markdown table (for docs/training.md)."""
    lines = [
        "| task | trial | what | SR first action [95%] | SR temporal ensemble [95%] "
        "| first stage < 0.5 (first / ensemble) | BC s |",
        "|---|---|---|---|---|---|---|",
    ]
    for path in sorted(results.glob("*/*.json")):
        r = json.loads(path.read_text())
        lo, hi = r["success_rate_ci95"]
        elo, ehi = r["ensemble_success_rate_ci95"]
        lines.append(
            f"| {r['task']} | `{r['trial']}` | {r['what']} "
            f"| {r['success_rate']:.0%} [{lo:.0%}, {hi:.0%}] "
            f"| {r['ensemble_success_rate']:.0%} [{elo:.0%}, {ehi:.0%}] "
            f"| {_first_failure(r['stage_progress'])} / "
            f"{_first_failure(r['ensemble_stage_progress'])} | {r['wall_time_s']['bc']:.0f} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="stack")
    parser.add_argument("--trials", nargs="+", default=list(TRIALS), choices=list(TRIALS))
    parser.add_argument("--results", type=Path, default=Path("results/bc_levers"))
    parser.add_argument("--runs", type=Path, default=Path("runs/bc_levers"))
    parser.add_argument("--cache", type=Path, default=None)
    parser.add_argument("--list", action="store_true", help="print the trials and exit")
    parser.add_argument("--markdown", action="store_true", help="print the results as Markdown")
    args = parser.parse_args()
    console = Console(stderr=True)
    if args.markdown:
        print(markdown(args.results))
        return
    if args.list:
        for name, (what, overrides) in TRIALS.items():
            console.print(f"{name}: {what} {overrides}")
        return
    for name in args.trials:
        row = run_trial(args.task, name, args.results, args.runs, args.cache, console)
        console.print(
            f"{name}: SR {row['success_rate']:.0%} (ensemble {row['ensemble_success_rate']:.0%})"
        )
    Console().print(table(args.task, args.results))


if __name__ == "__main__":
    main()
