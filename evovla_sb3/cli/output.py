"""Console helpers shared by the commands: warnings shown as one ``warning:`` line each."""

from __future__ import annotations

import contextlib
import warnings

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
