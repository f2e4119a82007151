"""Offline discovery, recall/precision, the shipped dictionaries, and ground-truth isolation."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from evovla_sb3.cli import app
from evovla_sb3.data.collect import collect_demos
from evovla_sb3.data.demos import EVAL_ONLY
from evovla_sb3.envs import DISCOVERSE_L
from evovla_sb3.stages.dictionary import StageDictionary, Triplet
from evovla_sb3.stages.events import Event
from evovla_sb3.stages.offline import (
    align,
    describe,
    distinguish,
    expand,
    merge_repeats,
    stage_ends,
)
from evovla_sb3.stages.pipeline import discover_folder, load_shipped_dictionary, recall_folder
from evovla_sb3.stages.qc import check_dictionary, clauses
from evovla_sb3.stages.recall import (
    match_segments,
    nearest_end,
    segments_from_ends,
    stage_recall,
    temporal_iou,
)

runner = CliRunner()
SHIPPED_STAGES = {"stack": 18, "jujube_cup": 19, "block_bridge": 79}  # one per ground-truth stage


@pytest.fixture(scope="module")
def stack_demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos") / "stack"
    collect_demos("stack", 2, out, seed=3, image_size=32)
    return out


# -- recall metric, by hand ----------------------------------------------------------------------
def test_segments_and_iou_by_hand():
    assert segments_from_ends([4, 9, 12]) == [(0, 4), (5, 9), (10, 12)]
    assert temporal_iou((0, 5), (3, 8)) == pytest.approx(3 / 9)
    assert temporal_iou((0, 4), (5, 9)) == 0.0
    assert temporal_iou((2, 7), (2, 7)) == 1.0


def test_matching_is_one_to_one_at_iou_half():
    gt = [(0, 9), (10, 19)]
    # one long discovered segment overlaps both: it may be matched to one of them at most
    assert len(match_segments(gt, [(0, 19)])) == 1
    # IoU exactly 0.5 counts, just below does not
    assert match_segments([(0, 9)], [(0, 4)]) == [(0, 0, 0.5)]
    assert match_segments([(0, 9)], [(0, 3)]) == []


def test_stage_recall_pools_over_demos_and_skips_uncompleted_stages():
    names = ["a", "b", "c"]
    gt = [[4, 9, 14], [4, 9, None]]  # demo 2 never completed stage c
    disc = [[4, 9, 14], None]  # demo 2 could not be segmented
    result = stage_recall(gt, disc, names, num_discovered_stages=3)
    assert result.gt_segments == 5 and result.matched == 3 and result.discovered_segments == 3
    assert result.recall == pytest.approx(3 / 5) and result.precision == 1.0
    assert result.stage_map == {0: 0, 1: 1, 2: 2}
    assert result.unmatched_gt == {"a": 1, "b": 1}


def test_a_merged_stage_is_mapped_by_its_end_to_the_last_gt_stage_it_covers():
    # discovered stage 1 (steps 5-10) spans GT stages 1-3 (two steps each): IoU 1/3 with each
    gt = [[4, 6, 8, 10, 19], [4, 6, 8, 11, 19]]
    disc = [[4, 10, 19], [4, 10, 19]]
    result = stage_recall(gt, disc, list("abcde"), num_discovered_stages=3)
    assert result.matched == 4 and result.end_mapped == [1]
    assert result.stage_map == {0: 0, 1: 3, 2: 4}
    # an end farther than the tolerance from every GT end stays unmapped
    far = stage_recall([[4, 30]], [[4, 15, 30]], ["a", "b"], num_discovered_stages=3)
    assert 1 not in far.stage_map and far.end_mapped == []
    assert nearest_end([4, None, 14], 12) == 2 and nearest_end([4, 22], 13) is None


def test_alignment_merges_extra_and_bridges_missing_events():
    reference = ["arrive", "closed", "squeezed", "arrive-held"]
    assert align(["arrive", "closed", "squeezed", "arrive-held"], reference) == [0, 1, 2, 3]
    assert align(["arrive", "arrive", "closed", "squeezed", "arrive-held"], reference)[1:] == [
        2,
        3,
        4,
    ]
    assert align(["arrive", "squeezed", "arrive-held"], reference) == [0, None, 1, 2]


def test_repeated_events_that_read_the_same_become_one_stage():
    above = Triplet("gripper 3 to 10 cm above the bar A", "gripper far away", "gripper beside it")
    level = Triplet("pads level with the bar A", "gripper far away", "pads above the bar A")
    assert merge_repeats([above, above, above, level, above]) == [[0, 1, 2], [3], [4]]
    # a merged stage stores its run of labels; segmentation aligns them all and ends the stage
    # at the run's first event (the last stage at the demonstration's end)
    labels, firsts = expand(["arrive|arrive|arrive", "arrive", "closed|closed"])
    assert labels == ["arrive"] * 4 + ["closed"] * 2 and firsts == [0, 3, 4]
    assert stage_ends([5, 9, 14, 20, 26, 31], firsts) == [5, 20, 31]


def test_repeated_readings_are_told_apart_by_what_was_measured():
    # an approach in two moves (7 cm, then 4.2 cm above the bar, centred), then a second
    # hover at the same height: the first two differ by height, the last two stay one stage
    arrive = dict(kind="arrive", obj="bar_a", offset=0.003, opening=0.06)
    events = [
        Event(10, height=0.07, **arrive),
        Event(20, height=0.042, **arrive),
        Event(28, height=0.044, **arrive),
        Event(36, kind="closed", obj="bar_a"),
    ]
    described = [describe(e, None, None) for e in events]
    assert described[0] == described[1] == described[2]  # the event kinds alone read the same
    told = distinguish(described, events)
    assert merge_repeats(told) == [[0], [1, 2], [3]]
    assert "7 cm above the bar A" in told[0].positive and "centred over" in told[0].positive
    assert told[3] == described[3]  # a stage that reads differently keeps its words
    assert check_dictionary(StageDictionary("t", "do it", [told[0], told[1], told[3]])) == []
    # a release and then opening wide: the same event kind, told apart by the finger opening
    opened = [
        Event(5, kind="opened", obj="cup", opening=0.048),
        Event(13, kind="opened", obj="cup", opening=0.08),
    ]
    words = distinguish([describe(e, None, None) for e in opened], opened)
    assert merge_repeats(words) == [[0], [1]] and "8 cm apart" in words[1].positive


def test_qc_rejects_a_stage_that_reads_like_the_previous_one():
    above = Triplet("fingers open; gripper above the bar A", "fingers closed", "gripper beside it")
    lift = Triplet("the bar A lifted", "the bar A on the table", "the bar A lifted 1 cm")
    d = StageDictionary("t", "do it", [above, above, lift])
    problems = check_dictionary(d)
    assert [(p.stage, p.field) for p in problems] == [("stage_1", "positive")]
    assert "stage_0" in problems[0].message and "merge" in problems[0].fix


# -- offline discovery on real demonstrations ----------------------------------------------------
def test_offline_discovery_finds_the_stages(stack_demos):
    dictionary = discover_folder("stack", stack_demos)
    assert dictionary.num_stages == 18
    assert check_dictionary(dictionary) == []
    assert set(dictionary.targets) <= {"cube_a", "cube_b", "cube_c"}
    assert len(dictionary.boundaries) == 2 and len(dictionary.events) == 18
    for t in dictionary.triplets:
        pos, hard, neg = (
            set(clauses(t.positive)),
            set(clauses(t.hard_negative)),
            set(clauses(t.negative)),
        )
        assert len(pos - hard) == 1 and len(hard - pos) == 1  # one predicate differs
        assert not pos & neg
    result = recall_folder("stack", dictionary, stack_demos)
    assert result.recall >= 0.9 and result.precision >= 0.9


def test_discovery_ignores_ground_truth(stack_demos, tmp_path):
    """Metamorphic: deleting or randomizing eval_only/ leaves discovery's output unchanged."""
    reference = json.dumps(discover_folder("stack", stack_demos).to_json(), sort_keys=True)
    copy = tmp_path / "copy"
    shutil.copytree(stack_demos, copy)
    rng = np.random.default_rng(0)
    for path in (copy / EVAL_ONLY).glob("episode_*.npz"):
        with np.load(path) as data:
            fake = {k: rng.integers(-1, 18, data[k].shape) for k in data.files}
        np.savez(path, **fake)
    assert json.dumps(discover_folder("stack", copy).to_json(), sort_keys=True) == reference
    shutil.rmtree(copy / EVAL_ONLY)
    assert json.dumps(discover_folder("stack", copy).to_json(), sort_keys=True) == reference


