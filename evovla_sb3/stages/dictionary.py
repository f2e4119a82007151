"""Stage dictionaries: the paper's JSON schema, a typed in-memory form, and a strict loader.

File format (the paper's appendix, plus two optional fields)::

    {
      "task_name": "stack",
      "task_description": "Stack the cubes ...",
      "num_stages": 18,
      "triplets": {
        "stage_0": {"positive": "...", "negative": "...", "hard_negative": "..."},
        ...
      },
      "targets": {"stage_0": "cube_b", ...},                       # optional: POE's object
      "boundaries": {"<demo id>": [end_step_of_stage_0, ...], ...}, # optional: per-demo ends
      "events": {"stage_0": "arrive", ...}                         # optional: offline discovery's
    }                                                              # event label per stage

``boundaries[demo][k]`` is the last control step (inclusive, 0-based) of stage ``k`` in that
demonstration, so stage ``k`` covers ``(boundaries[demo][k-1], boundaries[demo][k]]``. A loader
error names the file, the stage and the field, and says how to fix it.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

from evovla_sb3.errors import EvoVLAError
from evovla_sb3.fileio import atomic_write_text
from evovla_sb3.loading import MAX_TEXT_CHARS, InputFileError, parse_json, read_text

TRIPLET_FIELDS = ("positive", "negative", "hard_negative")
_STAGE_KEY = re.compile(r"^stage_(\d+)$")


class StageDictionaryError(EvoVLAError, ValueError):
    """A stage dictionary file that cannot be read or does not follow the schema."""

    def __init__(self, path: str | Path | None, stage: str | None, field_name: str, message: str):
        self.path, self.stage, self.field = path, stage, field_name
        where = f"{path}" if path is not None else "<dictionary>"
        if stage is not None:
            where += f": {stage}"
        super().__init__(f"{where}: field '{field_name}': {message}")


@dataclass(frozen=True)
class Triplet:
    """The three texts of one stage: what holds when it is done, a far miss, and a near miss."""

    positive: str
    negative: str
    hard_negative: str

    def texts(self) -> tuple[str, str, str]:
        return (self.positive, self.negative, self.hard_negative)


@dataclass
class StageDictionary:
    """An ordered list of stages with their triplets, for one task.

    Args:
        task_name: task identifier, e.g. ``"stack"``.
        task_description: the instruction the demonstrations follow.
        triplets: one :class:`Triplet` per stage, in order.
        targets: optional target object name per stage (``None`` where unknown).
        boundaries: optional per-demonstration stage end steps (see the module docstring).
        events: optional physical-event label per stage (offline discovery writes them, and
            uses them to segment new demonstrations into these stages); a stage made of a run
            of repeated events joins their labels with ``|`` (``"arrive|arrive"``).
        source: file the dictionary was loaded from, if any (used in error messages).
    """

    task_name: str
    task_description: str
    triplets: list[Triplet]
    targets: list[str | None] | None = None
    boundaries: dict[str, list[int]] = field(default_factory=dict)
    events: list[str] | None = None
    source: Path | None = None

    @property
    def num_stages(self) -> int:
        return len(self.triplets)

    def to_json(self) -> dict:
        out = {
            "task_name": self.task_name,
            "task_description": self.task_description,
            "num_stages": self.num_stages,
            "triplets": {
                f"stage_{k}": {
                    "positive": t.positive,
                    "negative": t.negative,
                    "hard_negative": t.hard_negative,
                }
                for k, t in enumerate(self.triplets)
            },
        }
        if self.targets is not None:
            out["targets"] = {f"stage_{k}": t for k, t in enumerate(self.targets) if t}
        if self.boundaries:
            out["boundaries"] = {demo: list(map(int, b)) for demo, b in self.boundaries.items()}
        if self.events is not None:
            out["events"] = {f"stage_{k}": e for k, e in enumerate(self.events)}
        return out

    def save(self, path: str | Path) -> Path:
        """Write the dictionary as indented JSON (atomically: temp file, then rename)."""
        return atomic_write_text(path, json.dumps(self.to_json(), indent=2) + "\n")


#: largest dictionary file read, in bytes (the shipped ones are < 60 kB with boundaries)
MAX_FILE_BYTES = 20_000_000


def _check_text(value, key: str, kind: str, path, stage) -> str:
    """``value`` if it is a string of at most :data:`MAX_TEXT_CHARS` characters."""
    if not isinstance(value, str):
        raise StageDictionaryError(
            path, stage, key, f"{kind}, got {type(value).__name__} {value!r:.80}"
        )
    if len(value) > MAX_TEXT_CHARS:
        raise StageDictionaryError(
            path, stage, key, f"is {len(value):,} characters long; the limit is {MAX_TEXT_CHARS:,}"
        )
    return value


def _require_str(obj: dict, key: str, path, stage) -> str:
    if key not in obj:
        raise StageDictionaryError(path, stage, key, "missing; add it as a string")
    return _check_text(obj[key], key, "must be a string", path, stage)


def _stage_keys(triplets: dict, path) -> list[str]:
    indices = {}
    for key in triplets:
        match = _STAGE_KEY.match(key)
        if match is None:
            raise StageDictionaryError(
                path, key, "triplets", "stage keys must look like 'stage_0', 'stage_1', ..."
            )
        indices[int(match.group(1))] = key
    return [indices[k] for k in sorted(indices)]


def from_json(data: dict, path: str | Path | None = None) -> StageDictionary:
    """Build a :class:`StageDictionary` from parsed JSON, checking the schema."""
    if not isinstance(data, dict):
        raise StageDictionaryError(path, None, "<root>", "the file must hold a JSON object")
    task_name = _require_str(data, "task_name", path, None)
    description = _require_str(data, "task_description", path, None)
    triplets = data.get("triplets")
    if not isinstance(triplets, dict) or not triplets:
        raise StageDictionaryError(
            path, None, "triplets", "missing or empty; give {'stage_0': {...}, ...}"
        )
    keys = _stage_keys(triplets, path)
    for expected, key in enumerate(keys):
        if key != f"stage_{expected}":
            raise StageDictionaryError(
                path, f"stage_{expected}", "triplets", "missing: stages must be numbered 0..K-1"
            )
    parsed = []
    for key in keys:
        entry = triplets[key]
        if not isinstance(entry, dict):
            raise StageDictionaryError(path, key, "triplets", "each stage must be an object")
        parsed.append(Triplet(*(_require_str(entry, f, path, key) for f in TRIPLET_FIELDS)))
    num = data.get("num_stages", len(parsed))
    if not isinstance(num, int) or isinstance(num, bool) or num != len(parsed):
        raise StageDictionaryError(
            path, None, "num_stages", f"is {num!r} but 'triplets' holds {len(parsed)} stages"
        )
    targets = None
    if "targets" in data:
        raw = data["targets"]
        if not isinstance(raw, dict):
            raise StageDictionaryError(path, None, "targets", "must map 'stage_k' to a name")
        for key, value in raw.items():
            if key not in triplets:
                raise StageDictionaryError(
                    path, key, "targets", "names a stage that is not in 'triplets'"
                )
            _check_text(value, "targets", "must be an object name string", path, key)
        targets = [raw.get(key) for key in keys]
    boundaries = {}
    raw_boundaries = data.get("boundaries") or {}
    if not isinstance(raw_boundaries, dict):
        raise StageDictionaryError(
            path, None, "boundaries", "must map demo ids to lists of end steps"
        )
    for demo, ends in raw_boundaries.items():
        if not isinstance(ends, list) or len(ends) != len(parsed):
            raise StageDictionaryError(
                path,
                None,
                f"boundaries.{demo}",
                f"must list one end step per stage ({len(parsed)} integers)",
            )
        for k, (a, b) in enumerate(zip([-1, *ends[:-1]], ends, strict=True)):
            if not isinstance(b, int) or isinstance(b, bool) or b <= a:
                raise StageDictionaryError(
                    path,
                    f"stage_{k}",
                    f"boundaries.{demo}",
                    f"end step {b!r} must be an integer after the previous one ({a})",
                )
        boundaries[str(demo)] = ends
    events = None
    if "events" in data:
        raw_events = data["events"]
        if not isinstance(raw_events, dict) or set(raw_events) != set(keys):
            raise StageDictionaryError(
                path, None, "events", "must map every 'stage_k' to an event label string"
            )
        events = [raw_events[key] for key in keys]
        for key, value in zip(keys, events, strict=True):
            _check_text(value, "events", "must be a label string", path, key)
    return StageDictionary(
        task_name=task_name,
        task_description=description,
        triplets=parsed,
        targets=targets,
        boundaries=boundaries,
        events=events,
        source=Path(path) if path is not None else None,
    )


def load_dictionary(path: str | Path) -> StageDictionary:
    """Load and validate a stage dictionary file.

    Raises:
        StageDictionaryError: unreadable file, not UTF-8, invalid JSON, a key given twice, a
            text over :data:`MAX_TEXT_CHARS`, a file over :data:`MAX_FILE_BYTES`, or a schema
            violation; the message names the file, the stage and the field.
    """
    path = Path(path)
    try:
        data = parse_json(read_text(path, MAX_FILE_BYTES), path)
    except InputFileError as err:
        raise StageDictionaryError(path, None, err.key, err.problem) from err
    return from_json(data, path)
