"""``evovla train``: the embedded main job (no arguments) or a configured run, resumable."""

from __future__ import annotations

import json
import warnings
from enum import Enum
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from evovla_sb3.cli.bundle import TRUST_PICKLE_HELP, trust_warnings
from evovla_sb3.cli.demos import SKIP_CORRUPT_HELP
from evovla_sb3.cli.output import fail, warning_lines
from evovla_sb3.data.demos import DemosWarning
from evovla_sb3.envs import TASKS
from evovla_sb3.errors import EvoVLAError
from evovla_sb3.training.config import (
    BASELINES,
    TrainConfig,
    apply_overrides,
    config_from_dict,
    load_config,
)

TaskName = Enum("TaskName", {name: name for name in TASKS}, type=str)
BaselineName = Enum("BaselineName", {name: name for name in BASELINES}, type=str)


def build_config(
    config_file: Path | None,
    task: str | None,
    total_steps: int | None,
    seed: int | None,
    baseline: str | None,
    ablations: list[str] | None,
    overrides: list[str] | None = None,
    skip_corrupt: bool = False,
) -> TrainConfig:
    """The run's config: the file's (or the defaults), then the flags, then each ``--set
    KEY=VALUE`` on top, all validated together."""
    data = (
        load_config(config_file).to_dict() if config_file is not None else TrainConfig().to_dict()
    )
    flags = {
        "task": task,
        "total_steps": total_steps,
        "seed": seed,
        "baseline": baseline,
        "ablations": list(ablations) if ablations else None,
        "skip_corrupt": True if skip_corrupt else None,
    }
    data.update({k: v for k, v in flags.items() if v is not None})
    sources = [str(config_file)] if config_file is not None else []
    if any(v is not None for v in flags.values()):
        sources.append("command-line flags")
    if overrides:
        sources.append("--set")
    return config_from_dict(apply_overrides(data, overrides or ()), " + ".join(sources) or None)


def _table(report: dict) -> Table:
    final, eff = report["final"], report["sample_efficiency"]
    table = Table(title=f"evovla train: {report['task']} / {report['baseline']}")
    table.add_column("figure")
    table.add_column("value", justify="right")
    lo, hi = final["success_rate_ci95"]
    bc = report.get("bc_only")
    hr = final["hr"]
    rows = [
        ("steps", str(report["steps"])),
        ("final SR (95% CI)", f"{final['success_rate']:.1%} [{lo:.1%}, {hi:.1%}]"),
        ("final HR", "undefined (no score above theta)" if hr is None else f"{hr:.1%}"),
        ("BC-only SR", "-" if bc is None else f"{bc['success_rate']:.1%}"),
    ]
    paired = report.get("final_vs_bc_only")
    if paired is not None:
        rows.append(
            (
                "final vs BC-only (same seeds)",
                f"+{paired['gained']} / -{paired['lost']} episodes, p = {paired['p_value']:.2g}",
            )
        )
    rows += [
        ("steps to 50% SR", eff["text"]),
    ]
    rows += [(f"time: {k}", f"{v:.1f} s") for k, v in report["wall_time_s"].items()]
    for name, value in rows:
        table.add_row(name, value)
    return table


