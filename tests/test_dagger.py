"""DAgger with the scripted expert as the labeller: schedule, labels, mixing, records, BC rows."""

from __future__ import annotations

import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv

from evovla_sb3.data.dagger import (
    DaggerError,
    ExpertLabeller,
    beta_schedule,
    collect_dagger,
)
from evovla_sb3.envs import make_env
from evovla_sb3.envs.expert import ScriptedExpert


@pytest.fixture
def venv():
    v = DummyVecEnv([lambda: make_env("stack", obs_mode="state")] * 2)
    yield v
    v.close()


def test_beta_schedule_decays_and_checks_its_inputs():
    assert beta_schedule(0.5, 0.5, 1) == 0.5
    assert beta_schedule(0.5, 0.5, 3) == 0.125
    with pytest.raises(DaggerError, match="must both be in"):
        beta_schedule(1.5, 0.5, 1)
    with pytest.raises(DaggerError, match="round_index=0"):
        beta_schedule(0.5, 0.5, 0)


def test_labeller_needs_an_in_process_vec_env():
    class Remote:
        num_envs = 1

    with pytest.raises(DaggerError, match="SubprocVecEnv cannot be labelled"):
        ExpertLabeller(Remote())


def test_expert_only_rollouts_succeed_and_record_the_expert(venv):
    labeller = ExpertLabeller(venv)
    data = collect_dagger(venv, labeller, lambda obs: np.zeros((2, 7)), 3, beta=1.0, seed=5)
    assert data.successes.tolist() == [True, True, True]
    assert data.seeds.tolist() == [5, 6, 7]
    assert data.expert_acted.all()
    np.testing.assert_array_equal(data.actions, data.expert_actions)
    assert [stop - start for start, stop in data.episodes()] == [
        int((data.episode == j).sum()) for j in range(3)
    ]
    # the executed actions replay the episode from its seed (the record is what happened)
    env = make_env("stack", obs_mode="state")
    env.reset(seed=6)
    start, stop = data.episodes()[1]
    for action in data.actions[start:stop]:
        *_, terminated, truncated, info = env.step(action)
    assert terminated and info["is_success"]
    env.close()


def test_learner_rollouts_are_labelled_with_what_the_expert_would_do(venv, tmp_path):
    idle = np.tile(np.array([0, 0, 0, 0, 0, 0, 1.0], np.float32), (2, 1))
    labeller = ExpertLabeller(venv)
    data = collect_dagger(venv, labeller, lambda obs: idle, 2, beta=0.0, seed=0)
    assert not data.expert_acted.any() and not data.successes.any()
    np.testing.assert_array_equal(data.actions, np.tile(idle[0], (len(data), 1)))
    # the first label of episode 0 is the fresh expert's first action from that reset
    env = make_env("stack", obs_mode="state")
    env.reset(seed=0)
    np.testing.assert_allclose(data.expert_actions[0], ScriptedExpert(env).act(), atol=1e-6)
    env.close()
    # an idle arm stays above the first cube's approach point: the labels keep saying "go"
    assert np.abs(data.expert_actions[:, :3]).max() > 0.5
    path = data.save(tmp_path / "dagger" / "round_1.npz")
    saved = np.load(path)
    np.testing.assert_array_equal(saved["expert_actions"], data.expert_actions)
    assert set(saved.files) >= {"actions", "expert_actions", "seeds", "successes", "episode"}
    assert "stage_gt" not in saved.files  # ground truth is never recorded


def test_dagger_rows_chunk_the_labels_of_each_trajectory(venv):
    from evovla_sb3.data.stats import Normalizer
    from evovla_sb3.training.bc import dagger_data

    data = collect_dagger(venv, ExpertLabeller(venv), lambda o: np.zeros((2, 7)), 2, 0.5, 1)
    rows = dagger_data(data, Normalizer.for_task("stack"), 4, 0.99, index_offset=10)
    assert rows.chunks.shape == (len(data), 4, 7) and len(rows) == len(data)
    assert sorted(set(rows.demo_index.tolist())) == [10, 11]
    start, stop = data.episodes()[0]
    labels = Normalizer.for_task("stack").normalize_action(data.expert_actions[start:stop])
    np.testing.assert_allclose(rows.chunks[start + 1, 0], np.clip(labels[1], -1, 1), atol=1e-6)
    np.testing.assert_allclose(rows.chunks[start, 1], rows.chunks[start + 1, 0])


def test_an_executor_is_reset_per_batch_and_told_of_finished_episodes(venv):
    """DAgger rolls out the executor the evaluation uses, with its history kept per episode."""

    class Recorder:
        def __init__(self):
            self.resets, self.done_calls = [], 0

        def reset(self, n):
            self.resets.append(n)

        def episode_done(self, dones):
            self.done_calls += 1

        def __call__(self, obs):
            return np.zeros((2, 7), np.float32)

    executor = Recorder()
    data = collect_dagger(venv, ExpertLabeller(venv), executor, 3, beta=1.0, seed=0)
    assert executor.resets == [2, 2]  # episodes 0-1, then 2
    # one call per executed step of each batch (the longest episode of the batch)
    lengths = [stop - start for start, stop in data.episodes()]
    assert executor.done_calls == max(lengths[:2]) + lengths[2]


def test_bad_requests_are_refused(venv):
    labeller = ExpertLabeller(venv)
    with pytest.raises(DaggerError, match="episodes=0"):
        collect_dagger(venv, labeller, lambda o: np.zeros((2, 7)), 0, 0.5, 0)
    with pytest.raises(DaggerError, match="beta=2"):
        collect_dagger(venv, labeller, lambda o: np.zeros((2, 7)), 1, 2, 0)
