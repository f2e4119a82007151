"""``evovla stages``: work with stage dictionaries (``check`` runs the paper's QC filters)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from evovla_sb3.stages.dictionary import StageDictionaryError, load_dictionary
from evovla_sb3.stages.qc import MIN_STAGE_LENGTH, check_dictionary

app = typer.Typer(
    help="Stage dictionaries: check them against the paper's QC filters.",
    no_args_is_help=True,
)


@app.callback()
def _group() -> None:
    """Stage dictionaries: check them against the paper's QC filters."""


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
        console.print(str(err), markup=False)
        raise typer.Exit(2) from err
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
