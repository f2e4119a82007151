"""The ``evovla`` Typer application; command groups register themselves here."""

from __future__ import annotations

import typer

from evovla_sb3 import __version__
from evovla_sb3.cli import bundle, calibrate, compare, demos, deploy, evaluate, stages, train

app = typer.Typer(
    name="evovla",
    help="EvoVLA-SB3: long-horizon robot RL with stage-aligned rewards.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
app.command("eval")(evaluate.eval_command)
app.add_typer(stages.app, name="stages")
app.add_typer(demos.app, name="demos")
app.command("calibrate")(calibrate.calibrate_command)
app.command("train")(train.train_command)
app.command("deploy")(deploy.deploy_command)
app.command("compare")(compare.compare_command)
app.add_typer(bundle.app, name="bundle")


def _version(value: bool) -> None:
    if value:
        typer.echo(__version__)
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    """EvoVLA-SB3 command line. Progress and tables go to stderr; --json output to stdout."""


def main() -> None:
    app()
