"""``evovla bundle``: checkpoint bundles. ``upgrade`` rewrites bundles written before safe
bundles (pickled RNG and shaping states, a pickling SB3 zip) so that they open with no
unpickling; ``--trust-pickle`` (the shared option of ``eval``, ``deploy`` and ``train``)."""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from evovla_sb3.cli.output import fail, warning_lines

app = typer.Typer(
    help="Checkpoint bundles: upgrade old ones to the safe format.", no_args_is_help=True
)

TRUST_PICKLE_HELP = (
    "Load a bundle whose files need unpickling (written before safe bundles, or holding "
    "pickles): this runs any code they hold, so only for bundles from a source you trust. "
    "Better: convert it once with `evovla bundle upgrade`."
)


def trust_warnings(console: Console):
    """Show :class:`~evovla_sb3.training.bundle.UnsafeBundleWarning` as one ``warning:`` line
    on ``console`` (once per message)."""
    from evovla_sb3.training.bundle import UnsafeBundleWarning

    return warning_lines(console, UnsafeBundleWarning)


def _bundles_in(path: Path) -> list[Path]:
    """``path`` itself when it is a bundle, else the bundles of a run folder (``evovla train
    --out``: ``final`` and ``checkpoints/step_*``)."""
    from evovla_sb3.training.bundle import META

    if (path / META).is_file():
        return [path]
    found = [path / "final"] if (path / "final" / META).is_file() else []
    checkpoints = path / "checkpoints"
    if checkpoints.is_dir():
        found += sorted(p for p in checkpoints.glob("step_*") if (p / META).is_file())
    return found


@app.command("upgrade")
def upgrade_command(
    old: Annotated[
        Path,
        typer.Argument(
            help="A bundle folder, or a run folder (`evovla train --out`: all its bundles)."
        ),
    ],
    out: Annotated[
        Path | None,
        typer.Option(help="Write the safe bundle here (one bundle only); default: in place."),
    ] = None,
    json_out: Annotated[
        bool, typer.Option("--json", help="Print one JSON line with the bundles written last.")
    ] = False,
) -> None:
    """Convert bundles written before safe bundles into the safe format (no pickles, SHA-256
    manifest), in place or to --out.

    Reading an old bundle unpickles its files, which runs any code they hold: by running this
    command you say you trust OLD (your own runs, or a source you trust). The result opens with
    no unpickling. Exit 2 on bad input (not a bundle, --out with several bundles, a bundle that
    cannot be converted).
    """
    from evovla_sb3.errors import EvoVLAError
    from evovla_sb3.training.bundle import load_bundle, upgrade_bundle

    console = Console(stderr=True)

    bundles = _bundles_in(old)
    if not bundles:
        raise fail(
            console,
            f"{old} is neither a checkpoint bundle (no bundle.json) nor a run folder with "
            "bundles (final/, checkpoints/step_*); pass a folder written by `evovla train`",
        )
    if out is not None and len(bundles) > 1:
        raise fail(
            console, f"--out {out}: {old} holds {len(bundles)} bundles; upgrade them in place"
        )
    done = []
    for path in bundles:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                current = load_bundle(path, trust_pickle=True)
            if not current.unpickled and out is None:
                console.print(
                    f"{path}: already a safe bundle", markup=False, highlight=False, soft_wrap=True
                )
                done.append({"bundle": str(path), "upgraded": False})
                continue
            console.print(
                f"upgrading {path}: reading it unpickles {', '.join(current.unpickled)}, which "
                "runs any code they hold; you trust this bundle by running this command",
                markup=False,
                highlight=False,
                soft_wrap=True,
            )
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                written = upgrade_bundle(path, out)
        except EvoVLAError as err:
            raise fail(console, err) from err
        console.print(
            f"wrote {written}: no pickles, SHA-256 manifest; it opens without --trust-pickle",
            markup=False,
            highlight=False,
            soft_wrap=True,
        )
        done.append({"bundle": str(written), "upgraded": True, "from": str(path)})
    if json_out:
        typer.echo(json.dumps({"bundles": done}))
