"""The one loading layer for files users hand us: size, encoding, syntax, duplicates, types.

Every file a user passes (stage dictionaries, training / study configs, safety limits, tag
configs, demonstration manifests, the JSON of checkpoint bundles) is read through here, so each
failure reads the same way: one line naming the file, the key, what is wrong and the fix, as a
typed :class:`~evovla_sb3.errors.EvoVLAError` the CLI turns into exit code 2::

    train.toml: <file>: is not UTF-8 text (byte 15: invalid start byte); save it as UTF-8

What is checked, in order: the file exists and is a file; it is at most ``max_bytes`` long
(a documented limit per kind of file, :data:`MAX_SETTINGS_BYTES` by default); it is UTF-8;
it parses (TOML, or JSON with a key given twice in one object refused rather than "the last one
wins", and nesting too deep for the parser refused); then, for dataclass-shaped settings,
:func:`typed_fields` checks every value's type, that numbers are finite and that no text is
longer than :data:`MAX_TEXT_CHARS`. Schema rules beyond types (ranges, consistency) stay with
each file's own class.

Example::

    from evovla_sb3.loading import read_mapping
    from evovla_sb3.deploy.safety import SafetyError
    data = read_mapping("limits.toml", SafetyError, "safety limits file")
"""

from __future__ import annotations

import dataclasses
import json
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

from evovla_sb3.errors import EvoVLAError

__all__ = [
    "MAX_SETTINGS_BYTES",
    "MAX_TEXT_CHARS",
    "InputFileError",
    "parse_json",
    "read_json",
    "read_mapping",
    "read_text",
    "typed_fields",
]

#: largest settings file read (configs, study files, safety limits, tag configs), in bytes: the
#: shipped ones are a few kB; a larger one is not a settings file
MAX_SETTINGS_BYTES = 1_000_000
#: longest text a settings field may hold, in characters (names, paths, stage texts are a line)
MAX_TEXT_CHARS = 2_000


class InputFileError(EvoVLAError, ValueError):
    """A file that cannot be read, decoded or parsed, or a value of the wrong type in it.

    ``path`` is the file, ``key`` the dotted key (``"<file>"`` for the file as a whole,
    ``"<json>"`` / ``"<toml>"`` for its syntax) and ``problem`` what is wrong and the fix.
    """

    def __init__(self, path: str | Path | None, key: str, problem: str) -> None:
        self.path, self.key, self.problem = path, key, problem
        super().__init__(f"{path if path is not None else '<input>'}: {key}: {problem}")


def read_text(path: str | Path, max_bytes: int = MAX_SETTINGS_BYTES) -> str:
    """The UTF-8 text of ``path``, at most ``max_bytes`` long; :class:`InputFileError` if not."""
    path = Path(path)
    try:
        size = path.stat().st_size
        if not path.is_file():
            raise InputFileError(path, "<file>", "is not a file; pass the path of a file")
        if size > max_bytes:
            raise InputFileError(
                path, "<file>", f"is {size:,} bytes; the limit for this file is {max_bytes:,}"
            )
        data = path.read_bytes()
    except OSError as err:
        problem = "does not exist" if isinstance(err, FileNotFoundError) else "cannot be read"
        raise InputFileError(path, "<file>", f"{problem} ({err.strerror})") from err
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise InputFileError(
            path, "<file>", f"is not UTF-8 text (byte {err.start}: {err.reason}); save it as UTF-8"
        ) from err


class _DuplicateKey(ValueError):
    def __init__(self, key: str) -> None:
        super().__init__(key)
        self.key = key


def _no_duplicate_keys(pairs: list[tuple[str, Any]]) -> dict:
    """``json.loads``'s object hook: a key given twice is an error, not "the last one wins"."""
    out: dict = {}
    for key, value in pairs:
        if key in out:
            raise _DuplicateKey(key)
        out[key] = value
    return out


def parse_json(text: str, path: str | Path | None = None) -> Any:
    """``text`` parsed as JSON; a syntax error, a duplicated key, nesting deeper than Python's
    parser goes or an integer over Python's digit limit is an :class:`InputFileError`."""
    try:
        return json.loads(text, object_pairs_hook=_no_duplicate_keys)
    except _DuplicateKey as err:
        raise InputFileError(path, err.key, "is given twice in one object; keep one") from err
    except RecursionError as err:
        raise InputFileError(path, "<json>", "is nested too deeply") from err
    except json.JSONDecodeError as err:
        raise InputFileError(
            path, "<json>", f"invalid JSON at line {err.lineno}, column {err.colno}: {err.msg}"
        ) from err
    except ValueError as err:  # e.g. an integer of more than 4,300 digits
        raise InputFileError(path, "<json>", f"invalid JSON: {err}") from err


