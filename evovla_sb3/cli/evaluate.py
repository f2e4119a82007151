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

from evovla_sb3.envs import TASKS
from evovla_sb3.evaluation.policies import POLICIES
from evovla_sb3.evaluation.runner import EvalSummary, evaluate

TaskName = Enum("TaskName", {name: name for name in TASKS}, type=str)
PolicyName = Enum("PolicyName", {name: name for name in POLICIES}, type=str)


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
    policy: Annotated[PolicyName, typer.Option(help="Policy to evaluate.")] = PolicyName.expert,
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
) -> None:
    """Roll out POLICY on TASK for EPISODES seeded episodes; print a summary table to stderr."""
    console = Console(stderr=True)
    summary = evaluate(task.value, policy.value, episodes, seed, video_dir=video, console=console)
    console.print(_summary_table(summary))
    if summary.videos:
        console.print(f"videos: {video}")
    if json_out:
        typer.echo(json.dumps(summary.to_json()))
