"""QC filters over stage dictionaries: each filter catches a crafted bad dictionary and passes a
clean one."""

from __future__ import annotations

import dataclasses

import pytest

from evovla_sb3.stages.dictionary import StageDictionary, Triplet
from evovla_sb3.stages.qc import (
    Problem,
    check_appearance_words,
    check_completeness,
    check_dictionary,
    check_min_stage_length,
    check_mutual_exclusivity,
    clauses,
)

CLEAN_TRIPLETS = [
    Triplet(
        "gripper open; fingertips level with the target cube; cube between the fingers",
        "gripper far above the table; no object between the fingers",
        "gripper open; fingertips level with the target cube; cube outside the fingers",
    ),
    Triplet(
        "gripper closed on the target cube; both pads in contact; cube lifted more than 5 cm",
        "gripper open; no contact with any object; far from the cube",
        "gripper closed on the target cube; both pads in contact; cube still on the table",
    ),
    Triplet(
        "target cube resting on top of the bar; gripper open; no contact between fingers and cube",
        "target cube held in the gripper; cube not touching the bar",
        "target cube resting on top of the bar; gripper closed; fingers still touching the cube",
    ),
]


def clean_dictionary(**changes) -> StageDictionary:
    """A 3-stage pick-and-place dictionary that passes every filter; ``changes`` replace fields."""
    d = StageDictionary(
        task_name="stack",
        task_description="Pick up the cube and put it on top of the bar.",
        triplets=list(CLEAN_TRIPLETS),
        targets=["cube_b", "cube_b", "bar"],
        boundaries={"demo_0": [9, 24, 40], "demo_1": [7, 20, 33]},
    )
    return dataclasses.replace(d, **changes)


def with_text(stage: int, field: str, text: str) -> StageDictionary:
    """The clean dictionary with one triplet text replaced."""
    triplets = list(CLEAN_TRIPLETS)
    triplets[stage] = dataclasses.replace(triplets[stage], **{field: text})
    return clean_dictionary(triplets=triplets)


def where(problems: list[Problem]) -> list[tuple[str | None, str]]:
    return [(p.stage, p.field) for p in problems]


def test_clean_dictionary_passes_every_filter():
    d = clean_dictionary()
    assert check_dictionary(d) == []
    assert check_mutual_exclusivity(d) == []
    assert check_min_stage_length(d) == []
    assert check_appearance_words(d) == []
    assert check_completeness(d) == []


def test_problem_str_is_one_line_naming_stage_field_and_fix():
    problem = Problem(
        "stage_3",
        "positive/negative",
        "clause 'fingers closed' appears in both",
        "make the negative contradict the positive",
    )
    assert str(problem) == (
        "stage_3 positive/negative: clause 'fingers closed' appears in both; "
        "fix: make the negative contradict the positive"
    )
    assert "\n" not in str(Problem(None, "targets", "has 2 entries for 3 stages", "add one"))
    assert str(Problem(None, "targets", "m", "f")).startswith("<dictionary> targets: m")


# --- mutual exclusivity -------------------------------------------------------------------------


def test_clauses_split_on_semicolons_and_sentence_ends_and_normalize():
    text = "Gripper  CLOSED on the cube;both pads in contact. Cube lifted 5.5 cm!"
    assert clauses(text) == [
        "gripper closed on the cube",
        "both pads in contact",
        "cube lifted 5.5 cm",
    ]


def test_shared_clause_between_positive_and_negative_fails():
    d = with_text(1, "negative", "gripper open; Both  pads in contact. far from the cube")
    problems = check_mutual_exclusivity(d)
    assert where(problems) == [("stage_1", "positive/negative")]
    assert "'both pads in contact'" in problems[0].message
    assert "contradict" in problems[0].fix


def test_identical_positive_and_negative_fail():
    d = with_text(0, "negative", CLEAN_TRIPLETS[0].positive.upper() + ".")
    problems = check_mutual_exclusivity(d)
    assert where(problems) == [("stage_0", "positive/negative")]
    assert "identical" in problems[0].message


def test_hard_negative_identical_to_positive_fails():
    text = (
        "Target cube resting on top of the bar. Gripper open;no contact between fingers and cube."
    )
    d = with_text(2, "hard_negative", text)
    problems = check_mutual_exclusivity(d)
    assert where(problems) == [("stage_2", "positive/hard_negative")]
    assert "one predicate" in problems[0].message


def test_hard_negative_identical_to_negative_fails():
    d = with_text(1, "hard_negative", CLEAN_TRIPLETS[1].negative)
    assert where(check_mutual_exclusivity(d)) == [("stage_1", "negative/hard_negative")]


