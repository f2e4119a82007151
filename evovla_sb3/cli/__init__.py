"""The ``evovla`` command line (Typer): one module per command group."""

from evovla_sb3.cli.app import app, main

__all__ = ["app", "main"]
