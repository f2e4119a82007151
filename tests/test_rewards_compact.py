"""Compact evaluator: shapes, norms, checkpoints and their errors, the shipped Stack evaluator."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tiny_scorer import fake_embed

from evovla_sb3.errors import UnknownTaskError
from evovla_sb3.rewards import compact
from evovla_sb3.rewards.compact import (
    CompactConfig,
    CompactEvaluator,
    dictionary_fingerprint,
    load_default_evaluator,
)
from evovla_sb3.rewards.sar import stage_scores
from evovla_sb3.rewards.scorer import ImageInputError, ScorerCheckpointError
from evovla_sb3.stages.dictionary import StageDictionary, Triplet
from evovla_sb3.stages.offline import segment
from evovla_sb3.stages.pipeline import load_shipped_dictionary


@pytest.fixture
def no_minilm(monkeypatch):
    """Any attempt to load the sentence model fails the test."""

    def refuse(texts):
        raise AssertionError(f"MiniLM was asked to encode {texts[:1]}")

    monkeypatch.setattr(compact, "encode_with_minilm", refuse)


DICT = StageDictionary(
    "toy",
    "do the toy task",
    [
        Triplet("gripper above the cube", "gripper far away", "gripper beside the cube"),
        Triplet("fingers closed on the cube", "fingers open", "one pad on the cube"),
    ],
)
TEXTS = [t for tr in DICT.triplets for t in tr.texts()]


def toy_evaluator(seed=0, **config) -> CompactEvaluator:
    names = [*TEXTS, DICT.task_description]
    table = dict(zip(names, fake_embed(names), strict=True))
    torch.manual_seed(seed)
    return CompactEvaluator(
        CompactConfig(**config),
        text_table=table,
        basis_texts=TEXTS,
        instruction=DICT.task_description,
        fingerprint=dictionary_fingerprint(DICT),
    )


def frames(n=3, h=48, w=40, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (n, 2, h, w, 3), dtype=np.uint8)


def test_shapes_and_unit_norm(no_minilm):
    ev = toy_evaluator()
    emb = ev.encode_images(frames(h=48, w=40))  # any H, W: resized by area inside
    assert emb.shape == (3, 384)
    np.testing.assert_allclose(np.linalg.norm(emb, axis=1), 1.0, atol=1e-5)
    texts = ev.stage_texts(DICT)
    assert texts.shape == (2, 3, 384)
    np.testing.assert_allclose(np.linalg.norm(texts, axis=-1), 1.0, atol=1e-5)
    sims, image_emb = ev.similarities(frames(), DICT)
    assert sims.shape == (3, 2, 3)
    np.testing.assert_allclose(sims, np.einsum("nd,ktd->nkt", image_emb, texts), atol=1e-6)
    assert ev.matches(DICT) and ev.instruction_embedding().shape == (384,)


def test_resizing_matches_native_resolution(no_minilm):
    ev = toy_evaluator()
    small = frames(h=64, w=64)
    big = np.repeat(np.repeat(small, 2, axis=2), 2, axis=3)  # 128 px, each pixel doubled
    np.testing.assert_allclose(ev.encode_images(big), ev.encode_images(small), atol=1e-5)


def test_older_checkpoints_without_a_stem_stride_load_with_the_5x5_stem(tmp_path, no_minilm):
    ev = toy_evaluator(channels=(8, 8, 16, 16), stem_stride=2)
    state = ev.state()
    del state["config"]["stem_stride"]  # written before the option existed
    torch.save(state, tmp_path / "old.pt")
    old = CompactEvaluator.load(tmp_path / "old.pt")
    assert old.config.stem_stride == 2
    np.testing.assert_allclose(old.encode_images(frames()), ev.encode_images(frames()), atol=1e-6)
    with pytest.raises(ValueError, match="stem_stride"):
        CompactConfig(stem_stride=3)
    assert CompactConfig(image_size=32, channels=(8, 8, 8, 8), stem_stride=4).downsampling == 32
    with pytest.raises(ValueError, match="must divide image_size"):
        CompactConfig(image_size=32, channels=(8, 8, 8, 8, 8), stem_stride=4)  # 4 * 2^4 = 64


def test_text_transform_matches_hand_computation(no_minilm):
    # sentence embeddings of one dictionary are alike: a shared direction plus small differences
    rng = np.random.default_rng(0)
    raw = rng.normal(size=384) + 0.3 * rng.normal(size=(len(TEXTS), 384))
    raw = (raw / np.linalg.norm(raw, axis=1, keepdims=True)).astype(np.float32)
    table = dict(zip(TEXTS, raw, strict=True))

    def unit(x):
        return x / np.linalg.norm(x, axis=1, keepdims=True)

    whiten = CompactEvaluator(CompactConfig(ridge=0.3), text_table=table, basis_texts=TEXTS)
    c = raw.astype(np.float64) - raw.mean(0)
    _, s, vt = np.linalg.svd(c, full_matrices=False)
    expected = unit(((c @ vt.T) / np.sqrt(s**2 + (0.3 * s[0]) ** 2)) @ vt)
    np.testing.assert_allclose(whiten.encode_texts(TEXTS), expected, atol=1e-5)
    off = ~np.eye(len(TEXTS), dtype=bool)
    t = whiten.encode_texts(TEXTS)
    assert (t @ t.T)[off].max() < 0.5 < (raw @ raw.T)[off].min()  # the texts move apart
    centre = CompactEvaluator(
        CompactConfig(text_transform="center"), text_table=table, basis_texts=TEXTS
    )
    np.testing.assert_allclose(centre.encode_texts(TEXTS), unit(c), atol=1e-5)


def test_needs_two_views(no_minilm):
    with pytest.raises(ImageInputError, match="2 camera view"):
        toy_evaluator().encode_images(frames()[:, :1])


def test_save_load_round_trip_identical_scores(tmp_path, no_minilm):
    ev = toy_evaluator(seed=3)
    path = ev.save(tmp_path / "ev.pt")
    assert not (tmp_path / "ev.pt.tmp").exists()
    loaded = CompactEvaluator.load(path)
    images = frames(5)
    np.testing.assert_array_equal(
        loaded.similarities(images, DICT)[0], ev.similarities(images, DICT)[0]
    )
    assert loaded.fingerprint == ev.fingerprint and loaded.instruction == ev.instruction


def test_checkpoint_errors(tmp_path, no_minilm):
    missing = tmp_path / "nope.pt"
    with pytest.raises(ScorerCheckpointError, match=r"nope\.pt.*not found.*evovla calibrate"):
        CompactEvaluator.load(missing)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(ScorerCheckpointError, match=r"garbage\.pt.*cannot be read"):
        CompactEvaluator.load(garbage)
    ev = toy_evaluator()
    state = ev.state()
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": state["state_dict"]}, foreign)
    with pytest.raises(ScorerCheckpointError, match="not a compact-evaluator checkpoint"):
        CompactEvaluator.load(foreign)
    for name, edit in [
        ("shape.pt", lambda s: s["config"].update(view_dim=99)),  # weights of another width
        ("keys.pt", lambda s: s["state_dict"].pop(next(iter(s["state_dict"])))),
        ("config.pt", lambda s: s.pop("config")),
    ]:
        bad = ev.state()
        edit(bad)
        torch.save(bad, tmp_path / name)
        with pytest.raises(ScorerCheckpointError, match=rf"{name}.*architecture.*recalibrate"):
            CompactEvaluator.load(tmp_path / name)


@pytest.mark.parametrize("task", ["stack", "jujube_cup", "block_bridge"])
def test_each_shipped_evaluator_was_calibrated_for_the_shipped_dictionary(task):
    # a regenerated dictionary (`evovla stages ship`) needs its evaluator recalibrated
    assert load_default_evaluator(task).matches(load_shipped_dictionary(task))


def test_unknown_task():
    with pytest.raises(UnknownTaskError):
        load_default_evaluator("stacking")


def fresh_demo(env, seed):
    """One expert episode with both cameras, in the training view of a Demo."""
    from evovla_sb3.data.collect import expert_demo

    return expert_demo(env, seed, index=0)[0]


def test_shipped_stack_evaluator_scores_own_segment(make, no_minilm):
    """On a demonstration it never saw, the shipped evaluator ranks each frame's own stage far
    above chance, and u_k > 0.7 on most frames of segment k (no MiniLM load needed)."""
    from evovla_sb3.envs.tasks.stack import StackEnv
    from evovla_sb3.rewards.calibration import TextIndex
    from evovla_sb3.rewards.calibration_frames import segment_labels

    ev = load_default_evaluator("stack")
    dictionary = load_shipped_dictionary("stack")
    assert ev.matches(dictionary)
    env = make("stack", obs_mode="both", image_size=128)
    demo = fresh_demo(env, seed=424242)
    ends = segment(demo, dictionary.events, StackEnv.object_names)
    assert ends is not None
    stage, _ = segment_labels(ends, len(demo.actions) + 1)
    images = np.stack([demo.observations["image"], demo.observations["wrist_image"]], axis=1)
    done = stage >= 0  # frames after the first completion (label: the latest completed stage)
    stage, images = stage[done], images[done]
    sims, _ = ev.similarities(images, dictionary)
    u = stage_scores(sims)
    same = TextIndex.of(dictionary).same
    top1 = same[u.argmax(1), stage].mean()
    chance = 1 / dictionary.num_stages
    assert top1 > 5 * chance
    assert (u[np.arange(len(stage)), stage] > 0.7).mean() > 0.6