def train_command(
    task: Annotated[TaskName | None, typer.Option(help="Task (default: the config's).")] = None,
    config: Annotated[
        Path | None, typer.Option("--config", help="TOML or JSON TrainConfig file.")
    ] = None,
    total_steps: Annotated[
        int | None, typer.Option(min=0, help="PPO environment steps (all envs).")
    ] = None,
    seed: Annotated[int | None, typer.Option(min=0, help="Seeds every part of the run.")] = None,
    out: Annotated[
        Path, typer.Option(help="Run folder: checkpoints/, final/, tb/, report.json, PNGs.")
    ] = Path("runs/evovla"),
    resume: Annotated[
        bool, typer.Option("--resume", help="Continue from the latest bundle in --out.")
    ] = False,
    trust_pickle: Annotated[
        bool, typer.Option("--trust-pickle", help=f"--resume: {TRUST_PICKLE_HELP}")
    ] = False,
    baseline: Annotated[
        BaselineName | None, typer.Option(help="evovla, bc_ppo or ppo (default: the config's).")
    ] = None,
    ablation: Annotated[
        list[str] | None,
        typer.Option(help="Shaping ablation (repeatable): no_hard_negatives, no_smoothing, ..."),
    ] = None,
    cache: Annotated[
        Path | None,
        typer.Option(help="Cache of demos / dictionary / evaluator ($EVOVLA_CACHE, ~/.cache)."),
    ] = None,
    json_out: Annotated[
        bool, typer.Option("--json", help="Print one JSON line with the report's figures last.")
    ] = False,
    overrides: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            metavar="KEY=VALUE",
            help="Override any config field (repeatable; dotted for [ppo]: ppo.learning_rate=3e-4;"
            " values as JSON, else a string).",
        ),
    ] = None,
    track: Annotated[
        str,
        typer.Option(
            help="Experiment tracker next to TensorBoard: none or wandb (the [track] extra; "
            "offline unless WANDB_MODE=online)."
        ),
    ] = "none",
    print_config: Annotated[
        bool,
        typer.Option(
            "--print-config", help="Print the resolved config as JSON (a valid --config) and exit."
        ),
    ] = False,
    env: Annotated[
        str | None,
        typer.Option(
            help="Any gymnasium id with a registered EnvAdapter (module:ID imports module): "
            "SB3 PPO on it instead of a built-in task (docs/any_env.md)."
        ),
    ] = None,
    dictionary: Annotated[
        Path | None,
        typer.Option(
            help="With --env: stage dictionary (evovla stages discover --env).", dir_okay=False
        ),
    ] = None,
    evaluator: Annotated[
        Path | None,
        typer.Option(
            help="With --env: compact evaluator (evovla calibrate --env).", dir_okay=False
        ),
    ] = None,
    shaped: Annotated[
        bool | None,
        typer.Option(
            "--shaped/--no-shaped",
            help="With --env: add the EvoVLA shaping (default: when both files are given).",
        ),
    ] = None,
    skip_corrupt: Annotated[
        bool,
        typer.Option(
            "--skip-corrupt",
            help=f"{SKIP_CORRUPT_HELP} Sets the config's skip_corrupt (demos_dir or the cache).",
        ),
    ] = False,
) -> None:
    """Train a policy: demos, stage dictionary, evaluator (cached), BC warm start, PPO, report.

    With no arguments it runs the embedded main job (TrainConfig defaults: Stack, ~30
    CPU-minutes on 2 cores). Exit 0 when the report is written, 2 on bad input (unknown config key,
    out-of-range value, a --resume checkpoint of another task or policy shape, or one that
    would need unpickling without --trust-pickle, a missing demos folder or one whose files differ
    from their checksums without --skip-corrupt), checked before any work.
    """
    if env is not None:
        from evovla_sb3.cli.train_env import build_env_config, run_env_training

        if (
            task is not None
            or baseline is not None
            or ablation
            or resume
            or track != "none"
            or skip_corrupt
        ):
            raise typer.BadParameter(
                "--task, --baseline, --ablation, --resume, --track and --skip-corrupt are for "
                "the built-in tasks; with --env give --dictionary, --evaluator, --set",
                param_hint="--env",
            )
        try:
            cfg = build_env_config(
                env, config, dictionary, evaluator, shaped, total_steps, seed, overrides
            )
        except EvoVLAError as err:
            raise fail(Console(stderr=True), err) from err
        out = out if out != Path("runs/evovla") else Path("runs") / "env"
        run_env_training(cfg, out, json_out, print_config)
        return
    if dictionary is not None or evaluator is not None or shaped is not None:
        raise typer.BadParameter("only with --env", param_hint="--dictionary/--evaluator/--shaped")
    from evovla_sb3.training.bundle import UnsafeBundleWarning
    from evovla_sb3.training.pipeline import run_training, validate_run
    from evovla_sb3.training.tracking import TRACKERS, check_tracker, record_report, tracking

    if track not in TRACKERS:
        raise typer.BadParameter(
            f"{track!r}; choose one of {', '.join(TRACKERS)}", param_hint="--track"
        )

    console = Console(stderr=True)
    try:
        cfg = build_config(
            config,
            None if task is None else task.value,
            total_steps,
            seed,
            None if baseline is None else baseline.value,
            ablation,
            overrides,
            skip_corrupt=skip_corrupt,
        )
        if print_config:
            typer.echo(json.dumps(cfg.to_dict(), indent=1))
            raise typer.Exit(0)
        with trust_warnings(console), warning_lines(console, DemosWarning):
            validate_run(cfg, out, resume, trust_pickle=trust_pickle)  # all, before any work
        check_tracker(track)  # a missing [track] extra
    except EvoVLAError as err:
        raise fail(console, err) from err
    try:
        with tracking(track, cfg, out) as tracker, warning_lines(console, DemosWarning):
            with warnings.catch_warnings():  # shown once, by validate_run
                warnings.simplefilter("ignore", UnsafeBundleWarning)
                report = run_training(cfg, out, cache, resume, console, trust_pickle=trust_pickle)
            record_report(tracker, report)
    except EvoVLAError as err:  # the run itself failed
        raise fail(console, err, 1) from err
    console.print(_table(report))
    for warning in report.get("reward_warnings", []):  # a term that dominates by accident
        console.print(f"warning: {warning['text']}", markup=False, highlight=False)
    console.print(f"report: {out / 'report.json'}; bundle: {report['final_bundle']}")
    if json_out:
        keys = ("task", "baseline", "steps", "final", "bc_only", "sample_efficiency")
        result = {k: report[k] for k in keys}
        result.update(
            out=str(out),
            final_bundle=report["final_bundle"],
            wall_time_s=report["wall_time_s"],
            config=cfg.to_dict(),
        )
        typer.echo(json.dumps(result))
