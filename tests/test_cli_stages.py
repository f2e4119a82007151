"""`evovla stages check`: exit codes 0/1/2, one line per problem, the JSON line on stdout."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from evovla_sb3.cli import app
from evovla_sb3.stages.dictionary import StageDictionary, Triplet

runner = CliRunner()


def _dictionary(**triplet_changes) -> StageDictionary:
    triplets = [
        Triplet(
            "gripper open; fingertips level with the target cube",
            "gripper far above the table; no object between the fingers",
            "gripper open; fingertips level with the bar",
        ),
        Triplet(
            "gripper closed on the target cube; both pads in contact; cube lifted more than 5 cm",
            "gripper open; no contact with any object; far from the cube",
            "gripper closed on the target cube; both pads in contact; cube still on the table",
        ),
        Triplet(
            "target cube resting on top of the bar; gripper open",
            "target cube held in the gripper; cube not touching the bar",
            "target cube resting on top of the bar; gripper closed",
        ),
    ]
    for k, text in triplet_changes.items():
        triplets[int(k.removeprefix("stage_"))] = text
    return StageDictionary(
        "stack",
        "Pick up the cube and put it on top of the bar.",
        triplets,
        targets=["cube_b", "cube_b", "bar"],
        boundaries={"demo_0": [9, 24, 40], "demo_1": [7, 20, 33]},
    )


@pytest.fixture
def clean_file(tmp_path):
    return _dictionary().save(tmp_path / "clean.json")


@pytest.fixture
def bad_file(tmp_path):
    """Three problems: a shared clause and an appearance word in stage_1, a TODO in stage_2."""
    d = _dictionary(
        stage_1=Triplet(
            "gripper closed on the red cube; both pads in contact",
            "gripper open; both pads in contact",
            "gripper closed on the cube; one pad in contact",
        ),
        stage_2=Triplet("TODO", "target cube held in the gripper", "cube on the table"),
    )
    return d.save(tmp_path / "bad.json")


def _lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.strip()]


def _check(*args: str):
    return runner.invoke(app, ["stages", "check", *map(str, args)])


def test_clean_file_exits_0(clean_file):
    result = _check(clean_file)
    assert result.exit_code == 0, result.output
    assert result.stdout == ""
    assert f"{clean_file}: clean (3 stages)" in result.stderr


def test_clean_file_json(clean_file):
    result = _check(clean_file, "--json")
    assert result.exit_code == 0, result.output
    lines = _lines(result.stdout)
    assert len(lines) == 1
    assert json.loads(lines[0]) == {
        "file": str(clean_file),
        "num_stages": 3,
        "clean": True,
        "problems": [],
    }


def test_problems_exit_1_one_line_each(bad_file):
    result = _check(bad_file)
    assert result.exit_code == 1, result.output
    lines = _lines(result.stdout)
    assert len(lines) == 3
    assert all(line.startswith(f"{bad_file}: stage_") and "; fix: " in line for line in lines)
    assert "stage_1 positive/negative: clause 'both pads in contact' appears in both" in lines[0]
    assert "stage_1 positive: appearance words 'red'" in lines[1]
    assert "stage_2 positive: placeholder text 'TODO'" in lines[2]
    assert "3 problem(s)" in result.stderr and "2 of 3 stages" in result.stderr


def test_problems_json(bad_file):
    result = _check(bad_file, "--json")
    assert result.exit_code == 1, result.output
    lines = _lines(result.stdout)
    assert len(lines) == 1  # problem lines go to stderr with --json
    out = json.loads(lines[0])
    assert out["clean"] is False and out["num_stages"] == 3 and out["file"] == str(bad_file)
    assert [(p["stage"], p["field"]) for p in out["problems"]] == [
        ("stage_1", "positive/negative"),
        ("stage_1", "positive"),
        ("stage_2", "positive"),
    ]
    assert all(set(p) == {"stage", "field", "message", "fix"} for p in out["problems"])
    assert "stage_2 positive: placeholder text" in result.stderr


def test_min_stage_length_option(clean_file):
    assert _check(clean_file, "--min-stage-length", "8").exit_code == 0
    result = _check(clean_file, "--min-stage-length", "9", "--json")
    assert result.exit_code == 1
    problems = json.loads(_lines(result.stdout)[-1])["problems"]
    assert [(p["stage"], p["field"]) for p in problems] == [("stage_0", "boundaries.demo_1")]


def test_missing_file_exits_2(tmp_path):
    path = tmp_path / "nowhere.json"
    result = _check(path, "--json")
    assert result.exit_code == 2
    assert result.stdout == ""
    assert str(path) in result.stderr and "does not exist" in result.stderr


def test_invalid_json_exits_2(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text("{not json")
    result = _check(path)
    assert result.exit_code == 2
    assert "invalid JSON" in result.stderr and str(path) in result.stderr


def test_schema_violation_exits_2_naming_stage_and_field(clean_file):
    data = json.loads(clean_file.read_text())
    del data["triplets"]["stage_2"]["hard_negative"]
    clean_file.write_text(json.dumps(data))
    result = _check(clean_file)
    assert result.exit_code == 2
    assert f"{clean_file}: stage_2: field 'hard_negative'" in result.stderr


def test_bad_flag_exits_2(clean_file):
    assert _check(clean_file, "--min-stage-length", "0").exit_code == 2


def test_stages_is_a_group():
    result = runner.invoke(app, ["stages", "--help"])
    assert result.exit_code == 0
    assert "check" in result.output
