"""``evovla calibrate``: train the compact evaluator for a task's stage dictionary."""

from __future__ import annotations

import json
import warnings
from enum import Enum
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from evovla_sb3.cli.demos import SKIP_CORRUPT_HELP
from evovla_sb3.cli.output import fail, warning_lines
from evovla_sb3.data.demos import DemosWarning
from evovla_sb3.envs import TASKS
from evovla_sb3.errors import EvoVLAError

TaskName = Enum("TaskName", {name: name for name in TASKS}, type=str)


class CalibrateInputError(EvoVLAError, ValueError):
    """Inputs of ``evovla calibrate`` that do not fit together."""


def validate_inputs(task: str, demos: Path, dictionary_file: Path, out: Path):
    """Check everything calibration needs before any work; returns (manifest, dictionary)."""
    from evovla_sb3.data.demos import read_manifest
    from evovla_sb3.stages.dictionary import load_dictionary

    manifest = read_manifest(demos)  # DemosError: missing, not a folder, unfinished
    if manifest.task != task:
        raise CalibrateInputError(
            f"{demos} holds demonstrations of {manifest.task!r}, not {task!r}; pass "
            f"--task {manifest.task} or another --demos folder"
        )
    dictionary = load_dictionary(dictionary_file)  # StageDictionaryError names file and field
    if dictionary.task_name != task:
        raise CalibrateInputError(
            f"{dictionary_file} is a dictionary for {dictionary.task_name!r}, not {task!r}; "
            f"pass the {task} dictionary (e.g. evovla_sb3/stages/dictionaries/{task}.json)"
        )
    if dictionary.events is None:
        raise CalibrateInputError(
            f"{dictionary_file} has no 'events' labels, so new demonstrations cannot be "
            "segmented into its stages; discover it with `evovla stages discover --backend "
            "offline` or add one event label per stage"
        )
    if len(dictionary.events) != dictionary.num_stages:
        raise CalibrateInputError(
            f"{dictionary_file} has {dictionary.num_stages} stages but {len(dictionary.events)} "
            "event labels; give exactly one 'events' entry per stage"
        )
    if out.exists() and out.is_dir():
        raise CalibrateInputError(
            f"--out {out} is a folder; pass a file path such as {out}/{task}.pt"
        )
    return manifest, dictionary


def _table(report: dict) -> Table:
    fig = report["heldout"]
    table = Table(
        title=f"evovla calibrate: {report['task']} (held-out demos {report['heldout_demos']})"
    )
    table.add_column("figure")
    table.add_column("value", justify="right")
    rows = [
        ("stages (chance 1/K)", f"{report['num_stages']} ({fig['chance']:.3f})"),
        ("top-1 stage on completion frames", fig.get("top1_completion")),
        ("segment k: u_k > 0.7", fig.get("own_above")),
        ("segment k: u_(k+1) > 0.7", fig.get("next_above")),
        ("other segments: u_k > 0.7", fig.get("other_above")),
        ("near miss: s_h > s+", fig.get("near_miss_pos_vs_hn")),
        ("near miss: u_k < 0.5", fig.get("near_miss_below")),
        ("seconds", report["seconds"]),
    ]
    for name, value in rows:
        table.add_row(
            name, value if isinstance(value, str) else f"{value:.3f}" if value is not None else "-"
        )
    return table


