"""Stage dictionary loader: round trip through ``save``/``load_dictionary``, and one
``StageDictionaryError`` naming the file, the stage and the field for each kind of bad file."""

from __future__ import annotations

import copy
import json

import pytest

from evovla_sb3.stages.dictionary import (
    StageDictionary,
    StageDictionaryError,
    Triplet,
    from_json,
    load_dictionary,
)

GOOD = {
    "task_name": "stack",
    "task_description": "Pick up the cube and put it on top of the bar.",
    "num_stages": 3,
    "triplets": {
        "stage_0": {
            "positive": "gripper open; fingertips level with the target cube",
            "negative": "gripper far above the table; no object between the fingers",
            "hard_negative": "gripper open; fingertips level with the bar",
        },
        "stage_1": {
            "positive": "gripper closed on the target cube; both pads in contact; "
            "cube lifted more than 5 cm",
            "negative": "gripper open; no contact with any object; far from the cube",
            "hard_negative": "gripper closed on the target cube; both pads in contact; "
            "cube still on the table",
        },
        "stage_2": {
            "positive": "target cube resting on top of the bar; gripper open",
            "negative": "target cube held in the gripper; cube not touching the bar",
            "hard_negative": "target cube resting on top of the bar; gripper closed",
        },
    },
    "targets": {"stage_0": "cube_b", "stage_1": "cube_b"},
    "boundaries": {"demo_0": [9, 24, 40], "demo_1": [7, 20, 33]},
}


def good() -> dict:
    return copy.deepcopy(GOOD)


def test_valid_file_round_trips(tmp_path):
    path = tmp_path / "stack.json"
    path.write_text(json.dumps(GOOD))
    d = load_dictionary(path)
    assert d.num_stages == 3 and d.source == path
    assert d.triplets[1] == Triplet(*GOOD["triplets"]["stage_1"].values())
    assert d.targets == ["cube_b", "cube_b", None]
    assert d.boundaries == GOOD["boundaries"]
    assert d.to_json() == GOOD

    saved = d.save(tmp_path / "out" / "copy.json")
    assert not list(saved.parent.glob("*.tmp"))
    again = load_dictionary(saved)
    assert again.to_json() == d.to_json()
    assert (again.task_name, again.task_description, again.triplets, again.targets) == (
        d.task_name,
        d.task_description,
        d.triplets,
        d.targets,
    )


def test_in_memory_dictionary_saves_and_loads(tmp_path):
    d = StageDictionary("t", "desc", [Triplet("gripper closed", "gripper open", "gripper half")])
    again = load_dictionary(d.save(tmp_path / "d.json"))
    assert again.triplets == d.triplets and again.targets is None and again.boundaries == {}


def test_num_stages_is_optional():
    data = good()
    del data["num_stages"]
    assert from_json(data).num_stages == 3


def _del(*keys):
    def mutate(data):
        target = data
        for key in keys[:-1]:
            target = target[key]
        del target[keys[-1]]

    return mutate


def _set(value, *keys):
    def mutate(data):
        target = data
        for key in keys[:-1]:
            target = target[key]
        target[keys[-1]] = value

    return mutate


def _rename_stage(old, new):
    def mutate(data):
        data["triplets"][new] = data["triplets"].pop(old)

    return mutate


