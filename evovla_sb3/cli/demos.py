"""``evovla demos``: collect demonstrations, compute their normalization stats, verify them."""

from __future__ import annotations

import json
import time
import warnings
from enum import Enum
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from evovla_sb3.cli.output import fail, warning_lines
from evovla_sb3.data.demos import PACINGS, DemosError, DemosWarning
from evovla_sb3.envs import TASKS
from evovla_sb3.errors import UnknownTaskError

TaskName = Enum("TaskName", {name: name for name in TASKS}, type=str)
PacingName = Enum("PacingName", {name: name for name in PACINGS}, type=str)

HELP = "Demonstrations: collect them, compute normalization stats, verify their checksums."
#: the option of every command that reads demonstrations for stats, discovery, calibration or
#: training
SKIP_CORRUPT_HELP = (
    "Use the intact episodes of a folder whose files differ from their checksums (a warning "
    "names the skipped ones) instead of stopping (exit 2)."
)

app = typer.Typer(help=HELP, no_args_is_help=True)


@app.callback()
def _group() -> None:
    """Demonstrations: collect them, compute normalization stats, verify their checksums."""


def _size_mb(root: Path) -> float:
    """Bytes under ``root`` (files only, links not followed), in MB (10^6 bytes)."""
    total = sum(p.stat().st_size for p in root.rglob("*") if p.is_file() and not p.is_symlink())
    return total / 1e6


@app.command("collect")
def collect_command(
    out: Annotated[
        Path,
        typer.Option(
            help="Demonstration folder (created; rerun the same command to resume it).",
            file_okay=False,
        ),
    ],
    episodes: Annotated[int, typer.Option(min=1, help="Number of episodes.")] = 50,
    seed: Annotated[int, typer.Option(min=0, help="Episode i uses seed SEED + i.")] = 0,
    pacing: Annotated[
        PacingName,
        typer.Option(help="fixed: the regular expert; random: per-segment speed and dwell."),
    ] = PacingName.fixed,
    image_size: Annotated[
        int, typer.Option(min=16, max=1024, help="Side of both camera images (px).")
    ] = 128,
    json_out: Annotated[
        bool, typer.Option("--json", help="Print one JSON line with the results last on stdout.")
    ] = False,
    task: Annotated[TaskName | None, typer.Option(help="Discoverse-L task.")] = None,
    env: Annotated[
        str | None,
        typer.Option(help="Instead of --task: a gymnasium id with a registered EnvAdapter."),
    ] = None,
    policy: Annotated[
        str | None,
        typer.Option(
            help="With --env: 'module:factory', factory(env, rng) -> (obs -> action) "
            "(default: the adapter's scripted expert)."
        ),
    ] = None,
) -> None:
    """Collect EPISODES demonstrations of TASK (or of any gym --env) into the folder OUT.

    TASK: the scripted expert; crash-safe: each finished episode is committed atomically, and a
    rerun continues where it stopped, giving the same episodes as an uninterrupted run.

    --env: the adapter's expert or --policy; frames and poses go into the Minari infos
    (docs/any_env.md); an interrupted collection is redone by the rerun.

    Exit 0 when done (or already complete), 2 on bad input or when OUT holds a different
    collection.
    """
    from evovla_sb3.data.collect import collect_demos  # heavy imports only when collecting
    from evovla_sb3.errors import EvoVLAError

    console = Console(stderr=True)
    if (task is None) == (env is None):
        raise fail(console, DemosError("give exactly one of --task (built-in) and --env (gym id)"))
    start = time.perf_counter()
    try:
        with warnings.catch_warnings():
            # Minari asks for an author, e-mail and code permalink: noise for a local dataset
            warnings.filterwarnings("ignore", category=UserWarning, module=r"minari(\.|$)")
            if env is not None:
                from evovla_sb3.data.env_demos import collect_env_demos

                factory, name = _policy(policy)
                manifest = collect_env_demos(
                    env, episodes, out, seed=seed, policy=factory, policy_name=name,
                    image_size=min(image_size, 256), console=console,
                )  # fmt: skip
            else:
                manifest = collect_demos(
                    task.value,
                    episodes,
                    out,
                    seed=seed,
                    pacing=pacing.value,
                    image_size=image_size,
                    console=console,
                )
    except (EvoVLAError, UnknownTaskError) as err:
        raise fail(console, err) from err
    seconds = time.perf_counter() - start
    size_mb = _size_mb(out)
    total_steps = _total_steps(out)
    table = Table(title=f"evovla demos collect: {manifest.task} ({manifest.pacing})")
    for column in ("episodes", "steps", "wall time (s)", "size (MB)", "dataset id"):
        table.add_column(column, justify="right")
    table.add_row(
        str(manifest.episodes),
        str(total_steps),
        f"{seconds:.1f}",
        f"{size_mb:.1f}",
        manifest.dataset_id,
    )
    console.print(table)
    if json_out:
        result = {
            "out": str(out),
            "task": manifest.task,
            "episodes": manifest.episodes,
            "total_steps": total_steps,
            "seconds": round(seconds, 3),
            "size_mb": round(size_mb, 3),
            "dataset_id": manifest.dataset_id,
            "pacing": manifest.pacing,
        }
        typer.echo(json.dumps(result))


