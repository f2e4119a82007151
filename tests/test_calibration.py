"""Calibration: labels, loss, determinism, ground-truth independence, and `evovla calibrate`."""

from __future__ import annotations

import functools
import json
import shutil

import numpy as np
import pytest
import torch
from tiny_scorer import fake_embed
from typer.testing import CliRunner

from evovla_sb3.cli.app import app
from evovla_sb3.rewards import calibration, compact
from evovla_sb3.rewards.calibration import (
    CalibrationConfig,
    TextIndex,
    calibrate,
    calibration_loss,
    split_groups,
    train_evaluator,
)
from evovla_sb3.rewards.calibration_frames import FrameSet, segment_labels
from evovla_sb3.rewards.compact import CompactConfig, CompactEvaluator
from evovla_sb3.stages.dictionary import StageDictionary, Triplet
from evovla_sb3.stages.pipeline import shipped_dictionary_path


@pytest.fixture(autouse=True)
def fake_minilm(monkeypatch):
    monkeypatch.setattr(compact, "encode_with_minilm", fake_embed)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


TOY = StageDictionary(
    "toy",
    "toy task",
    [
        Triplet("above the cube", "far from the cube", "beside the cube"),
        Triplet("closed on the cube", "fingers open", "one pad on the cube"),
        Triplet("cube lifted", "cube on the table", "cube lifted 1 cm"),
    ],
)


def toy_frames(n_per_stage=12, seed=0) -> FrameSet:
    """Frames whose stage is visible (a bright square moving across the view), plus noise."""
    rng = np.random.default_rng(seed)
    images, stages = [], []
    for k in range(3):
        for _ in range(n_per_stage):
            img = rng.integers(0, 60, (2, 64, 64, 3), dtype=np.uint8)
            img[:, 8:24, 8 + 18 * k : 24 + 18 * k] = 250
            images.append(img)
            stages.append(k)
    n = len(stages)
    return FrameSet(np.asarray(images), np.asarray(stages), np.zeros(n, bool), np.arange(n))


def toy_evaluator(seed=0):
    texts = TextIndex.of(TOY).texts
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        return CompactEvaluator(
            CompactConfig(channels=(8, 8, 16, 16), view_dim=32), basis_texts=texts
        )


def test_segment_labels_by_hand():
    # stage ends (action indices) 2 and 5 in a 6-action demo: 7 observations
    stage, completion = segment_labels([2, 5], 7)
    # obs 0 (reset) .. obs 2 (after action 1): nothing completed (-1); obs 3 (after action 2)
    # .. obs 5: stage 0 completed; obs 6 (after action 5): stage 1 completed
    np.testing.assert_array_equal(stage, [-1, -1, -1, 0, 0, 0, 1])
    np.testing.assert_array_equal(completion, [0, 0, 0, 1, 0, 0, 1])


def test_text_index_merges_identical_triplets():
    d = StageDictionary("t", "t", [TOY.triplets[0], TOY.triplets[1], TOY.triplets[0]])
    index = TextIndex.of(d)
    assert len(index.texts) == 6
    assert index.same[0, 2] and not index.same[0, 1]
    np.testing.assert_array_equal(index.idx[0], index.idx[2])


def test_split_by_group_deterministic():
    held = split_groups([5, 5, 6, 7, 8, 9], 0.2, seed=1)
    assert len(held) == 1 and held == split_groups([9, 8, 7, 6, 5], 0.2, seed=1)
    assert split_groups([3], 0.2, seed=0) == set()  # one demo: nothing to hold out
    assert len(split_groups(range(2), 0.2, 0)) == 1


def test_loss_without_hard_negatives_ignores_hard_negative_text():
    index = TextIndex.of(TOY)
    emb = torch.nn.functional.normalize(
        torch.randn(6, 384, generator=torch.Generator().manual_seed(0)), dim=-1
    )
    texts = torch.nn.functional.normalize(torch.randn(len(index.texts), 384), dim=-1)
    stage = torch.tensor([0, 1, 2, 0, 1, 2])
    nm = torch.zeros(6, dtype=torch.bool)
    base, _ = calibration_loss(emb, texts, index, stage, nm, hard_negatives=False)
    moved = texts.clone()
    moved[index.idx[:, 2]] = torch.nn.functional.normalize(torch.randn(3, 384), dim=-1)
    again, _ = calibration_loss(emb, moved, index, stage, nm, hard_negatives=False)
    with_hn, _ = calibration_loss(emb, moved, index, stage, nm, hard_negatives=True)
    assert float(base) == pytest.approx(float(again))
    assert float(with_hn) != pytest.approx(float(base))


