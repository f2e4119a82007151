"""``evovla stages``: work with stage dictionaries (``check`` runs the paper's QC filters)."""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from evovla_sb3.cli.demos import SKIP_CORRUPT_HELP
from evovla_sb3.cli.output import fail, warning_lines
from evovla_sb3.data.demos import DemosWarning
from evovla_sb3.envs import TASKS
from evovla_sb3.errors import EvoVLAError
from evovla_sb3.stages.dictionary import StageDictionaryError, load_dictionary
from evovla_sb3.stages.pipeline import (
    BACKENDS,
    DISCOVERY_DEMOS,
    discover_env_folder,
    discover_folder,
    recall_folder,
    regenerate_shipped,
)
from evovla_sb3.stages.qc import MIN_STAGE_LENGTH, check_dictionary

app = typer.Typer(
    help="Stage dictionaries: discover, check (QC), measure recall, regenerate the shipped ones.",
    no_args_is_help=True,
)

TaskName = Enum("TaskName", {name: name for name in TASKS}, type=str)
Backend = Enum("Backend", {name: name for name in BACKENDS}, type=str)


@app.callback()
def _group() -> None:
    """Stage dictionaries: discover, check (QC), measure recall, regenerate the shipped ones."""


@app.command("check")
def check_command(
    file: Annotated[Path, typer.Argument(help="Stage dictionary JSON file.", dir_okay=False)],
    min_stage_length: Annotated[
        int,
        typer.Option(
            "--min-stage-length", min=1, help="Shortest allowed stage, in frames, per demo."
        ),
    ] = MIN_STAGE_LENGTH,
    json_out: Annotated[
        bool, typer.Option("--json", help="Print one JSON line with the results on stdout.")
    ] = False,
) -> None:
    """Run the paper's four QC filters on the stage dictionary FILE.

    Filters: mutual exclusivity, minimum stage length, appearance words, completeness.

    Exit 0 when clean, 1 when there are problems, 2 when FILE cannot be read or breaks the schema.

    Problems go one per line to stdout (to stderr with --json: stdout holds only the JSON line).
    """
    console = Console(stderr=True, highlight=False, soft_wrap=True)
    try:
        dictionary = load_dictionary(file)
    except StageDictionaryError as err:
        raise fail(console, err) from err
    problems = check_dictionary(dictionary, min_stage_length=min_stage_length)
    for problem in problems:
        if json_out:
            console.print(f"{file}: {problem}", markup=False)
        else:
            typer.echo(f"{file}: {problem}")
    num = dictionary.num_stages
    if problems:
        stages = {p.stage for p in problems if p.stage is not None}
        console.print(
            f"{file}: {len(problems)} problem(s) in {len(stages)} of {num} stages", markup=False
        )
    else:
        console.print(f"{file}: clean ({num} stages)", markup=False)
    if json_out:
        out = {
            "file": str(file),
            "num_stages": num,
            "clean": not problems,
            "problems": [p.to_json() for p in problems],
        }
        typer.echo(json.dumps(out))
    if problems:
        raise typer.Exit(1)