def calibrate_command(
    demos: Annotated[Path, typer.Option(help="Demonstration folder (`evovla demos collect`).")],
    dictionary: Annotated[Path, typer.Option(help="Stage dictionary JSON (with event labels).")],
    out: Annotated[Path, typer.Option(help="Checkpoint file to write (atomically).")],
    epochs: Annotated[
        int | None,
        typer.Option(
            min=1,
            max=1000,
            help="Training epochs (default 12; for a gym env's folder raised to 600 optimizer "
            "steps, which small folders need).",
        ),
    ] = None,
    seed: Annotated[int, typer.Option(min=0, help="Seeds split, init, batches, near misses.")] = 0,
    hard_negatives: Annotated[
        bool,
        typer.Option(
            "--hard-negatives/--no-hard-negatives",
            help="--no-hard-negatives: the ablation (no near-miss frames, no hard-negative text).",
        ),
    ] = True,
    json_out: Annotated[
        bool, typer.Option("--json", help="Print one JSON line with the held-out figures last.")
    ] = False,
    task: Annotated[
        TaskName | None,
        typer.Option(help="Discoverse-L task (not for folders of `evovla demos collect --env`)."),
    ] = None,
    negatives: Annotated[
        Path | None,
        typer.Option(
            help="With a gym env's folder: a folder of rollouts that complete no stage (e.g. "
            "`demos collect --env ID --policy evovla_sb3.data.env_demos:uniform_random`)."
        ),
    ] = None,
    skip_corrupt: Annotated[bool, typer.Option("--skip-corrupt", help=SKIP_CORRUPT_HELP)] = False,
) -> None:
    """Train the compact evaluator on DEMOS labelled by DICTIONARY's discovered segmentation.

    Adds near-miss frames from scripted perturbations of the expert (hover, open early, wrong
    object) as hard negatives, holds out 20% of the demonstrations, and reports on them.

    A folder of any gym env (`evovla demos collect --env`) needs no --task: its frames are
    segmented by the dictionary's pose events, and no near misses are rendered (docs/any_env.md).

    The training state is committed to CKPT.partial after every epoch: rerunning the same
    command after a kill continues after the last committed epoch (the file is removed once the
    checkpoint is written).

    Exit 0 when the checkpoint is written, 2 on bad input (missing folder or dictionary, task
    mismatch, dictionary without one event label per stage, demonstrations that differ from
    their checksums without --skip-corrupt).
    """
    from evovla_sb3.data.demos import DemosError, load_demos, read_manifest
    from evovla_sb3.rewards.calibration import CalibrationConfig, calibrate
    from evovla_sb3.rewards.calibration_state import partial_path
    from evovla_sb3.stages.dictionary import StageDictionaryError

    console = Console(stderr=True)
    try:
        name = task.value if task is not None else read_manifest(demos).task
        manifest, stage_dict = validate_inputs(name, demos, dictionary, out)
        if task is None and manifest.kind != "env":
            raise CalibrateInputError(f"{demos} holds the task {name!r}: pass --task {name}")
    except (DemosError, StageDictionaryError, CalibrateInputError) as err:
        raise fail(console, err) from err
    config = CalibrationConfig(epochs=epochs or 12, seed=seed, hard_negatives=hard_negatives)
    partial = partial_path(out)  # the epochs committed so far: a killed run's rerun continues
    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
    )
    try:
        with warnings.catch_warnings(), warning_lines(console, DemosWarning):
            warnings.filterwarnings("ignore", category=UserWarning, module=r"minari(\.|$)")
            if manifest.kind == "env":
                from evovla_sb3.data.env_demos import load_env_demos

                loaded = load_env_demos(demos, skip_corrupt=skip_corrupt)
                negative = (
                    load_env_demos(negatives, manifest.task, skip_corrupt) if negatives else []
                )
            else:
                loaded = load_demos(demos, skip_corrupt)
    except DemosError as err:
        raise fail(console, err) from err
    with Progress(*columns, console=console) as progress:
        if manifest.kind == "env":
            from evovla_sb3.rewards.env_calibration import MIN_OPTIMIZER_STEPS, calibrate_env

            try:
                floor = MIN_OPTIMIZER_STEPS if epochs is None else 0  # given epochs are kept
                evaluator, report = calibrate_env(
                    loaded, stage_dict, config, progress, floor, negative, partial
                )
            except ValueError as err:
                raise fail(console, err) from err
        else:
            evaluator, report = calibrate(
                name,
                loaded,
                stage_dict,
                config,
                image_size=manifest.image_size,
                progress=progress,
                epoch_state=partial,
            )
    evaluator.metadata["demos_dir"] = str(demos)
    evaluator.metadata["dataset_id"] = manifest.dataset_id
    evaluator.save(out)
    partial.unlink(missing_ok=True)  # after the checkpoint's commit: a kill between redoes none
    if report["resumed_at_epoch"]:
        console.print(
            f"continued from {partial}: {report['resumed_at_epoch']} epoch(s) were committed "
            "by an interrupted run",
            markup=False,
            highlight=False,
        )
    console.print(_table(report))
    console.print(f"wrote {out}", markup=False, highlight=False)
    if json_out:
        result = {
            "out": str(out),
            "task": name,
            "num_stages": report["num_stages"],
            "demos": report["demos"],
            "heldout_demos": report["heldout_demos"],
            "hard_negatives": hard_negatives,
            "epochs": report["config"]["epochs"],
            "seed": seed,
            "seconds": report["seconds"],
            "resumed_at_epoch": report["resumed_at_epoch"],
            **report["heldout"],
        }
        typer.echo(json.dumps(result))
