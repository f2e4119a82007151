"""Scorer base class, the batched terms, the combination (eq. 1) and the providers, by hand."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tiny_scorer import TinyScorer

from evovla_sb3.envs import make_env
from evovla_sb3.errors import InvalidConfigError
from evovla_sb3.rewards.memory import LongHorizonMemory, MemoryConfig
from evovla_sb3.rewards.poe import POEConfig
from evovla_sb3.rewards.pose import relative_pose
from evovla_sb3.rewards.scorer import ImageInputError, ImageTextScorer
from evovla_sb3.rewards.shaping import ShapingConfig, combine
from evovla_sb3.rewards.terms import CuriosityTerm, ProgressTerm, relative_pose_batch
from evovla_sb3.stages.dictionary import StageDictionary, Triplet
from evovla_sb3.wrappers.providers import (
    DiscoversePoseProvider,
    MissingPoseError,
    ObservationPoseProvider,
)


class AxisScorer(ImageTextScorer):
    """Texts and images on fixed axes, so every cosine is known by hand."""

    embed_dim = 3
    num_views = 1
    TEXTS = {"pos": [1.0, 0.0, 0.0], "neg": [0.0, 1.0, 0.0], "hard": [0.6, 0.8, 0.0]}

    def _encode_texts(self, texts):
        return torch.tensor([self.TEXTS[t] for t in texts]) * 5.0  # normalized by the base

    def _encode_images(self, images):
        # image embedding = (mean red, mean green, 0) of the first view
        x = images[:, 0].float().mean(dim=(1, 2))
        return torch.stack([x[:, 0], x[:, 1], torch.zeros(len(x))], dim=1)


def frames(red, green):
    img = np.zeros((len(red), 1, 4, 4, 3), np.uint8)
    img[:, 0, :, :, 0] = np.asarray(red)[:, None, None]
    img[:, 0, :, :, 1] = np.asarray(green)[:, None, None]
    return img


def test_similarities_are_cosines_computed_by_hand():
    scorer = AxisScorer()
    d = StageDictionary("t", "do it", [Triplet("pos", "neg", "hard")])
    sims, emb = scorer.similarities(frames([100, 30], [0, 40]), d)
    assert sims.shape == (2, 1, 3)
    # image 0 = (1, 0, 0): cos with pos 1, neg 0, hard 0.6
    np.testing.assert_allclose(sims[0, 0], [1.0, 0.0, 0.6], atol=1e-6)
    # image 1 = (0.6, 0.8, 0): pos 0.6, neg 0.8, hard 0.36 + 0.64 = 1.0
    np.testing.assert_allclose(sims[1, 0], [0.6, 0.8, 1.0], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(emb, axis=1), 1.0, atol=1e-6)


def test_texts_are_encoded_once_per_dictionary_and_per_text():
    scorer = AxisScorer()
    d = StageDictionary("t", "do it", [Triplet("pos", "neg", "hard")] * 2)
    for _ in range(5):
        scorer.similarities(frames([1], [2]), d)
    assert scorer.text_encoder_calls == 1 and scorer.image_encoder_calls == 5
    scorer.encode_texts(["pos", "hard"])  # cached texts: no new call
    assert scorer.text_encoder_calls == 1


@pytest.mark.parametrize(
    ("images", "match"),
    [
        (np.zeros((2, 1, 4, 4, 3), np.float32), "uint8"),
        (np.zeros((2, 4, 4), np.uint8), "shape"),
        (np.zeros((2, 1, 4, 4, 3), np.uint8), "2 camera view"),
    ],
)
def test_bad_images_name_the_fix(images, match):
    with pytest.raises(ImageInputError, match=match):
        TinyScorer(num_views=2).encode_images(images)


def test_combine_is_paper_eq1_by_hand():
    shaped, intrinsic = combine([1.0, 0.0], [0.05, -0.01], [0.1, 0.0], [0.02, 0.3], rho=0.6)
    np.testing.assert_allclose(intrinsic, [0.17, 0.29])
    np.testing.assert_allclose(shaped, [1.0 + 0.6 * 0.17, 0.6 * 0.29])


def test_relative_pose_batch_groups_rows_by_symmetry():
    rng = np.random.default_rng(0)
    n = 6
    p, op = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    q, oq = rng.normal(size=(n, 4)), rng.normal(size=(n, 4))
    sym = [4, 1, 2, 4, 1, 2]
    z = relative_pose_batch(p, q, op, oq, sym)
    for i in range(n):
        np.testing.assert_allclose(
            z[i], relative_pose(p[i : i + 1], q[i : i + 1], op[i : i + 1], oq[i : i + 1], sym[i])[0]
        )


def test_curiosity_term_skips_envs_without_a_previous_or_valid_pose():
    term = CuriosityTerm(3, POEConfig(width=16, batch_size=4, replay_size=32), seed=0)
    z0 = np.zeros((3, 6))
    term.observe(z0, np.array([True, True, False]))
    z1 = np.full((3, 6), 0.01)
    out = term.step(np.zeros((3, 7)), z1, valid=np.array([True, False, True]))
    # env 0 only: env 1 invalid this step, env 2 has no previous pose
    assert out["r_cur"][0] > 0 and out["r_cur"][1] == 0 and out["r_cur"][2] == 0
    assert term.model._size == 1  # one transition stored
    # untrained forward model predicts "no change": raw curiosity = eta/2 * |z1 - z0|^2
    assert out["r_cur_raw"][0] == pytest.approx(0.5 * 6 * 0.01**2, rel=1e-5)


def test_progress_term_reward_is_gate_times_base_and_trains():
    term = ProgressTerm(2, MemoryConfig(dim=8, length=4, top_k=2, gru_hidden=8, input_dim=5))
    rng = np.random.default_rng(0)
    for _ in range(20):
        out = term.step(rng.normal(size=(2, 5)), np.array([0.5, 0.0]), np.array([0.1, -0.1]))
    np.testing.assert_allclose(out["r_prog"], out["progress_gate"] * [0.5, 0.0], rtol=1e-6)
    assert out["context"].shape == (2, 2, 8) and out["mask"].all()
    assert np.isfinite(term.last_loss)


def test_reward_models_run_on_their_own_thread_count_and_restore_the_callers():
    torch_threads = torch.get_num_threads()
    term = ProgressTerm(2, MemoryConfig(dim=8, length=4, top_k=2, gru_hidden=8, input_dim=5))
    seen = []
    original = term.memory.step

    def spy(*args):
        seen.append(torch.get_num_threads())
        return original(*args)

    term.memory.step = spy
    term.step(np.zeros((2, 5)), np.zeros(2), np.zeros(2))
    assert seen == [1] and torch.get_num_threads() == torch_threads
    with pytest.raises(InvalidConfigError, match="torch_threads"):
        ShapingConfig(torch_threads=0)
    unset = ShapingConfig(torch_threads=None)
    assert ShapingConfig.from_dict(unset.to_dict()).torch_threads is None


def test_progress_term_trains_each_step_on_the_same_frames_window_sum():
    """The readout of a step learns that step's SAR window sum (memory module doc)."""
    cfg = MemoryConfig(dim=8, length=4, top_k=2, gru_hidden=8, input_dim=5, bptt_steps=2)
    term, memory = ProgressTerm(2, cfg, seed=3), LongHorizonMemory(2, cfg, seed=3)
    rng = np.random.default_rng(1)
    for _ in range(7):
        x, r, g = rng.normal(size=(2, 5)), rng.uniform(size=2), rng.normal(size=2)
        a = term.step(x, r, g)
        b = memory.step(torch.as_tensor(x, dtype=torch.float32), torch.as_tensor(r))
        assert term.last_loss == memory.learn(torch.as_tensor(g, dtype=torch.float32))
        np.testing.assert_array_equal(a["progress_gate"], b["progress_gate"].numpy())


def test_observation_and_simulator_pose_providers_agree():
    env = make_env("stack", obs_mode="both", image_size=16)
    obs, info = env.reset(seed=1)
    obs, *_, info = env.step(env.action_space.sample())
    sim = DiscoversePoseProvider(env)
    from_obs = ObservationPoseProvider.for_discoverse(env.unwrapped.object_names)
    for name in env.unwrapped.object_names:
        (a, b), (c, d) = sim(obs, info, name)
        (a2, b2), (c2, d2) = from_obs(obs, info, name)
        for x, y in ((a, a2), (c, c2)):
            np.testing.assert_allclose(x, y, atol=1e-6)
        for x, y in ((b, b2), (d, d2)):  # a quaternion and its negative are the same rotation
            assert abs(abs(np.dot(x, y)) - 1.0) < 1e-5
    assert sim.yaw_symmetry("cube_a") == 4
    with pytest.raises(MissingPoseError, match="no object"):
        sim(obs, info, "mug")
    with pytest.raises(MissingPoseError, match="no key 'state'"):
        from_obs({"proprio": obs["proprio"]}, info, "cube_a")