def test_training_loss_falls_and_is_deterministic():
    frames = toy_frames()
    nm = FrameSet(frames.images[:6], np.ones(6, np.int64), np.zeros(6, bool), np.zeros(6, np.int64))
    config = CalibrationConfig(epochs=6, batch_size=16, seed=3)
    a = toy_evaluator(seed=3)
    history = train_evaluator(a, TOY, frames, nm, config)
    assert history[-1] < 0.6 * history[0]
    b = toy_evaluator(seed=3)
    train_evaluator(b, TOY, frames, nm, config)
    for (name, pa), pb in zip(
        a.tower.state_dict().items(), b.tower.state_dict().values(), strict=True
    ):
        assert torch.equal(pa, pb), name
    c = toy_evaluator(seed=4)
    train_evaluator(c, TOY, frames, nm, CalibrationConfig(epochs=1, batch_size=16, seed=4))
    assert not torch.equal(next(iter(c.tower.parameters())), next(iter(a.tower.parameters())))
    # it learned the stages: the own stage wins on training frames
    sims, _ = a.similarities(frames.images, TOY)
    done = frames.stage >= 0
    assert (sims[done, :, 0].argmax(1) == frames.stage[done]).mean() > 0.9


def test_an_interrupted_training_continues_after_its_last_committed_epoch(tmp_path):
    frames = toy_frames(n_per_stage=6)
    nm = FrameSet(frames.images[:4], np.ones(4, np.int64), np.zeros(4, bool), np.zeros(4, np.int64))
    config = CalibrationConfig(epochs=4, batch_size=16, seed=3)
    straight = toy_evaluator(seed=3)
    history = train_evaluator(straight, TOY, frames, nm, config)
    steps = -(-(len(frames) + len(nm)) // 16)

    class Killed(Exception):
        pass

    seen = [0]

    def kill_in_epoch_3(n, loss):
        seen[0] += n
        if seen[0] > 2 * steps:
            raise Killed

    state = calibration.EpochState(tmp_path / "ckpt.pt.partial")
    with pytest.raises(Killed):
        train_evaluator(toy_evaluator(seed=3), TOY, frames, nm, config, kill_in_epoch_3, state)
    assert state.resumed_at == 0 and state.path.is_file()
    advanced = []
    resumed = toy_evaluator(seed=3)
    again = train_evaluator(
        resumed, TOY, frames, nm, config, lambda n, _: advanced.append(n), state
    )
    assert state.resumed_at == 2 and again == history  # two epochs were not redone
    assert advanced[0] == 2 * steps and sum(advanced) == 4 * steps  # the bar counts them
    for (name, pa), pb in zip(
        straight.tower.state_dict().items(), resumed.tower.state_dict().values(), strict=True
    ):
        assert torch.equal(pa, pb), name  # the same weights as the uninterrupted training
    # another setting does not continue that state: it trains afresh
    other = calibration.EpochState(state.path)
    train_evaluator(
        toy_evaluator(seed=3),
        TOY,
        frames,
        nm,
        CalibrationConfig(epochs=2, batch_size=16, seed=3),
        None,
        other,
    )
    assert other.resumed_at == 0


@pytest.fixture(scope="module")
def tiny_demos(tmp_path_factory):
    """Two Stack demonstrations at 64 px (about 5 s)."""
    from evovla_sb3.data.collect import collect_demos

    root = tmp_path_factory.mktemp("demos") / "stack"
    collect_demos("stack", 2, root, seed=0, image_size=64)
    return root


TINY = dict(
    epochs=1,
    batch_size=64,
    near_miss_episodes=1,
    near_miss_frames=2,
    model=CompactConfig(channels=(8, 8, 16, 16), view_dim=16),
)


def test_calibration_ignores_ground_truth(tiny_demos, tmp_path):
    """Metamorphic: identical evaluator and report with eval_only/ deleted."""
    from evovla_sb3.data.demos import load_demos
    from evovla_sb3.stages.pipeline import load_shipped_dictionary

    dictionary = load_shipped_dictionary("stack")
    config = CalibrationConfig(**TINY)
    ev1, rep1 = calibrate("stack", load_demos(tiny_demos), dictionary, config, image_size=64)
    copy = tmp_path / "no_gt"
    shutil.copytree(tiny_demos, copy)
    shutil.rmtree(copy / "eval_only")
    ev2, rep2 = calibrate("stack", load_demos(copy), dictionary, config, image_size=64)
    for pa, pb in zip(
        ev1.tower.state_dict().values(), ev2.tower.state_dict().values(), strict=True
    ):
        assert torch.equal(pa, pb)
    assert json.dumps(rep1["heldout"]) == json.dumps(rep2["heldout"])
    assert rep1["near_miss_train_frames"] > 0 and rep1["heldout_demos"] == rep2["heldout_demos"]


def run_cli(args):
    result = CliRunner().invoke(app, ["calibrate", *map(str, args)])
    return result.exit_code, result.stdout, result.stderr


def test_cli_bad_inputs_exit_2(tiny_demos, tmp_path):
    stack_dict = shipped_dictionary_path("stack")
    out = tmp_path / "ev.pt"
    code, _, err = run_cli(
        [
            "--task",
            "stack",
            "--demos",
            tmp_path / "nowhere",
            "--dictionary",
            stack_dict,
            "--out",
            out,
        ]
    )
    assert code == 2 and "does not exist" in err and "demos collect" in err
    code, _, err = run_cli(
        [
            "--task",
            "stack",
            "--demos",
            tiny_demos,
            "--dictionary",
            tmp_path / "none.json",
            "--out",
            out,
        ]
    )
    assert code == 2 and "none.json" in err
    code, _, err = run_cli(
        [
            "--task",
            "jujube_cup",
            "--demos",
            tiny_demos,
            "--dictionary",
            shipped_dictionary_path("jujube_cup"),
            "--out",
            out,
        ]
    )
    assert code == 2 and "--task stack" in err
    code, _, err = run_cli(
        [
            "--task",
            "stack",
            "--demos",
            tiny_demos,
            "--dictionary",
            shipped_dictionary_path("jujube_cup"),
            "--out",
            out,
        ]
    )
    assert code == 2 and "not 'stack'" in err
    data = json.loads(stack_dict.read_text())
    del data["events"]
    no_events = tmp_path / "no_events.json"
    no_events.write_text(json.dumps(data))
    code, _, err = run_cli(
        ["--task", "stack", "--demos", tiny_demos, "--dictionary", no_events, "--out", out]
    )
    assert code == 2 and "events" in err
    assert not out.exists()


def test_cli_json_run(tiny_demos, tmp_path, monkeypatch):
    monkeypatch.setattr(
        calibration,
        "CalibrationConfig",
        functools.partial(CalibrationConfig, **{k: v for k, v in TINY.items() if k != "epochs"}),
    )
    out = tmp_path / "sub" / "ev.pt"
    code, stdout, err = run_cli(
        [
            "--task",
            "stack",
            "--demos",
            tiny_demos,
            "--dictionary",
            shipped_dictionary_path("stack"),
            "--out",
            out,
            "--epochs",
            1,
            "--json",
        ]
    )
    assert code == 0, err
    result = json.loads(stdout.strip().splitlines()[-1])
    assert result["task"] == "stack" and result["num_stages"] == 18
    assert 0.0 <= result["own_above"] <= 1.0 and result["chance"] == pytest.approx(1 / 18)
    assert CompactEvaluator.load(out).task == "stack"


def test_frames_before_any_completion_only_push_every_stage_down():
    # a frame labelled -1 (nothing completed) has no cross-entropy: with every margin far below
    # -0.02 its loss is exactly 0, and it grows once one stage's margin rises above -0.02
    index = TextIndex.of(TOY)
    texts = torch.eye(len(index.texts), 384)
    emb = torch.nn.functional.normalize(texts[index.idx[:, 1]].sum(0, keepdim=True), dim=-1)
    stage, nm = torch.tensor([-1]), torch.zeros(1, dtype=torch.bool)
    low, _ = calibration_loss(emb, texts, index, stage, nm)
    assert float(low) == 0.0  # the image is on the negatives: s- - s+ = 1/sqrt(3) per stage
    high, _ = calibration_loss(texts[index.idx[0, :1]], texts, index, stage, nm)
    assert float(high) > 0.0  # on stage 0's positive: its margin is +1
