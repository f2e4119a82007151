"""Quality-control filters for stage dictionaries (the paper's appendix, "Automated validation").

All four run over the triplets only, never over ``task_description``:

- mutual exclusivity: positive and negative must not be able to hold together (identical texts or
  a shared clause fail), and the hard negative must differ from both (a near miss differs from
  the positive by at least one predicate, so it may share the positive's other clauses); a
  stage's positive must differ from the previous stage's (else no score can separate them);
- minimum stage length: in every demonstration in ``boundaries`` each stage lasts at least
  ``min_stage_length`` frames (6 in the paper), to avoid over-segmentation;
- appearance words: colour/texture/appearance words ("red", "shiny", ...) are rejected; predicates
  must be spatial or contact relations;
- completeness: all K stages have three non-empty texts without placeholder text, and
  ``targets``/``boundaries``, where present, have one entry per stage.

Each filter returns a list of :class:`Problem`; :func:`check_dictionary` runs all four.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from evovla_sb3.stages.dictionary import TRIPLET_FIELDS, StageDictionary

MIN_STAGE_LENGTH = 6

APPEARANCE_WORDS = (
    "red", "green", "blue", "yellow", "purple", "orange", "pink", "black", "white", "grey", "gray",
    "brown", "violet", "cyan", "magenta", "beige", "turquoise", "maroon", "navy", "golden",
    "silver", "colour", "color", "colours", "colors", "coloured", "colored", "colourful",
    "colorful", "hue", "tinted", "shiny", "glossy", "matte", "metallic", "textured", "texture",
    "striped", "stripes", "dotted", "spotted", "checkered", "patterned", "transparent",
    "translucent", "opaque", "bright", "dark", "pale",
)  # fmt: skip
_APPEARANCE = re.compile(r"\b(" + "|".join(APPEARANCE_WORDS) + r")\b", re.IGNORECASE)
_PLACEHOLDER = re.compile(
    r"\b(todo|tbd|fixme|xxx|placeholder|lorem)\b"  # markers
    r"|\.\.\.|\u2026"  # an ellipsis: text left unfinished
    r"|<[a-z_][\w \-]*>"  # a template slot such as <object> (not "< 2 cm")
    r"|(?<!\w)n/a(?!\w)",
    re.IGNORECASE,
)
_SENTENCE_END = re.compile(r";|\.(?!\d)")  # ';' or a '.' that is not a decimal point


@dataclass(frozen=True)
class Problem:
    """One QC failure: where it is (stage, field), what is wrong, and how to fix it."""

    stage: str | None
    field: str
    message: str
    fix: str

    def __str__(self) -> str:
        return f"{self.stage or '<dictionary>'} {self.field}: {self.message}; fix: {self.fix}"

    def to_json(self) -> dict:
        return {"stage": self.stage, "field": self.field, "message": self.message, "fix": self.fix}


def clauses(text: str) -> list[str]:
    """Split a predicate text into normalized clauses (on ';' and sentence-ending '.')."""
    out = []
    for part in _SENTENCE_END.split(text):
        part = re.sub(r"[^\w\s.]|(?<!\d)\.|\.(?!\d)", " ", part.lower())
        part = " ".join(part.split())
        if part:
            out.append(part)
    return out


def check_mutual_exclusivity(d: StageDictionary) -> list[Problem]:
    """Positive and negative share no clause; the hard negative equals neither of them."""
    problems = []
    for k, t in enumerate(d.triplets):
        stage = f"stage_{k}"
        pos, neg, hard = (clauses(text) for text in t.texts())
        if pos and pos == neg:
            problems.append(
                Problem(
                    stage,
                    "positive/negative",
                    "identical texts, so both can hold at once",
                    "make the negative contradict the positive (e.g. 'gripper open; no contact')",
                )
            )
        else:
            for clause in dict.fromkeys(c for c in pos if c in neg):
                problems.append(
                    Problem(
                        stage,
                        "positive/negative",
                        f"clause '{clause}' appears in both",
                        "make the negative contradict the positive",
                    )
                )
        if hard and set(hard) == set(pos):
            problems.append(
                Problem(
                    stage,
                    "positive/hard_negative",
                    "identical predicates; a near miss must differ by at least one predicate",
                    "change exactly one predicate of the positive "
                    "(e.g. 'cube lifted' -> 'cube still on the table')",
                )
            )
        if k and pos and set(pos) == set(clauses(d.triplets[k - 1].positive)):
            problems.append(
                Problem(
                    stage,
                    "positive",
                    f"reads the same as stage_{k - 1}'s, so the tracker cannot tell when one "
                    "ends and the next is done",
                    f"merge it into stage_{k - 1}, or say what changes between the two",
                )
            )
        if hard and set(hard) == set(neg):
            problems.append(
                Problem(
                    stage,
                    "negative/hard_negative",
                    "identical predicates; the hard negative must be a near miss, not a far one",
                    "copy the positive and change exactly one predicate",
                )
            )
    return problems


def check_min_stage_length(
    d: StageDictionary, min_stage_length: int = MIN_STAGE_LENGTH
) -> list[Problem]:
    """Every stage lasts at least ``min_stage_length`` frames in every demonstration."""
    problems = []
    for demo, ends in d.boundaries.items():
        prev = -1
        for k, end in enumerate(ends):
            length, start, prev = end - prev, prev + 1, end
            if length < min_stage_length:
                problems.append(
                    Problem(
                        f"stage_{k}",
                        f"boundaries.{demo}",
                        f"lasts {length} frames in demo '{demo}' (steps {start}..{end}); "
                        f"the minimum is {min_stage_length}",
                        "merge it into a neighbouring stage or re-segment the demonstration",
                    )
                )
    return problems


def check_appearance_words(d: StageDictionary) -> list[Problem]:
    """No colour/texture/appearance words (whole words, any case) in any triplet text."""
    problems = []
    for k, t in enumerate(d.triplets):
        for name, text in zip(TRIPLET_FIELDS, t.texts(), strict=True):
            found = dict.fromkeys(m.group(0).lower() for m in _APPEARANCE.finditer(text))
            if found:
                words = ", ".join(f"'{w}'" for w in found)
                problems.append(
                    Problem(
                        f"stage_{k}",
                        name,
                        f"appearance words {words}",
                        "use spatial/contact wording; refer to the object by its role or "
                        "position: 'the cube on top of the bar'",
                    )
                )
    return problems


def check_completeness(d: StageDictionary) -> list[Problem]:
    """All K stages have three real texts; ``targets`` and ``boundaries`` have K entries."""
    num = d.num_stages
    problems = []
    if num == 0:
        problems.append(Problem(None, "triplets", "no stages", "list stages stage_0..stage_K-1"))
    if d.targets is not None and len(d.targets) != num:
        problems.append(
            Problem(
                None,
                "targets",
                f"has {len(d.targets)} entries for {num} stages",
                "give one target per stage",
            )
        )
    for demo, ends in d.boundaries.items():
        if len(ends) != num:
            problems.append(
                Problem(
                    None,
                    f"boundaries.{demo}",
                    f"lists {len(ends)} end steps for {num} stages",
                    "give one end step per stage",
                )
            )
    for k, t in enumerate(d.triplets):
        for name, text in zip(TRIPLET_FIELDS, t.texts(), strict=True):
            if not text.strip():
                problems.append(
                    Problem(
                        f"stage_{k}",
                        name,
                        "is empty",
                        "write the geometric/contact predicates for this stage",
                    )
                )
            elif match := _PLACEHOLDER.search(text):
                problems.append(
                    Problem(
                        f"stage_{k}",
                        name,
                        f"placeholder text '{match.group(0)}'",
                        "replace the placeholder with the actual predicates",
                    )
                )
    return problems


def _stage_index(problem: Problem) -> int:
    match = re.fullmatch(r"stage_(\d+)", problem.stage or "")
    return int(match.group(1)) if match else -1


def check_dictionary(d: StageDictionary, min_stage_length: int = MIN_STAGE_LENGTH) -> list[Problem]:
    """Run all four filters; problems in stage order (dictionary-level ones first)."""
    problems = [
        *check_completeness(d),
        *check_mutual_exclusivity(d),
        *check_appearance_words(d),
        *check_min_stage_length(d, min_stage_length),
    ]
    return sorted(problems, key=_stage_index)
