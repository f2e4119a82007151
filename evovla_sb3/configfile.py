"""Reading the TOML / JSON settings files users write (training, tag and safety configs)."""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ["read_mapping"]


def read_mapping(path: str | Path, error: type[Exception], what: str) -> dict:
    """The table in the ``.toml`` or ``.json`` file ``path``; ``error`` (naming the file and the
    fix) when it is missing, of another format or cannot be parsed. ``what`` names the file in
    the message (e.g. "config file")."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{what} {path} does not exist; pass a .toml or .json file")
    text = path.read_text()
    if path.suffix == ".toml":
        try:
            import tomllib
        except ImportError:  # Python 3.10: the same parser, installed with the core
            import tomli as tomllib
        parse, failure = tomllib.loads, tomllib.TOMLDecodeError
    elif path.suffix == ".json":
        parse, failure = json.loads, json.JSONDecodeError
    else:
        raise error(f"{path}: unknown {what} format {path.suffix!r}; use .toml or .json")
    try:
        data = parse(text)
    except failure as exc:
        raise error(f"{path} cannot be parsed: {exc}") from exc
    if not isinstance(data, dict):
        raise error(f"{path}: expected a table of settings, got {type(data).__name__}")
    return data