@pytest.mark.parametrize(
    ("mutate", "stage", "field", "says"),
    [
        (_del("triplets", "stage_1", "hard_negative"), "stage_1", "hard_negative", "missing"),
        (_set(3, "triplets", "stage_2", "positive"), "stage_2", "positive", "int"),
        (_set(None, "triplets", "stage_0", "negative"), "stage_0", "negative", "string"),
        (_set("gripper open", "triplets", "stage_1"), "stage_1", "triplets", "object"),
        (_del("task_name"), None, "task_name", "missing"),
        (_set(["stack"], "task_description"), None, "task_description", "list"),
        (_set({}, "triplets"), None, "triplets", "empty"),
        (_rename_stage("stage_1", "stage_3"), "stage_1", "triplets", "0..K-1"),
        (_rename_stage("stage_2", "stage_two"), "stage_two", "triplets", "stage_0"),
        (_set(5, "num_stages"), None, "num_stages", "3 stages"),
        (_set("3", "num_stages"), None, "num_stages", "3 stages"),
        (_set([9, 24], "boundaries", "demo_0"), None, "boundaries.demo_0", "one end step"),
        (_set([9, 5, 40], "boundaries", "demo_1"), "stage_1", "boundaries.demo_1", "after"),
        (_set([9, 9, 40], "boundaries", "demo_0"), "stage_1", "boundaries.demo_0", "after"),
        (_set([9, "24", 40], "boundaries", "demo_0"), "stage_1", "boundaries.demo_0", "integer"),
        (_set(-1, "boundaries", "demo_0"), None, "boundaries.demo_0", "one end step"),
        (_set({"stage_7": "cube_b"}, "targets"), "stage_7", "targets", "not in"),
        (_set({"stage_0": 1}, "targets"), "stage_0", "targets", "string"),
        (_set(["cube_b"], "targets"), None, "targets", "map"),
    ],
)
def test_schema_violation_raises_one_error_naming_file_stage_field(
    tmp_path, mutate, stage, field, says
):
    data = good()
    mutate(data)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(StageDictionaryError) as info:
        load_dictionary(path)
    err, message = info.value, str(info.value)
    assert (err.stage, err.field) == (stage, field)
    assert message.startswith(str(path))
    assert f"field '{field}'" in message and says in message
    if stage is not None:
        assert f": {stage}:" in message
    assert isinstance(err, ValueError)


def test_root_must_be_an_object(tmp_path):
    path = tmp_path / "list.json"
    path.write_text("[]")
    with pytest.raises(StageDictionaryError, match="<root>") as info:
        load_dictionary(path)
    assert str(path) in str(info.value)


def test_invalid_json_names_file_and_position(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text('{"task_name": "stack",\n  "triplets": {')
    with pytest.raises(StageDictionaryError) as info:
        load_dictionary(path)
    message = str(info.value)
    assert str(path) in message and "invalid JSON" in message and "line 2" in message
    assert info.value.field == "<json>"


def test_missing_file_names_file(tmp_path):
    path = tmp_path / "nowhere.json"
    with pytest.raises(StageDictionaryError) as info:
        load_dictionary(path)
    assert str(path) in str(info.value) and "does not exist" in str(info.value)
    assert info.value.field == "<file>"


def test_from_json_without_path_says_dictionary():
    data = good()
    del data["triplets"]["stage_0"]["positive"]
    with pytest.raises(StageDictionaryError, match=r"^<dictionary>: stage_0: field 'positive'"):
        from_json(data)


def test_a_file_that_is_not_utf8_is_one_error_naming_the_fix(tmp_path):
    path = tmp_path / "latin1.json"
    path.write_bytes(json.dumps(good()).replace("cube", "cub\u00e9").encode("latin-1"))
    with pytest.raises(StageDictionaryError, match="is not UTF-8 text .*save it as UTF-8"):
        load_dictionary(path)


def test_a_key_given_twice_is_refused_not_the_last_one_kept(tmp_path):
    text = json.dumps(good())
    path = tmp_path / "dup.json"
    path.write_text(
        text.replace('"task_name": "stack",', '"task_name": "stack", "task_name": "x",')
    )
    with pytest.raises(StageDictionaryError, match="field 'task_name': is given twice"):
        load_dictionary(path)


def test_absurd_texts_are_refused_with_the_limit(tmp_path):
    data = good()
    data["task_name"] = "x" * 10_000_000
    path = tmp_path / "huge.json"
    path.write_text(json.dumps(data))
    with pytest.raises(StageDictionaryError, match="task_name.*10,000,000 characters.*2,000"):
        load_dictionary(path)


def test_cli_check_exits_2_on_a_file_that_is_not_utf8(tmp_path):
    from typer.testing import CliRunner

    from evovla_sb3.cli.app import app

    path = tmp_path / "bad.json"
    path.write_bytes(b'{"task_name": "\xff\xfe"}')
    result = CliRunner().invoke(app, ["stages", "check", str(path)])
    assert result.exit_code == 2 and "not UTF-8" in result.output
    assert "Traceback" not in result.output
