"""Mutations of valid files for the loader fuzz tests (tests/test_fuzz_loaders.py).

:func:`mutations` turns one valid file into many broken ones, each named for the report: bit
flips, truncation at every 10% of the length, and for JSON / TOML content every key deleted,
written twice, and its value replaced by values of other types. Every draw is seeded.
"""

from __future__ import annotations

import json
import math
import random
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

#: what a value is replaced by in the wrong-type mutations: each JSON type, edge numbers, a text
#: over every field's limit, and NaN (Python's json reads it)
WRONG_VALUES: tuple = ("text", 7, -1, 1e308, None, [], {}, True, "x" * 5_000, math.nan, [1, "a"])


@dataclass
class Counts:
    """What one loader did with its mutated inputs."""

    inputs: int = 0
    typed_errors: int = 0
    valid: int = 0
    other: list[str] = field(default_factory=list)  # "mutation: ExceptionType: message"

    def row(self, name: str) -> str:
        return (
            f"{name:<22} {self.inputs:>6} {self.typed_errors:>12} {self.valid:>6} "
            f"{len(self.other):>6}"
        )


HEADER = f"{'loader':<22} {'inputs':>6} {'typed errors':>12} {'valid':>6} {'other':>6}"


def _paths(value: Any, prefix: tuple = ()) -> Iterator[tuple]:
    """Every key path into nested dicts (and list items holding dicts), parents first."""
    if isinstance(value, dict):
        for key, item in value.items():
            yield (*prefix, key)
            yield from _paths(item, (*prefix, key))
    elif isinstance(value, list):
        for i, item in enumerate(value):
            if isinstance(item, dict):
                yield from _paths(item, (*prefix, i))


def _get_parent(data: Any, path: tuple) -> Any:
    for part in path[:-1]:
        data = data[part]
    return data


def _copy(data: Any) -> Any:
    return json.loads(json.dumps(data))


def _with_duplicate(data: Any, path: tuple) -> str:
    """``data`` as JSON text with the key at ``path`` written twice (its value repeated)."""

    def dump(value: Any, here: tuple) -> str:
        if isinstance(value, dict):
            items = []
            for key, item in value.items():
                text = f"{json.dumps(key)}: {dump(item, (*here, key))}"
                items.append(text)
                if (*here, key) == path:
                    items.append(text)
            return "{" + ", ".join(items) + "}"
        if isinstance(value, list):
            return "[" + ", ".join(dump(v, (*here, i)) for i, v in enumerate(value)) + "]"
        return json.dumps(value)

    return dump(data, ())


def mutations(
    blob: bytes, parsed: Any | None, seed: int, flips: int = 30, max_paths: int | None = None
) -> Iterator[tuple[str, bytes, bool]]:
    """``(name, mutated bytes, structural)`` for ``blob``; ``parsed`` (its JSON-like content, or
    None for a binary file) adds the structural mutations (``structural`` True), written as
    JSON whatever the original's format. ``max_paths`` samples that
    many key paths (seeded) where a file has more."""
    rng = random.Random(seed)
    for _ in range(flips):
        i = rng.randrange(len(blob))
        bit = rng.randrange(8)
        out = bytearray(blob)
        out[i] ^= 1 << bit
        yield f"flip byte {i} bit {bit}", bytes(out), False
    for tenth in range(10):
        cut = len(blob) * tenth // 10
        yield f"truncate at {tenth * 10}%", blob[:cut], False
    if parsed is None:
        return
    paths = list(_paths(parsed))
    if max_paths is not None and len(paths) > max_paths:
        paths = rng.sample(paths, max_paths)
    for path in paths:
        where = ".".join(map(str, path))
        data = _copy(parsed)
        parent = _get_parent(data, path)
        del parent[path[-1]]
        yield f"delete {where}", json.dumps(data).encode(), True
        yield f"duplicate {where}", _with_duplicate(parsed, path).encode(), True
        for value in WRONG_VALUES:
            data = _copy(parsed)
            _get_parent(data, path)[path[-1]] = value
            yield f"{where} = {str(value)[:20]}", json.dumps(data).encode(), True
    yield "not a table", json.dumps([parsed]).encode(), True
