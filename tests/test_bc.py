"""BC warm start: chunks by hand, task-aligned normalization, replay keys, loss falls, critics."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from test_policy import SMALL
from tiny_scorer import TinyScorer

from evovla_sb3.data.augment import random_shift
from evovla_sb3.data.demos import Demo
from evovla_sb3.data.stats import NormalizeAction, Normalizer, load_task_stats
from evovla_sb3.envs import make_env, task_class
from evovla_sb3.envs.base import PROPRIO_DIM
from evovla_sb3.policies import EvoVLAPolicy
from evovla_sb3.rewards.shaping import EvoVLAShaping, ShapingConfig
from evovla_sb3.stages.pipeline import load_shipped_dictionary
from evovla_sb3.training import bc

SIZE = 16


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def fake_demo(index: int, steps: int, seed: int) -> Demo:
    """A demo with the layout load_demos gives (T + 1 observations, T actions)."""
    rng = np.random.default_rng(seed)
    n = steps + 1
    # a smooth action sequence the policy can learn from the images' brightness
    phase = np.linspace(0, 1, steps)[:, None]
    actions = np.clip(np.tile(phase, (1, 7)) * 0.8 - 0.4, -1, 1).astype(np.float32)
    level = (np.linspace(0, 1, n) * 255).astype(np.uint8)
    image = np.broadcast_to(level[:, None, None, None], (n, SIZE, SIZE, 3)).copy()
    state = np.tile(np.array([0.1, 0, 0.05, 1, 0, 0, 0], np.float32), (n, 3))
    # proprio inside the demos' range: uniform in normalized units, with a ramp in joint 0 (the
    # signal BC can regress the actions on), mapped back to raw units
    z = rng.uniform(-0.3, 0.3, (n, PROPRIO_DIM))
    z[:, 0] = np.linspace(-0.9, 0.9, n)
    proprio = Normalizer.for_task("stack").unnormalize_proprio(z).astype(np.float32)
    rewards = np.zeros(steps)
    rewards[-1] = 1.0
    return Demo(
        index=index,
        seed=seed,
        observations={
            "image": image,
            "wrist_image": image[:, ::-1].copy(),
            "proprio": proprio,
            "state": state,
        },
        actions=actions,
        rewards=rewards,
        terminations=np.arange(steps) == steps - 1,
        truncations=np.zeros(steps, bool),
    )


def test_chunk_targets_by_hand_with_end_padding():
    actions = np.arange(10, dtype=float).reshape(5, 2)  # rows [0,1], [2,3], ..., [8,9]
    chunks = bc.chunk_targets(actions, 3)
    assert chunks.shape == (5, 3, 2)
    np.testing.assert_array_equal(chunks[0], actions[[0, 1, 2]])
    np.testing.assert_array_equal(chunks[3], actions[[3, 4, 4]])  # padded with the last action
    np.testing.assert_array_equal(chunks[4], actions[[4, 4, 4]])


def test_discounted_returns_by_hand():
    np.testing.assert_allclose(bc.discounted_returns([0, 0, 1], 0.5), [0.25, 0.5, 1.0])


@pytest.mark.parametrize("task", ["stack", "jujube_cup"])
def test_replay_chunks_use_the_active_tasks_normalization(task):
    normalizer = Normalizer.for_task(task)
    assert normalizer.task == task
    assert normalizer.stats == load_task_stats(task)
    demo = fake_demo(0, 12, 0)
    data = bc.replay_demos([demo], normalizer, 8, 0.99)
    expected = np.clip(normalizer.normalize_action(demo.actions), -1, 1)
    np.testing.assert_allclose(data.chunks[:, 0], expected, rtol=1e-6)
    np.testing.assert_allclose(data.chunks[-1], np.repeat(expected[-1:], 8, axis=0), rtol=1e-6)
    np.testing.assert_allclose(
        data.observations["proprio"],
        normalizer.normalize_proprio(demo.observations["proprio"][:12]),
        rtol=1e-5,
    )
    assert "state" not in data.observations  # privileged: read by the pose provider only
    other = Normalizer.for_task("block_bridge")
    assert not np.allclose(other.normalize_action(demo.actions), expected)


def tiny_shaping():
    dictionary = load_shipped_dictionary("stack")
    cfg = ShapingConfig()
    cfg = cfg.replace(poe=cfg.poe.replace(action_dim=7))
    return EvoVLAShaping(TinyScorer(), dictionary, 1, cfg, task_class("stack").instruction)


def test_replay_through_shaping_gives_the_policys_keys_and_intrinsic_rewards():
    shaping = tiny_shaping()
    demos = [fake_demo(0, 20, 1), fake_demo(1, 15, 2)]
    data = bc.replay_demos(
        demos, Normalizer.for_task("stack"), 8, 0.99, shaping, task_class("stack").object_names
    )
    obs = data.observations
    assert set(obs) == {
        "image",
        "wrist_image",
        "proprio",
        "stage",
        "instruction",
        "memory",
        "memory_mask",
    }
    assert len(data) == 35 and obs["image"].shape == (35, SIZE, SIZE, 3)
    k, d = shaping.progress.config.top_k, shaping.progress.config.dim
    assert obs["memory"].shape == (35, k, d) and obs["memory_mask"].shape == (35, k)
    # every episode starts with an empty memory and stage 0, as VecEvoVLAReward resets them
    for start in (0, 20):
        assert obs["memory_mask"][start].sum() == 0 and obs["stage"][start] == 0
    assert obs["memory_mask"][5].sum() > 0  # the memory fills within the episode
    np.testing.assert_allclose(obs["instruction"][0], shaping.instruction)
    assert np.all(np.isfinite(data.rewards_i)) and np.any(data.rewards_i != 0)
    np.testing.assert_allclose(data.returns_i[19], data.rewards_i[19])  # last step of demo 0
    np.testing.assert_allclose(
        data.returns_e[:20], bc.discounted_returns(demos[0].rewards, 0.99), rtol=1e-6
    )


def policy_for(data) -> EvoVLAPolicy:
    obs = data.observations
    space = {
        "image": spaces.Box(0, 255, obs["image"].shape[1:], np.uint8),
        "wrist_image": spaces.Box(0, 255, obs["wrist_image"].shape[1:], np.uint8),
        "proprio": spaces.Box(-np.inf, np.inf, (PROPRIO_DIM,), np.float32),
    }
    th.manual_seed(0)
    return EvoVLAPolicy(
        spaces.Dict(space), spaces.Box(-1, 1, (7,), np.float32), lambda _: 3e-4, **SMALL
    )


def test_bc_loss_falls_and_critic_warmup_leaves_the_actor_alone():
    data = bc.replay_demos(
        [fake_demo(i, 30, i) for i in range(3)], Normalizer.for_task("stack"), 8, 0.99
    )
    policy = policy_for(data)
    before = bc.bc_l1(policy, data)
    losses = bc.behaviour_clone(policy, data, epochs=15, batch_size=16, lr=3e-3, seed=0)
    after = bc.bc_l1(policy, data)
    assert losses[-1] < 0.5 * losses[0] and after < 0.5 * before
    bc.set_log_std(policy, -2.0)
    assert th.allclose(policy.log_std, th.full_like(policy.log_std, -2.0))
    obs = {k: th.as_tensor(v[:8]) for k, v in data.observations.items()}
    with th.no_grad():
        chunk_before = policy.predict_action_chunk(obs).clone()
    critic = bc.warm_up_critics(policy, data, epochs=20, dual=True, batch_size=16, lr=3e-3)
    assert critic["v_e"][-1] < 0.5 * critic["v_e"][0]
    with th.no_grad():
        assert th.equal(policy.predict_action_chunk(obs), chunk_before)


def test_bc_with_random_shift_still_learns_and_is_seeded():
    data = bc.replay_demos(
        [fake_demo(i, 30, i) for i in range(3)], Normalizer.for_task("stack"), 8, 0.99
    )
    runs = []
    for _ in range(2):
        policy = policy_for(data)
        before = bc.bc_l1(policy, data)
        losses = bc.behaviour_clone(policy, data, epochs=15, batch_size=16, lr=3e-3, shift=2)
        runs.append(losses)
        # the images are uniform per frame, so a shift keeps their content: BC still fits
        assert bc.bc_l1(policy, data) < 0.5 * before
    assert runs[0] == runs[1]  # same seed, same shifts


def test_random_shift_translates_each_image_by_at_most_shift_pixels():
    x = th.zeros(3, 2, 1, 9, 9)
    x[..., 4, 4] = 1.0  # one bright pixel in the middle of each image
    out = random_shift(x, 2, th.Generator().manual_seed(0))
    assert out.shape == x.shape
    where = [divmod(int(img.argmax()), 9) for img in out.reshape(6, 81)]
    assert all(2 <= r <= 6 and 2 <= c <= 6 for r, c in where)
    assert len(set(where)) > 1  # images get their own offsets
    assert th.equal(out.sum(dim=(-1, -2)), x.sum(dim=(-1, -2)))  # nothing lost off the edge
    again = random_shift(x, 2, th.Generator().manual_seed(0))
    assert th.equal(out, again)


def test_augment_module_doctests():
    import doctest

    from evovla_sb3.data import augment

    result = doctest.testmod(augment)
    assert result.attempted >= 2 and result.failed == 0


def test_replay_refuses_a_policy_of_other_keys():
    data = bc.replay_demos([fake_demo(0, 5, 0)], Normalizer.for_task("stack"), 8, 0.99)
    space = spaces.Dict({"image": spaces.Box(0, 255, (SIZE, SIZE, 3), np.uint8)})
    with pytest.raises(bc.BCError, match="policy expects"):
        bc.policy_view(data.observations, space)


def test_normalize_action_wrapper_sends_unnormalized_clipped_actions():
    env = NormalizeAction(make_env("stack", obs_mode="state"))
    try:
        norm = Normalizer.for_task("stack")
        a = np.array([2.0, -3.0, 0.5, 0, 0, 0, 1.0])
        np.testing.assert_allclose(env.action(a), norm.unnormalize_action(np.clip(a, -1, 1)))
        assert env.action_space.shape == (7,)
    finally:
        env.close()