def _parse_toml(text: str, path: Path) -> dict:
    try:
        import tomllib
    except ImportError:  # Python 3.10: the same parser, installed with the core
        import tomli as tomllib
    try:
        return tomllib.loads(text)  # refuses a key given twice by itself
    except tomllib.TOMLDecodeError as err:
        raise InputFileError(path, "<toml>", f"invalid TOML: {err}") from err
    except (RecursionError, ValueError) as err:
        raise InputFileError(path, "<toml>", f"invalid TOML: {err or 'nested too deeply'}") from err


def read_json(path: str | Path, max_bytes: int = MAX_SETTINGS_BYTES) -> Any:
    """The JSON value in ``path`` (:func:`read_text`, then :func:`parse_json`)."""
    return parse_json(read_text(path, max_bytes), path)


def read_mapping(
    path: str | Path,
    error: type[Exception] | Callable[[str], Exception],
    what: str,
    max_bytes: int = MAX_SETTINGS_BYTES,
) -> dict:
    """The table in the ``.toml`` or ``.json`` file ``path``, raised as ``error(message)`` when
    it is missing, too large, not UTF-8, of another format, unparsable or not a table. ``what``
    names the file in the messages (e.g. "config file")."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{what} {path} does not exist; pass a .toml or .json file")
    if path.suffix not in (".toml", ".json"):
        raise error(f"{path}: unknown {what} format {path.suffix!r}; use .toml or .json")
    try:
        text = read_text(path, max_bytes)
        data = _parse_toml(text, path) if path.suffix == ".toml" else parse_json(text, path)
    except InputFileError as err:
        raise error(str(err)) from err
    if not isinstance(data, dict):
        raise error(f"{path}: expected a table of settings, got {type(data).__name__}")
    return data


def typed_fields(cls: type, data: Any, where: str) -> dict[str, Any]:
    """``data``'s entries checked against the fields of the dataclass ``cls``: unknown keys,
    types (lists accepted for tuples), finite numbers and texts up to :data:`MAX_TEXT_CHARS`.

    Returns the converted values, ready for ``cls(**values)`` (missing keys keep the
    dataclass's defaults; a missing required one is reported here). Raises
    :class:`InputFileError` naming ``where`` (the file, and the table in it) and the key.
    """
    from pydantic import ConfigDict, TypeAdapter, ValidationError

    if not isinstance(data, dict):
        raise InputFileError(where, "<table>", f"must be a table, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    hints = typing.get_type_hints(cls)
    unknown = sorted(set(data) - set(fields), key=str)
    if unknown:
        raise InputFileError(
            where, str(unknown[0]), f"unknown key; the keys are {', '.join(sorted(fields))}"
        )
    # strict: "1.5" is not a number and true is not 1; lists stand for tuples (JSON and TOML
    # have no tuples)
    config = ConfigDict(strict=True, allow_inf_nan=False, str_max_length=MAX_TEXT_CHARS)
    out = {}
    for name, spec in fields.items():
        if name not in data:
            required = spec.default is dataclasses.MISSING
            if required and spec.default_factory is dataclasses.MISSING:
                raise InputFileError(where, name, "missing; add it")
            continue
        try:
            out[name] = TypeAdapter(hints[name], config=config).validate_python(_tuples(data[name]))
        except ValidationError as err:
            problem = err.errors()[0]
            raise InputFileError(
                where,
                name,
                f"got {_short(data[name])} ({_type_text(problem)}); give {_hint_text(hints[name])}",
            ) from None
    return out


def _tuples(value: Any) -> Any:
    return tuple(value) if isinstance(value, list) else value


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else f"{text[:57]}..."


def _type_text(problem: dict) -> str:
    if problem["type"] == "finite_number":
        return "not a finite number"
    if problem["type"] == "string_too_long":
        return f"longer than {MAX_TEXT_CHARS:,} characters"
    if problem["type"] == "missing":
        return "too few entries"
    return problem["msg"].lower()


_NAMES = {
    int: ("an integer", "integers"),
    float: ("a number", "numbers"),
    str: ("a string", "strings"),
}


def _hint_text(hint: Any) -> str:
    if typing.get_origin(hint) is tuple:
        args = typing.get_args(hint)
        return f"a list of {len(args)} {_NAMES.get(args[0], ('', str(args[0])))[1]}"
    return _NAMES.get(hint, (str(hint),))[0]
