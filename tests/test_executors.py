"""Chunk executors: first action and ACT's temporal ensemble, in evaluation and under PPO."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv
from test_policy import SMALL, FakeDictEnv

from evovla_sb3.algos import DualValuePPO
from evovla_sb3.evaluation.executors import (
    ChunkEnsemble,
    ExecutorError,
    FirstAction,
    TemporalEnsemble,
    make_executor,
)
from evovla_sb3.policies import EvoVLAPolicy
from evovla_sb3.wrappers import VecTemporalEnsemble
from evovla_sb3.wrappers.chunk import ensemble_of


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


# -- PPO acting through the ensemble ---------------------------------------------------------------
class Recording(FakeDictEnv):
    """FakeDictEnv that keeps every action it executes."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.executed: list[np.ndarray] = []

    def step(self, action):
        self.executed.append(np.array(action, np.float32))
        return super().step(action)


def test_the_ensemble_state_is_one_class_for_evaluation_and_ppo():
    ens = ChunkEnsemble(1, chunk_size=3, action_dim=1, decay=0.0)
    assert ens.newest_weight()[0] == 1.0  # the first step executes the newest chunk alone
    first = ens.push(np.array([[[0.0], [0.1], [0.2]]]))
    assert first[0, 0] == 0.0
    assert ens.newest_weight()[0] == pytest.approx(0.5)
    np.testing.assert_allclose(ens.push(np.array([[[1.0], [1.1], [1.2]]])), [[0.55]])
    with pytest.raises(ExecutorError, match="decay=-1"):
        ChunkEnsemble(1, 3, 1, decay=-1)


@pytest.mark.usefixtures("one_torch_thread")
@pytest.mark.parametrize("algo", [PPO, DualValuePPO])  # the wrapper's own pass / the algo's chunk
def test_ppo_through_the_ensemble_stores_its_sample_and_executes_the_mean_of_chunks(
    algo, monkeypatch
):
    envs = [Recording(max_steps=6, terminate_at=None) for _ in range(2)]
    venv = DummyVecEnv([lambda e=e: e for e in envs])
    model = algo(EvoVLAPolicy, venv, n_steps=8, batch_size=8, n_epochs=1, seed=0, device="cpu",
                policy_kwargs={**SMALL, "chunk_size": 3})  # fmt: skip
    wrapped = VecTemporalEnsemble(venv, model.policy, decay=0.0)
    model.set_env(wrapped)
    assert ensemble_of(model.env, model.policy) is wrapped
    passes = []
    chunk_pass = model.policy.predict_action_chunk
    counted = lambda o: passes.append(1) or chunk_pass(o)  # noqa: E731
    monkeypatch.setattr(model.policy, "predict_action_chunk", counted)
    _, callback = model._setup_learn(10_000, None)
    assert model.collect_rollouts(model.env, callback, model.rollout_buffer, model.n_steps)
    # DualValuePPO hands the chunk of its own forward pass over; PPO's wrapper runs one per step
    assert len(passes) == (0 if algo is DualValuePPO else model.n_steps)
    monkeypatch.undo()
    buf = model.rollout_buffer
    # the log-probabilities are those of the stored first actions under the Gaussian
    obs = {k: th.as_tensor(v.reshape(-1, *v.shape[2:])) for k, v in buf.observations.items()}
    actions = th.as_tensor(buf.actions.reshape(-1, 7))
    with th.no_grad():
        _, log_prob, _ = model.policy.evaluate_actions(obs, actions)
    np.testing.assert_allclose(log_prob.numpy(), buf.log_probs.reshape(-1), rtol=1e-5, atol=1e-5)
    # env 0 executed, per step, the mean of the stored sample and the older chunks' rows
    with th.no_grad():
        chunks = model.policy.predict_action_chunk(obs).numpy().reshape(8, 2, 3, 7)[:, 0]
    x = np.clip(buf.actions[:, 0], -1, 1)
    executed = np.array(envs[0].executed)
    np.testing.assert_allclose(executed[0], x[0], atol=1e-6)  # a new episode: the sample alone
    np.testing.assert_allclose(executed[1], (x[1] + chunks[0, 1]) / 2, atol=1e-5)
    np.testing.assert_allclose(
        executed[2], np.clip((x[2] + chunks[1, 1] + chunks[0, 2]) / 3, -1, 1), atol=1e-5
    )
    # an episode end (6 steps) drops the history: step 6 executes its sample alone
    np.testing.assert_allclose(executed[6], x[6], atol=1e-6)
    assert not np.allclose(executed[3], x[3])
    with pytest.raises(ValueError, match="provide_chunk: shape"):
        wrapped.provide_chunk(np.zeros((2, 3, 6)))
    model.learn(16)  # and PPO trains through it
