"""OpenCLIPScorer: loading a local checkpoint, preprocessing, caching, and its typed errors.

The checkpoint is a tiny open_clip ViT this file registers and writes itself (the machine is
offline, so no real weights exist here); the scorer must reproduce what the same model, built
directly by open_clip, gives for the same inputs.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

open_clip = pytest.importorskip("open_clip")

from evovla_sb3.errors import InvalidConfigError  # noqa: E402
from evovla_sb3.rewards.openclip_scorer import (  # noqa: E402
    OfflineWeightsError,
    OpenCLIPScorer,
    UnknownOpenCLIPModelError,
)
from evovla_sb3.rewards.scorer import ImageInputError, ScorerCheckpointError  # noqa: E402
from evovla_sb3.stages.dictionary import StageDictionary, Triplet  # noqa: E402

TINY = "evovla-test-tiny-vit"
WIDE = "evovla-test-tiny-vit-wide"  # same but vision width 96: the tiny checkpoint does not fit


def _tiny_config(vision_width: int) -> dict:
    return {
        "embed_dim": 32,
        "vision_cfg": {"image_size": 32, "layers": 2, "width": vision_width, "patch_size": 8},
        "text_cfg": {
            "context_length": 77,
            "vocab_size": 49408,
            "width": 64,
            "heads": 2,
            "layers": 2,
        },
    }


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    """Register the two tiny architectures; write a seeded TINY checkpoint; return its path."""
    root = tmp_path_factory.mktemp("openclip")
    for name, width in ((TINY, 64), (WIDE, 96)):
        (root / f"{name}.json").write_text(json.dumps(_tiny_config(width)))
        open_clip.add_model_config(root / f"{name}.json")
    with torch.random.fork_rng():
        torch.manual_seed(0)
        model = open_clip.create_model(TINY)
    path = root / "tiny_open_clip_model.bin"
    torch.save(model.state_dict(), path)
    return path


@pytest.fixture(scope="module")
def direct(ckpt):
    """The same weights built by open_clip itself, and its tokenizer."""
    model = open_clip.create_model(TINY, pretrained=str(ckpt)).eval()
    return model, open_clip.get_tokenizer(TINY)


@pytest.fixture
def scorer(ckpt):
    return OpenCLIPScorer(model_name=TINY, pretrained=ckpt)


def _frames(n: int, views: int = 2, h: int = 32, w: int = 32, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, views, h, w, 3), dtype=np.uint8)


def _by_hand(frames_view: np.ndarray) -> torch.Tensor:
    """open_clip's normalization of 32x32 frames (no resize needed): (x / 255 - mean) / std."""
    x = torch.from_numpy(frames_view).permute(0, 3, 1, 2).float() / 255.0
    mean = torch.tensor(open_clip.OPENAI_DATASET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(open_clip.OPENAI_DATASET_STD).view(1, 3, 1, 1)
    return (x - mean) / std


def _dictionary() -> StageDictionary:
    triplets = [
        Triplet("the gripper holds the red cube", "the arm is idle", "the gripper is above it"),
        Triplet("the cube is on the blue cube", "the cube is on the table", "the cube hovers"),
    ]
    return StageDictionary("stack", "Stack the red cube on the blue cube", triplets)


def test_embeddings_equal_the_directly_built_model(scorer, direct):
    model, tokenizer = direct
    frames = _frames(4)
    scorer_wrist = OpenCLIPScorer(model_name=TINY, pretrained=scorer.checkpoint_path, view=1)
    with torch.no_grad():
        want0 = torch.nn.functional.normalize(model.encode_image(_by_hand(frames[:, 0])), dim=-1)
        want1 = torch.nn.functional.normalize(model.encode_image(_by_hand(frames[:, 1])), dim=-1)
        texts = ["the cube is on the table", "the gripper is open"]
        want_t = torch.nn.functional.normalize(model.encode_text(tokenizer(texts)), dim=-1)
    emb = scorer.encode_images(frames)
    assert scorer.image_size == tuple(model.visual.image_size) == (32, 32)
    assert emb.shape == (4, 32) and scorer.embed_dim == 32
    np.testing.assert_allclose(np.linalg.norm(emb, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(emb, want0.numpy(), atol=1e-5)
    # view=1 reads the second camera, and needs two views
    assert scorer_wrist.num_views == 2
    np.testing.assert_allclose(scorer_wrist.encode_images(frames), want1.numpy(), atol=1e-5)
    with pytest.raises(ImageInputError):
        scorer_wrist.encode_images(frames[:, :1])
    text = scorer.encode_texts(texts)
    assert text.shape == (2, 32)
    np.testing.assert_allclose(text, want_t.numpy(), atol=1e-5)


def test_model_is_frozen(scorer):
    assert not scorer.model.training
    assert not any(p.requires_grad for p in scorer.model.parameters())


def test_resize_and_crop_match_open_clip_transform(scorer):
    """Non-square frames go through the same resize + center crop as open_clip's PIL pipeline."""
    from PIL import Image

    transform = open_clip.image_transform(scorer.image_size, is_train=False)
    for h, w in ((40, 56), (96, 64), (128, 128)):
        frames = _frames(2, views=1, h=h, w=w, seed=h)
        ours = scorer.preprocess(torch.from_numpy(frames))
        ref = torch.stack([transform(Image.fromarray(f)) for f in frames[:, 0]])
        assert ours.shape == ref.shape == (2, 3, 32, 32)
        # antialiased bicubic in torch vs PIL: ~0.005 apart; a squash instead of a crop is ~0.5
        assert (ours - ref).abs().mean() < 0.01, (h, w, (ours - ref).abs().mean())


def test_text_cache_and_similarities(scorer):
    d = _dictionary()
    frames = _frames(3)
    sims, emb = scorer.similarities(frames, d)
    assert scorer.text_encoder_calls == 1
    sims2, _ = scorer.similarities(frames, d)
    texts = scorer.stage_texts(d)
    scorer.encode_texts([t for tr in d.triplets for t in tr.texts()])
    assert scorer.text_encoder_calls == 1  # the whole dictionary was encoded once
    assert scorer.image_encoder_calls == 2
    assert sims.shape == (3, 2, 3) and texts.shape == (2, 3, 32)
    assert np.all(np.abs(sims) <= 1.0 + 1e-6)
    by_hand = np.array([[[float(e @ t) for t in stage] for stage in texts] for e in emb])
    np.testing.assert_allclose(sims, by_hand, atol=1e-6)
    np.testing.assert_allclose(sims2, sims, atol=1e-6)


def test_batch_equals_single_calls(scorer):
    frames = _frames(5, h=48, w=48, seed=3)
    batch = scorer.encode_images(frames)
    singles = np.concatenate([scorer.encode_images(frames[i : i + 1]) for i in range(5)])
    assert scorer.image_encoder_calls == 6
    np.testing.assert_allclose(batch, singles, atol=1e-5)


def test_bf16_close_to_fp32(ckpt, scorer):
    half = OpenCLIPScorer(model_name=TINY, pretrained=ckpt, precision="bf16")
    frames = _frames(4, seed=5)
    cos = np.sum(half.encode_images(frames) * scorer.encode_images(frames), axis=1)
    assert np.all(cos > 0.98), cos
    texts = ["the cube is on the table", "the gripper is closed"]
    cos_t = np.sum(half.encode_texts(texts) * scorer.encode_texts(texts), axis=1)
    assert np.all(cos_t > 0.98), cos_t


def test_image_size_override_interpolates_position_embedding(ckpt):
    big = OpenCLIPScorer(model_name=TINY, pretrained=ckpt, image_size=48)
    assert big.image_size == (48, 48)
    assert big.encode_images(_frames(2, h=64, w=64)).shape == (2, 32)


def test_missing_file_names_path_and_fix(tmp_path, ckpt):
    missing = tmp_path / "nope" / "open_clip_model.bin"
    with pytest.raises(ScorerCheckpointError) as err:
        OpenCLIPScorer(model_name=TINY, pretrained=missing)
    assert str(missing) in str(err.value) and "pretrained=" in str(err.value)


def test_unreadable_file(tmp_path, ckpt):
    bad = tmp_path / "garbage.bin"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ScorerCheckpointError, match="cannot be read"):
        OpenCLIPScorer(model_name=TINY, pretrained=bad)


def test_mismatched_architecture_says_which_model_fits(ckpt):
    with pytest.raises(ScorerCheckpointError) as err:
        OpenCLIPScorer(model_name=WIDE, pretrained=ckpt)
    msg = str(err.value)
    assert WIDE in msg and "shape mismatches" in msg and "visual.conv1.weight" in msg
    assert f"model_name='{TINY}'" in msg


def test_checkpoint_with_missing_keys(tmp_path, ckpt):
    state = torch.load(ckpt, weights_only=True)
    del state["text_projection"]
    state["extra.weight"] = torch.zeros(2)
    path = tmp_path / "partial.bin"
    torch.save(state, path)
    with pytest.raises(ScorerCheckpointError) as err:
        OpenCLIPScorer(model_name=TINY, pretrained=path)
    msg = str(err.value)
    assert "1 missing keys (e.g. text_projection)" in msg
    assert "1 unexpected keys (e.g. extra.weight)" in msg


def test_unknown_model_lists_available_names():
    with pytest.raises(UnknownOpenCLIPModelError) as err:
        OpenCLIPScorer(model_name="ViT-B-61", pretrained=None)
    assert "ViT-B-16" in str(err.value) and "list_models" in str(err.value)


def test_uncached_tag_fails_fast_without_network(tmp_path, monkeypatch):
    """A known tag with an empty cache raises before any download is attempted."""
    import urllib.request

    import open_clip.pretrained

    def no_network(*args, **kwargs):
        raise AssertionError("the scorer tried to download weights")

    monkeypatch.setattr(open_clip.pretrained, "hf_hub_download", no_network)
    monkeypatch.setattr(urllib.request, "urlopen", no_network)
    for tag in ("laion2b_s34b_b88k", "openai"):
        with pytest.raises(OfflineWeightsError) as err:
            OpenCLIPScorer(model_name="ViT-B-16", pretrained=tag, cache_dir=tmp_path)
        assert isinstance(err.value, ScorerCheckpointError)
        msg = str(err.value)
        assert tag in msg and "offline" in msg and "pretrained='/path/to/" in msg


@pytest.mark.parametrize(
    "kwargs", [{"precision": "fp8"}, {"view": -1}, {"image_size": 0}, {"text_batch_size": 0}]
)
def test_bad_arguments(kwargs, ckpt):
    with pytest.raises(InvalidConfigError):
        OpenCLIPScorer(model_name=TINY, pretrained=ckpt, **kwargs)