def test_discover_and_recall_cli(stack_demos, tmp_path):
    out = tmp_path / "stack.json"
    result = runner.invoke(
        app,
        [
            "stages",
            "discover",
            "--task",
            "stack",
            "--demos",
            str(stack_demos),
            "--out",
            str(out),
            "--json",
        ],
    )
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout.splitlines()[-1])["num_stages"] == 18
    recall = runner.invoke(
        app,
        [
            "stages",
            "recall",
            "--task",
            "stack",
            "--dictionary",
            str(out),
            "--demos",
            str(stack_demos),
            "--json",
        ],
    )
    assert recall.exit_code == 0, recall.output
    line = json.loads(recall.stdout.splitlines()[-1])
    assert 0.9 <= line["recall"] <= 1.0 and line["num_gt_stages"] == 18
    assert len(line["stage_map"]) >= 16


def _discover(task: str, demos, out, *extra: str, **kwargs):
    args = ["stages", "discover", "--task", task, "--demos", str(demos), "--out", str(out)]
    return runner.invoke(app, [*args, *extra], **kwargs)


def test_discover_cli_bad_input(stack_demos, tmp_path):
    out = tmp_path / "x.json"
    wrong_task = _discover("jujube_cup", stack_demos, out)
    assert wrong_task.exit_code == 2 and "holds demonstrations of 'stack'" in wrong_task.output
    missing = _discover("stack", tmp_path / "none", out)
    assert missing.exit_code == 2 and "does not exist" in missing.output
    no_key = _discover(
        "stack",
        stack_demos,
        out,
        "--backend",
        "gemini",
        env={"GEMINI_API_KEY": "", "GOOGLE_API_KEY": ""},
    )
    assert no_key.exit_code == 2 and "GEMINI_API_KEY" in no_key.output


# -- the shipped dictionaries --------------------------------------------------------------------
@pytest.mark.parametrize("task", DISCOVERSE_L)
def test_shipped_dictionaries_load_and_pass_qc(task):
    dictionary = load_shipped_dictionary(task)
    assert dictionary.task_name == task
    assert dictionary.num_stages == SHIPPED_STAGES[task]
    assert check_dictionary(dictionary) == []
    assert dictionary.events is not None and len(dictionary.boundaries) == 10
