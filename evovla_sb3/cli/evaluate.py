"""``evovla eval``: run a policy on a Discoverse-L task and report success and stage progress."""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from evovla_sb3.cli.bundle import TRUST_PICKLE_HELP, trust_warnings
from evovla_sb3.cli.output import fail
from evovla_sb3.envs import TASKS
from evovla_sb3.evaluation.policies import POLICIES
from evovla_sb3.evaluation.runner import EvalSummary, evaluate

TaskName = Enum("TaskName", {name: name for name in TASKS}, type=str)


def _summary_table(summary: EvalSummary) -> Table:
    lengths = [e.length for e in summary.episodes]
    stages = [e.stages_completed for e in summary.episodes]
    table = Table(title=f"evovla eval: {summary.task} / {summary.policy}")
    for column in ("episodes", "success rate", "length median [min, max]", "stages completed"):
        table.add_column(column, justify="right")
    table.add_row(
        str(len(lengths)),
        f"{summary.success_rate:.1%}",
        f"{np.median(lengths):.0f} [{min(lengths)}, {max(lengths)}]",
        f"{np.mean(stages):.1f} / {summary.num_stages}",
    )
    return table


def eval_command(
    task: Annotated[TaskName, typer.Option(help="Discoverse-L task.")],
    policy: Annotated[
        str,
        typer.Option(
            help=f"Reference policy ({', '.join(POLICIES)}) or a checkpoint bundle folder "
            "written by `evovla train` (e.g. OUT/final)."
        ),
    ] = "expert",
    episodes: Annotated[int, typer.Option(min=1, help="Number of episodes.")] = 10,
    seed: Annotated[int, typer.Option(min=0, help="Episode i uses seed SEED + i.")] = 0,
    json_out: Annotated[
        bool, typer.Option("--json", help="Print one JSON line with the results last on stdout.")
    ] = False,
    video: Annotated[
        Path | None,
        typer.Option(
            help="Folder for MP4s of both cameras, one pair per episode.", file_okay=False
        ),
    ] = None,
    executor: Annotated[
        str | None,
        typer.Option(
            help="Checkpoint bundles: execute the action chunk's temporal ensemble ('ensemble') "
            "or its first action ('first'); default: the one the bundle was trained with."
        ),
    ] = None,
    trust_pickle: Annotated[
        bool, typer.Option("--trust-pickle", help=f"Checkpoint bundles: {TRUST_PICKLE_HELP}")
    ] = False,
) -> None:
    """Roll out POLICY on TASK for EPISODES seeded episodes; print a summary table to stderr.

    With a checkpoint bundle as POLICY: rebuilds its env, shaping and normalization and reports
    SR with a 95% interval, the Hallucination Rate (through the IoU stage map), per-stage
    progress and the training run's sample efficiency. Exit 2 on bad input (an unknown policy,
    a folder that is not a bundle, a bundle of another task, a bundle whose files fail their
    SHA-256 or would need unpickling without --trust-pickle).
    """
    console = Console(stderr=True)
    from evovla_sb3.evaluation.executors import EXECUTORS

    if executor is not None and executor not in EXECUTORS:
        raise typer.BadParameter(
            f"{executor!r} is not an executor; choose one of {', '.join(EXECUTORS)}",
            param_hint="--executor",
        )
    if policy not in POLICIES:
        with trust_warnings(console):
            _eval_bundle(
                task.value, Path(policy), episodes, seed, json_out, video, console, executor,
                trust_pickle,
            )  # fmt: skip
        return
    summary = evaluate(task.value, policy, episodes, seed, video_dir=video, console=console)
    console.print(_summary_table(summary))
    if summary.videos:
        console.print(f"videos: {video}")
    if json_out:
        typer.echo(json.dumps(summary.to_json()))


def _bundle_table(out: dict) -> Table:
    table = Table(title=f"evovla eval: {out['task']} / {out['policy']} (step {out['step']})")
    table.add_column("figure")
    table.add_column("value", justify="right")
    lo, hi = out["success_rate_ci95"]
    hr = out["hr"]
    progress = out["stage_progress"]
    rows = [
        ("episodes", str(out["episodes"])),
        ("success rate (95% CI)", f"{out['success_rate']:.1%} [{lo:.1%}, {hi:.1%}]"),
        (
            f"hallucination rate ({out['hr_stage_map']} map)",
            f"undefined ({out['hr_steps']} steps, none above theta)" if hr is None else f"{hr:.1%}",
        ),
        (
            "stages completed (mean)",
            f"{np.mean(out['stages_completed']):.1f} / {out['num_stages']}",
        ),
        ("per-stage progress", " ".join(f"{p:.2f}" for p in progress)),
        ("steps to 50% SR (training)", out["sample_efficiency"]["text"]),
    ]
    for name, value in rows:
        table.add_row(name, value)
    return table


def _eval_bundle(
    task,
    path: Path,
    episodes,
    seed,
    json_out,
    video,
    console: Console,
    executor: str | None = None,
    trust_pickle: bool = False,
) -> None:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    from evovla_sb3.errors import EvoVLAError
    from evovla_sb3.evaluation.checkpoint import evaluate_bundle
    from evovla_sb3.training.bundle import BundleError, load_bundle

    if not path.exists():
        raise fail(
            console,
            f"--policy {path}: neither a reference policy ({', '.join(POLICIES)}) nor an "
            "existing checkpoint bundle folder",
        )
    try:
        bundle = load_bundle(path, trust_pickle)
        if bundle.task != task:
            raise fail(
                console,
                f"{path} is a checkpoint for task {bundle.task!r}, not {task!r}; pass --task "
                f"{bundle.task} or a bundle trained on {task}",
            )
    except EvoVLAError as err:
        raise fail(console, err) from err
    columns = (TextColumn(f"[bold]{task}[/] bundle"), BarColumn(), MofNCompleteColumn())
    with Progress(*columns, TextColumn("SR {task.fields[sr]}"), console=console) as progress:
        bar = progress.add_task("episodes", total=episodes, sr="-")
        try:
            out, _ = evaluate_bundle(
                path,
                task,
                episodes,
                seed,
                on_episode=lambda r: progress.update(bar, advance=1, sr=f"{r.success_rate:.0%}"),
                executor=executor,
                video_dir=video,
                trust_pickle=trust_pickle,
            )
        except BundleError as err:  # a file that changed since it was checked
            raise fail(console, err) from err
    console.print(_bundle_table(out))
    if out["videos"]:
        console.print(f"videos: {video} ({len(out['videos'])} files)")
    if json_out:
        typer.echo(json.dumps(out))
