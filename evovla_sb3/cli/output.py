"""Console helpers shared by the commands: errors and warnings as one line each."""

from __future__ import annotations

import contextlib
import warnings

import typer
from rich.console import Console


@contextlib.contextmanager
def warning_lines(console: Console, *categories: type[Warning]):
    """Show warnings of ``categories`` as one ``warning: ...`` line on ``console`` (once per
    message) instead of Python's two-line ``file:line: Category: ...`` format; others pass."""
    shown: set[str] = set()
    previous = warnings.showwarning

    def show(message, category, *args, **kwargs):
        if not issubclass(category, categories):
            return previous(message, category, *args, **kwargs)
        if str(message) not in shown:
            shown.add(str(message))
            console.print(f"warning: {message}", markup=False, highlight=False, soft_wrap=True)
        return None

    with warnings.catch_warnings():
        for category in categories:
            warnings.simplefilter("always", category)
        warnings.showwarning = show
        try:
            yield
        finally:
            warnings.showwarning = previous


def fail(console: Console, problem: Exception | str, code: int = 2) -> typer.Exit:
    """Print ``problem`` as one ``error: ...`` line; return the ``typer.Exit`` to raise.

    Exit code 2 is bad input (a file, option or bundle the user can fix), 1 a run that failed.
    Raise it ``from err`` so that the cause stays on the exception for a debugger.
    """
    console.print(f"error: {problem}", markup=False, highlight=False, soft_wrap=True)
    return typer.Exit(code)
