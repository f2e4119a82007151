"""``evovla compare``: a study of ``evovla train`` trials (methods x seeds x tasks), resumable."""

from __future__ import annotations

import shlex
from enum import Enum
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from evovla_sb3.cli.bundle import TRUST_PICKLE_HELP
from evovla_sb3.cli.output import fail


class Backend(str, Enum):
    ray = "ray"
    local = "local"


def _table(results: dict) -> Table:
    table = Table(title=f"evovla compare: {results['study']} (reference {results['reference']})")
    for name in ("task", "method", "n", "BC-only SR", "final SR [95% CI]", "vs reference"):
        table.add_column(name, justify="left" if name in ("task", "method") else "right")
    for task, block in results["tasks"].items():
        for method, s in block["methods"].items():
            final, bc = s["final_sr"], s["bc_only_sr"]
            ci = final["ci95"]
            paired = block["paired_vs_reference"].get(method)
            table.add_row(
                task,
                method,
                str(s["n"]),
                "-" if bc["mean"] is None else f"{bc['mean']:.1%}",
                f"{final['mean']:.1%}" + ("" if ci is None else f" [{ci[0]:.1%}, {ci[1]:.1%}]"),
                "-" if paired is None else f"{paired['mean']:+.1%} (n={paired['n']})",
            )
    return table


def compare_command(
    spec: Annotated[
        Path | None,
        typer.Argument(help="Study spec (TOML or JSON); optional with --aggregate-only --results."),
    ] = None,
    study_dir: Annotated[
        Path | None,
        typer.Option(help="Study folder: code/, trials/, ray/ (default runs/compare/<name>)."),
    ] = None,
    results: Annotated[
        Path | None,
        typer.Option(help="Results folder: reports, results.json/.md, PNGs (results/<name>)."),
    ] = None,
    commit: Annotated[
        str | None,
        typer.Option(help="Commit to pin (default: the study's, or HEAD for a new study)."),
    ] = None,
    repo: Annotated[
        Path | None, typer.Option(help="Git repository to pin (default: this package's).")
    ] = None,
    allow_dirty: Annotated[
        bool, typer.Option("--allow-dirty", help="Pin HEAD of a tree with uncommitted changes.")
    ] = False,
    repin: Annotated[
        bool, typer.Option("--repin", help="Move the study to another commit (reruns trials).")
    ] = False,
    backend: Annotated[Backend, typer.Option(help="ray (Ray Tune) or local (a loop).")] = (
        Backend.ray
    ),
    address: Annotated[
        str | None, typer.Option(help="Ray cluster address (default: a local Ray).")
    ] = None,
    cpus_per_trial: Annotated[float, typer.Option(min=0.1, help="Ray CPUs per trial.")] = 1.0,
    max_concurrent: Annotated[
        int, typer.Option(min=1, help="Trials at a time (ray backend); measure before raising.")
    ] = 1,
    cache: Annotated[
        Path | None,
        typer.Option(help="Shared preparation cache ($EVOVLA_CACHE, ~/.cache/evovla)."),
    ] = None,
    reference: Annotated[
        str | None, typer.Option(help="Method of the paired differences (default bc_ppo).")
    ] = None,
    aggregate_only: Annotated[
        bool, typer.Option("--aggregate-only", help="Only aggregate the results folder.")
    ] = False,
    trial_command: Annotated[
        str | None, typer.Option(hidden=True, help="Replaces 'python -m evovla_sb3.cli train'.")
    ] = None,
    trust_pickle: Annotated[
        bool, typer.Option("--trust-pickle", help=f"Resumed trials: {TRUST_PICKLE_HELP}")
    ] = False,
    json_out: Annotated[
        bool, typer.Option("--json", help="Print one JSON line with the summary last.")
    ] = False,
) -> None:
    """Run a study: every task x method x seed of SPEC as an `evovla train` trial at a pinned
    commit, then aggregate (SR with 95% intervals over seeds, paired differences, IQM, curves).

    Re-running the same command continues a killed study: finished trials are skipped,
    unfinished ones resume from their last checkpoint. Exit 0 when every trial finished, 1 when
    one failed (the others still run), 2 on bad input (checked before any trial starts).
    """
    from evovla_sb3.errors import EvoVLAError
    from evovla_sb3.study import StudyError, load_spec, run_study, summary_line

    console = Console(stderr=True)
    try:
        if aggregate_only:
            from evovla_sb3.study.aggregate import aggregate

            if results is None:
                if spec is None:
                    raise StudyError("--aggregate-only needs SPEC or --results DIR")
                results = Path("results") / load_spec(spec).name
            if not results.is_dir():
                raise StudyError(f"--results {results} is not a folder")
            out = aggregate(results, reference, copy_to=study_dir)
            summary = {"results_dir": str(results), "failed": [], "results": out}
        else:
            if spec is None:
                raise StudyError("pass a study spec (see docs/results.md)")
            summary = run_study(
                spec,
                study_dir,
                results,
                commit=commit,
                repo=repo,
                allow_dirty=allow_dirty,
                repin=repin,
                backend=backend.value,
                address=address,
                cpus_per_trial=cpus_per_trial,
                max_concurrent=max_concurrent,
                cache=cache,
                reference=reference,
                trial_command=shlex.split(trial_command) if trial_command else None,
                trust_pickle=trust_pickle,
                console=console,
            )
    except EvoVLAError as err:
        raise fail(console, err) from err
    out = summary["results"]
    if out["tasks"]:
        console.print(_table(out))
    console.print(f"results: {Path(summary['results_dir']) / 'results.md'}", highlight=False)
    if summary["failed"]:
        console.print(
            f"{len(summary['failed'])} trial(s) failed (see their train.log): "
            + ", ".join(summary["failed"]),
            highlight=False,
        )
    if json_out:
        typer.echo(summary_line(summary))
    if summary["failed"]:
        raise typer.Exit(1)