def test_hard_negative_may_share_clauses_with_positive():
    pos, _, hard = CLEAN_TRIPLETS[1].texts()
    assert set(clauses(pos)) & set(clauses(hard))  # a near miss: all but one predicate shared
    assert check_mutual_exclusivity(clean_dictionary()) == []


# --- minimum stage length -----------------------------------------------------------------------


def test_short_stage_fails_with_demo_and_length():
    d = clean_dictionary(boundaries={"demo_0": [9, 24, 40], "demo_1": [7, 11, 33]})
    problems = check_min_stage_length(d)
    assert where(problems) == [("stage_1", "boundaries.demo_1")]
    assert "4 frames" in problems[0].message and "demo_1" in problems[0].message


@pytest.mark.parametrize(("first_end", "ok"), [(4, False), (5, True)])
def test_stage_zero_counts_from_step_zero(first_end, ok):
    d = clean_dictionary(boundaries={"demo_0": [first_end, 24, 40]})
    assert (check_min_stage_length(d) == []) is ok


def test_min_stage_length_is_a_parameter():
    d = clean_dictionary()  # demo_1 stage_0 lasts 8 frames
    assert check_min_stage_length(d, min_stage_length=8) == []
    assert where(check_min_stage_length(d, min_stage_length=9)) == [
        ("stage_0", "boundaries.demo_1")
    ]
    assert check_dictionary(d, min_stage_length=9) != []


def test_no_boundaries_nothing_to_check():
    assert check_min_stage_length(clean_dictionary(boundaries={})) == []


# --- appearance words ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("stage", "field", "text", "word"),
    [
        (2, "hard_negative", "the red cube resting on top of the bar; gripper closed", "red"),
        (0, "positive", "gripper open above the Shiny cube", "shiny"),
        (1, "negative", "gripper open; GREY bar far from the fingers", "grey"),
        (1, "positive", "gripper closed on the transparent cup", "transparent"),
        (0, "negative", "gripper over the coloured block", "coloured"),
    ],
)
def test_appearance_word_fails(stage, field, text, word):
    problems = check_appearance_words(with_text(stage, field, text))
    assert where(problems) == [(f"stage_{stage}", field)]
    assert f"'{word}'" in problems[0].message
    assert "position" in problems[0].fix


def test_appearance_words_match_whole_words_only():
    d = with_text(0, "positive", "gripper centred above the bar; bar oriented along the edge")
    assert check_appearance_words(d) == []


def test_task_description_is_not_checked():
    d = clean_dictionary(task_description="Stack the red cube on the blue bar.")
    assert check_dictionary(d) == []


# --- completeness -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text",
    [
        "TODO",
        "gripper closed; tbd",
        "FIXME: contact predicate",
        "XXX",
        "gripper closed on ...",
        "placeholder",
        "<object> resting on top of the bar",
        "N/A",
        "Lorem ipsum dolor",
    ],
)
def test_placeholder_text_fails(text):
    problems = check_completeness(with_text(1, "hard_negative", text))
    assert where(problems) == [("stage_1", "hard_negative")]
    assert "placeholder" in problems[0].message


@pytest.mark.parametrize("text", ["", "   "])
def test_empty_text_fails(text):
    problems = check_completeness(with_text(2, "negative", text))
    assert where(problems) == [("stage_2", "negative")]
    assert "empty" in problems[0].message


def test_comparisons_are_not_templates():
    d = with_text(0, "positive", "fingertip distance < 2 cm and > 1 cm; gripper open")
    assert check_completeness(d) == []


def test_targets_must_have_one_entry_per_stage():
    problems = check_completeness(clean_dictionary(targets=["cube_b", "bar"]))
    assert where(problems) == [(None, "targets")]


def test_boundaries_must_list_one_end_per_stage():
    problems = check_completeness(clean_dictionary(boundaries={"demo_0": [9, 24]}))
    assert where(problems) == [(None, "boundaries.demo_0")]


def test_no_stages_fails():
    assert where(
        check_completeness(clean_dictionary(triplets=[], targets=None, boundaries={}))
    ) == [(None, "triplets")]


# --- all four together --------------------------------------------------------------------------


def test_check_dictionary_runs_all_filters_in_stage_order():
    triplets = list(CLEAN_TRIPLETS)
    triplets[2] = dataclasses.replace(triplets[2], positive="the red cube on top of the bar")
    triplets[0] = dataclasses.replace(triplets[0], negative="TODO")
    d = clean_dictionary(
        triplets=triplets,
        targets=["cube_b"],
        boundaries={"demo_0": [9, 12, 40]},
    )
    problems = check_dictionary(d)
    assert where(problems) == [
        (None, "targets"),
        ("stage_0", "negative"),
        ("stage_1", "boundaries.demo_0"),
        ("stage_2", "positive"),
    ]
