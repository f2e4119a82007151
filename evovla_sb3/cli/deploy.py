"""``evovla deploy``: a checkpoint on a robot under the safety monitor; ``--finetune-steps``: the
unseen-task protocol (demos, dictionary, evaluator, BC, PPO on the robot)."""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from evovla_sb3.cli.bundle import TRUST_PICKLE_HELP, trust_warnings
from evovla_sb3.cli.output import fail
from evovla_sb3.envs import TASKS
from evovla_sb3.errors import EvoVLAError

TaskName = Enum("TaskName", {name: name for name in TASKS}, type=str)


def _rows(label: str, result: dict) -> list[tuple[str, str]]:
    lo, hi = result["success_rate_ci95"]
    hr = result.get("hr")
    rows = [
        (f"{label} SR (95% CI)", f"{result['success_rate']:.1%} [{lo:.1%}, {hi:.1%}]"),
        (f"{label} HR", "undefined" if hr is None else f"{hr:.1%}"),
        (f"{label} stages passed", " ".join(f"{p:.2f}" for p in result["stage_progress"][:8])),
    ]
    if "stop_counts" in result:
        rows.append((f"{label} stops", json.dumps(result["stop_counts"]) or "none"))
        rows.append((f"{label} interventions", json.dumps(result["interventions"])))
    return rows


def _table(title: str, rows: list[tuple[str, str]]) -> Table:
    table = Table(title=title)
    table.add_column("figure")
    table.add_column("value")
    for name, value in rows:
        table.add_row(name, value)
    return table


def deploy_command(
    checkpoint: Annotated[Path, typer.Option(help="Checkpoint bundle (e.g. runs/evovla/final).")],
    task: Annotated[TaskName, typer.Option(help="Task to run (may be one it has not seen).")],
    robot: Annotated[
        str, typer.Option(help="'sim' or 'module:Class' of your Robot subclass.")
    ] = "sim",
    episodes: Annotated[
        int, typer.Option(min=1, help="Episodes to run (and per evaluation).")
    ] = 10,
    finetune_steps: Annotated[
        int,
        typer.Option(min=0, help="PPO steps on the robot after demos/dictionary/evaluator/BC."),
    ] = 0,
    record: Annotated[
        Path | None,
        typer.Option(help="Folder for third-person + wrist videos and interventions.jsonl."),
    ] = None,
    seed: Annotated[int, typer.Option(min=0, help="Episode seed offset (held-out seeds).")] = 0,
    tags: Annotated[
        bool, typer.Option("--tags/--no-tags", help="POE object poses from AprilTags.")
    ] = True,
    occlude_tags_at: Annotated[
        int | None,
        typer.Option(min=0, help="Simulation: block the tag camera from this step on."),
    ] = None,
    safety: Annotated[
        Path | None,
        typer.Option(help="TOML/JSON SafetyLimits: workspace box, step limits, watchdogs."),
    ] = None,
    config: Annotated[
        Path | None, typer.Option("--config", help="TrainConfig file for the fine-tuning run.")
    ] = None,
    demos: Annotated[
        Path | None,
        typer.Option(help="Demonstrations of the task recorded on the robot (Minari layout)."),
    ] = None,
    out: Annotated[
        Path, typer.Option(help="Fine-tuning run folder (bundles, report, plots).")
    ] = Path("runs/deploy"),
    cache: Annotated[
        Path | None, typer.Option(help="Cache for the new task's demos, dictionary, evaluator.")
    ] = None,
    json_out: Annotated[
        bool, typer.Option("--json", help="Print one JSON line with the report last.")
    ] = False,
    trust_pickle: Annotated[bool, typer.Option("--trust-pickle", help=TRUST_PICKLE_HELP)] = False,
) -> None:
    """Deploy a checkpoint to a robot: SR, HR, stops and interventions, optional videos.

    Every action goes through the safety monitor (workspace box, step and joint-speed limits,
    gripper force, stale observations, lost tags, operator stop). With --finetune-steps N it
    runs the unseen-task protocol and reports SR before and after. Exit 0 when done, 2 on bad
    input (not a bundle, unknown robot, an --out that holds a run, a bundle whose files fail
    their SHA-256 or would need unpickling without --trust-pickle), checked before any work.
    """
    from evovla_sb3.deploy.safety import SafetyLimits
    from evovla_sb3.deploy.session import (
        DeploySettings,
        deploy_checkpoint,
        finetune_config,
        finetune_on_robot,
        robot_class,
    )
    from evovla_sb3.training.bundle import BundleError, load_bundle
    from evovla_sb3.training.config import load_config
    from evovla_sb3.training.pipeline import validate_run

    console = Console(stderr=True)
    with trust_warnings(console):  # --trust-pickle's warning: one line
        try:
            limits = SafetyLimits.load(safety) if safety is not None else SafetyLimits()
            settings = DeploySettings(
                robot=robot,
                episodes=episodes,
                seed=seed,
                record=record,
                tags=tags,
                occlude_tags_at=occlude_tags_at,
                limits=limits,
                trust_pickle=trust_pickle,
            )
            bundle = load_bundle(checkpoint, trust_pickle)
            robot_class(robot)
            cfg = None
            if finetune_steps > 0:
                base = load_config(config) if config is not None else None
                cfg = finetune_config(
                    bundle, task.value, finetune_steps, episodes, base, demos, robot
                )
                validate_run(cfg, out, resume=False)
        except EvoVLAError as err:
            raise fail(console, err) from err
        try:
            if finetune_steps > 0:
                result = finetune_on_robot(
                    checkpoint, task.value, finetune_steps, out, settings, cfg, cache, console
                )
                rows = _rows("before", result["before"]) + _rows("after", result["after"])
                rows.append(("fine-tuning wall time", f"{result['training']['wall_s']:.0f} s"))
            else:
                result = deploy_checkpoint(checkpoint, task.value, settings, console)
                rows = _rows("deploy", result)
                rows.append(("videos", str(len(result["videos"]))))
        except BundleError as err:  # a bundle file that changed since it was checked: bad input
            raise fail(console, err) from err
        except EvoVLAError as err:
            raise fail(console, err, 1) from err
        console.print(_table(f"evovla deploy: {task.value} on {robot}", rows))
        if json_out:
            typer.echo(json.dumps(result, default=str))
