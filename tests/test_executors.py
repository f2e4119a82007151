"""Chunk executors: first action (what PPO trains) and ACT's temporal ensemble."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from evovla_sb3.evaluation.executors import (
    ExecutorError,
    FirstAction,
    TemporalEnsemble,
    make_executor,
)


class ScriptedPolicy:
    """A policy whose chunk at call j is ``j + offset`` (offset k for the chunk's k-th row)."""

    chunk_size = 3

    def __init__(self):
        self.calls = 0

    def set_training_mode(self, mode: bool) -> None:
        pass

    def predict_action_chunk(self, obs):
        n = len(obs["x"])
        chunk = self.calls + np.arange(self.chunk_size, dtype=np.float32) / 10
        self.calls += 1
        return th.as_tensor(np.tile(chunk[None, :, None], (n, 1, 2)))


class Model:
    action_space = spaces.Box(-100.0, 100.0, (2,), np.float32)

    def __init__(self):
        self.policy = ScriptedPolicy()

    def predict(self, obs, deterministic=True):
        return np.full((len(obs["x"]), 2), 7.0, np.float32), None


OBS = {"x": np.zeros((2, 1))}


def test_first_action_is_the_models_prediction():
    assert np.all(FirstAction(Model())(OBS) == 7.0)


def test_ensemble_averages_every_prediction_for_the_current_step():
    ens = TemporalEnsemble(Model(), decay=0.0)
    ens.reset(2)
    # step 0: only chunk 0 predicts it (row 0 = 0.0)
    np.testing.assert_allclose(ens(OBS), 0.0)
    # step 1: chunk 0 row 1 (0.1) and chunk 1 row 0 (1.0)
    np.testing.assert_allclose(ens(OBS), (0.1 + 1.0) / 2)
    # step 2: chunk 0 row 2 (0.2), chunk 1 row 1 (1.1), chunk 2 row 0 (2.0)
    np.testing.assert_allclose(ens(OBS), (0.2 + 1.1 + 2.0) / 3)
    # step 3: chunk 0 has run out (C = 3)
    np.testing.assert_allclose(ens(OBS), (1.2 + 2.1 + 3.0) / 3)


def test_ensemble_weights_favour_the_oldest_prediction_as_act_does():
    ens = TemporalEnsemble(Model(), decay=1.0)
    ens.reset(1)
    obs = {"x": np.zeros((1, 1))}
    ens(obs)
    w_old, w_new = 1.0, np.exp(-1.0)  # ACT: exp(-m i), i = 0 the oldest
    np.testing.assert_allclose(ens(obs)[0, 0], (0.1 * w_old + 1.0 * w_new) / (w_old + w_new))


def test_a_finished_episode_drops_its_history():
    ens = TemporalEnsemble(Model(), decay=0.0)
    ens.reset(2)
    ens(OBS)
    ens.episode_done(np.array([True, False]))
    out = ens(OBS)
    assert out[0, 0] == pytest.approx(1.0)  # only the new chunk
    assert out[1, 0] == pytest.approx((0.1 + 1.0) / 2)


def test_bad_executors_are_refused():
    with pytest.raises(ExecutorError, match="choose one of first, ensemble"):
        make_executor("average", Model())
    with pytest.raises(ExecutorError, match="horizon=4"):
        TemporalEnsemble(Model(), horizon=4)

    class Plain:
        policy = object()

    with pytest.raises(ExecutorError, match="use executor 'first'"):
        TemporalEnsemble(Plain())