def _policy(spec: str | None):
    """``module:attr`` -> (the policy factory, its name); None -> (None, "expert")."""
    if spec is None:
        return None, "expert"
    import importlib

    module, _, attr = spec.partition(":")
    try:
        return getattr(importlib.import_module(module), attr), attr
    except (ImportError, AttributeError, ValueError) as err:
        raise DemosError(f"--policy {spec}: cannot load it ({err}); give module:factory") from err


def _total_steps(root: Path) -> int:
    """Steps of all episodes, from the dataset's metadata (no episode is loaded)."""
    import minari

    from evovla_sb3.data.demos import dataset_path, read_manifest

    dataset = minari.MinariDataset(dataset_path(root, read_manifest(root)) / "data")
    return int(dataset.total_steps)


def _stats_table(stats: dict) -> Table:
    table = Table(title=f"evovla demos stats: {stats['task']} ({stats['count']} demos)")
    for column in ("key", "dim", "q01", "q99", "mean", "std"):
        table.add_column(column, justify="right")
    for key in ("actions", "proprio"):
        s = stats[key]
        for i in range(len(s["mean"])):
            table.add_row(
                key if i == 0 else "",
                str(i),
                *(f"{s[name][i]:+.4f}" for name in ("q01", "q99", "mean", "std")),
            )
        table.add_section()
    return table


@app.command("stats")
def stats_command(
    demos: Annotated[
        Path, typer.Option(help="Demonstration folder (from `evovla demos collect`).")
    ],
    json_out: Annotated[
        bool, typer.Option("--json", help="Print the stats as one JSON line last on stdout.")
    ] = False,
    skip_corrupt: Annotated[bool, typer.Option("--skip-corrupt", help=SKIP_CORRUPT_HELP)] = False,
) -> None:
    """Compute task-aligned normalization stats (q01, q99, mean, std) of actions and proprio.

    Writes DEMOS/stats.json and prints a per-dimension table to stderr.

    Exit 2 when DEMOS is not a complete demonstration folder, or its files differ from their
    checksums (without --skip-corrupt).
    """
    from evovla_sb3.data.stats import STATS_FILE, StatsError, compute_folder_stats

    console = Console(stderr=True)
    try:
        with warning_lines(console, DemosWarning):
            stats = compute_folder_stats(demos, skip_corrupt=skip_corrupt)
    except (DemosError, UnknownTaskError, StatsError) as err:
        raise fail(console, err) from err
    console.print(_stats_table(stats))
    console.print(f"wrote {demos / STATS_FILE}", markup=False, highlight=False)
    if json_out:
        typer.echo(json.dumps(stats))


_MARK = {"ok": "ok", "not checksummed": "--"}


@app.command("verify")
def verify_command(
    demos: Annotated[
        Path, typer.Argument(help="Demonstration folder (from `evovla demos collect`).")
    ],
    write: Annotated[
        bool,
        typer.Option(
            "--write",
            help="For a folder written before checksums: record its present files and "
            "episodes in DEMOS/checksums.json (after reading every episode once).",
        ),
    ] = False,
    json_out: Annotated[
        bool, typer.Option("--json", help="Print one JSON line with the findings on stdout.")
    ] = False,
) -> None:
    """Check every file of DEMOS against its checksums.json (written at collection), and when
    the HDF5 file differs, each episode in it (in a child process): which ones are corrupted.

    One line per file and per episode on stdout (on stderr with --json). Exit 0 when
    everything matches, 1 when a file or episode differs, 2 when DEMOS cannot be verified
    (missing, unfinished, no or unreadable checksums.json).
    """
    from evovla_sb3.data.checksums import CHECKSUMS, verify_folder

    console = Console(stderr=True, highlight=False, soft_wrap=True)
    if write:
        _write_checksums(console, demos, json_out)
        return
    try:
        report = verify_folder(demos)
    except DemosError as err:
        raise fail(console, err) from err

    def line(text: str) -> None:
        if json_out:
            console.print(text, markup=False)
        else:
            typer.echo(text)

    for finding in report.files:
        detail = f" ({finding.detail})" if finding.detail else ""
        line(f"{_MARK.get(finding.status, finding.status.upper())}  {finding.name}{detail}")
    implied = "" if report.episodes_checked else " (the file matches its checksum)"
    for finding in report.episodes:
        detail = f" ({finding.detail})" if finding.detail else implied
        line(f"{_MARK.get(finding.status, finding.status.upper())}  episode {finding.name}{detail}")
    for note in report.notes:
        console.print(f"note: {note}", markup=False)
    problems = report.problems
    bad = report.corrupt_episodes
    if problems:
        files = [f for f in report.files if f.problem]
        console.print(
            f"{demos}: {len(files)} file(s) and {len(bad)} of {len(report.episodes)} episode(s) "
            f"differ from {CHECKSUMS}"
            + (f": corrupted episodes {', '.join(map(str, bad))}" if bad else ""),
            markup=False,
        )
    else:
        console.print(
            f"{demos}: clean ({len(report.files)} files, {len(report.episodes)} episodes)",
            markup=False,
        )
    if json_out:
        typer.echo(json.dumps(report.to_json()))
    if problems:
        raise typer.Exit(1)


def _write_checksums(console: Console, demos: Path, json_out: bool) -> None:
    """``verify --write``: checksums for a complete folder that has none."""
    from evovla_sb3.data.checksums import record_checksums

    try:
        written = record_checksums(demos)
    except DemosError as err:
        raise fail(console, err) from err
    console.print(f"wrote {written}", markup=False, highlight=False)
    if json_out:
        typer.echo(json.dumps({"demos": str(demos), "written": str(written)}))