@app.command("discover")
def discover_command(
    demos: Annotated[Path, typer.Option(help="Demonstration folder (evovla demos collect).")],
    out: Annotated[Path, typer.Option(help="Stage dictionary JSON to write.", dir_okay=False)],
    backend: Annotated[
        Backend, typer.Option(help="offline: physical events, no network; gemini: the paper's.")
    ] = Backend.offline,
    num_videos: Annotated[
        int, typer.Option(min=1, help="Videos sent to Gemini (gemini backend).")
    ] = DISCOVERY_DEMOS,
    json_out: Annotated[
        bool, typer.Option("--json", help="Print one JSON line on stdout.")
    ] = False,
    task: Annotated[
        TaskName | None,
        typer.Option(help="Discoverse-L task of the demonstrations (not for --env folders)."),
    ] = None,
    skip_corrupt: Annotated[bool, typer.Option("--skip-corrupt", help=SKIP_CORRUPT_HELP)] = False,
) -> None:
    """Discover the stage dictionary from the demonstrations in DEMOS and QC it.

    A built-in task's folder needs --task; a folder of any gym env (`evovla demos collect
    --env`) needs none: its stages come from the recorded poses (offline backend only).

    Exit 0 when the written dictionary is QC-clean, 1 when it has QC problems (listed on stderr),
    2 on bad input (missing folder, wrong task, no API key for gemini, files that differ from
    their checksums without --skip-corrupt).
    """
    console = Console(stderr=True, highlight=False, soft_wrap=True)
    try:
        with warning_lines(console, DemosWarning):
            if task is None:
                dictionary = discover_env_folder(demos, backend.value, skip_corrupt)
            else:
                dictionary = discover_folder(
                    task.value, demos, backend.value, num_videos, skip_corrupt=skip_corrupt
                )
    except (EvoVLAError, ValueError) as err:
        raise fail(console, err) from err
    dictionary.save(out)
    problems = check_dictionary(dictionary)
    for problem in problems:
        console.print(f"{out}: {problem}", markup=False)
    console.print(
        f"{out}: {dictionary.num_stages} stages from {len(dictionary.boundaries) or 'the'} "
        f"demonstrations ({backend.value}); QC {'clean' if not problems else 'FAILED'}"
    )
    if json_out:
        typer.echo(
            json.dumps(
                {
                    "out": str(out),
                    "task": dictionary.task_name,
                    "backend": backend.value,
                    "num_stages": dictionary.num_stages,
                    "qc_clean": not problems,
                    "problems": [p.to_json() for p in problems],
                }
            )
        )
    if problems:
        raise typer.Exit(1)


@app.command("recall")
def recall_command(
    task: Annotated[TaskName, typer.Option(help="Discoverse-L task of the demonstrations.")],
    dictionary: Annotated[Path, typer.Option(help="Stage dictionary JSON.", dir_okay=False)],
    demos: Annotated[Path, typer.Option(help="Demonstration folder with eval_only/ truth.")],
    json_out: Annotated[
        bool, typer.Option("--json", help="Print one JSON line on stdout.")
    ] = False,
    skip_corrupt: Annotated[bool, typer.Option("--skip-corrupt", help=SKIP_CORRUPT_HELP)] = False,
) -> None:
    """Recall and precision of DICTIONARY's stages against the ground truth of DEMOS.

    One-to-one matching (Hungarian) of stage segments at temporal IoU >= 0.5, pooled over
    demonstrations; also prints the discovered-to-ground-truth stage map.
    """
    console = Console(stderr=True, highlight=False, soft_wrap=True)
    try:
        with warning_lines(console, DemosWarning):
            result = recall_folder(task.value, dictionary, demos, skip_corrupt)
    except (EvoVLAError, ValueError) as err:
        raise fail(console, err) from err
    table = Table(title=f"stage recall: {task.value}")
    for column in ("demos", "GT stages", "discovered", "recall", "precision", "matched"):
        table.add_column(column, justify="right")
    table.add_row(
        str(result.demos),
        str(result.num_gt_stages),
        str(result.num_discovered_stages),
        f"{result.recall:.3f}",
        f"{result.precision:.3f}",
        f"{result.matched}/{result.gt_segments}",
    )
    console.print(table)
    if result.unmatched_gt:
        console.print(
            "unmatched ground-truth stages (count): "
            + ", ".join(f"{k} ({v})" for k, v in list(result.unmatched_gt.items())[:10]),
            markup=False,
        )
    if json_out:
        typer.echo(
            json.dumps(
                {
                    "task": task.value,
                    "dictionary": str(dictionary),
                    "demos_dir": str(demos),
                    **result.to_json(),
                }
            )
        )


@app.command("ship")
def ship_command(
    work: Annotated[Path, typer.Option(help="Folder for the discovery demonstrations.")],
    episodes: Annotated[int, typer.Option(min=1, help="Demonstrations per task.")] = (
        DISCOVERY_DEMOS
    ),
) -> None:
    """Regenerate the package's shipped dictionaries: collect, discover offline, QC, write."""
    console = Console(stderr=True, highlight=False, soft_wrap=True)
    try:
        written = regenerate_shipped(work, episodes=episodes, console=console)
    except (EvoVLAError, ValueError) as err:
        raise fail(console, err, 1) from err
    for task, path in written.items():
        console.print(f"{task}: {path}")
