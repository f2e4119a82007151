"""DAgger with the scripted expert as the labeller: roll the learner out, label what it visits.

Behaviour cloning from expert demonstrations sees only states the expert visits; a cloned policy
drifts off them and has never been shown how to come back. DAgger (Ross et al., 2011) rolls the
current policy out, mixed with the expert by a schedule, and labels every visited state with the
expert's action. Our expert can label any state: :class:`~evovla_sb3.envs.expert.ScriptedExpert`
re-derives its state from the physics every step (it goes back and re-grasps after a drop), so
its action at a state the learner reached is what the expert would do from there.

:class:`ExpertLabeller` keeps one expert per env of an in-process VecEnv;
:func:`collect_dagger` runs the mixed rollouts and returns :class:`DaggerRollouts`: the
observations the policy saw, the executed actions (``actions``, what happened: replaying them
from the episode's seed reproduces it) and the expert's labels (``expert_actions``, what BC
trains on), both in the env's own action units, plus the episode bookkeeping. :meth:`save`
writes the compact part (seeds, actions, labels, outcomes, no images) to a run folder that only
BC reads (``<run>/dagger/round_<k>.npz``); ground truth is never recorded.

Example::

    venv = make_venv("stack", 4, 64, stats)            # evovla_sb3.training.envs
    labeller = ExpertLabeller(venv)
    data = collect_dagger(venv, labeller, policy_fn, episodes=8, beta=0.5, seed=0,
                          to_env=normalizer.normalize_action)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv

from evovla_sb3.envs.expert import ScriptedExpert
from evovla_sb3.errors import EvoVLAError
from evovla_sb3.fileio import atomic_write

__all__ = ["DaggerError", "DaggerRollouts", "ExpertLabeller", "beta_schedule", "collect_dagger"]

#: second word of the mixing generator's seed, apart from every env stream
MIXING_STREAM = 4099


class DaggerError(EvoVLAError, ValueError):
    """A DAgger request that cannot run (no in-process simulator to label, bad schedule)."""


def beta_schedule(beta: float, decay: float, round_index: int) -> float:
    """Expert share of the actions in DAgger round ``round_index`` (1-based): ``beta decay^(r-1)``.

    >>> beta_schedule(0.5, 0.5, 3)
    0.125
    """
    if not 0.0 <= beta <= 1.0 or not 0.0 <= decay <= 1.0:
        raise DaggerError(f"beta={beta} and decay={decay} must both be in [0, 1]")
    if round_index < 1:
        raise DaggerError(f"round_index={round_index} must be >= 1")
    return float(beta * decay ** (round_index - 1))


def _dummy_vec_env(venv) -> DummyVecEnv:
    layer = venv
    while layer is not None and not isinstance(layer, DummyVecEnv):
        layer = getattr(layer, "venv", None)
    if layer is None:
        raise DaggerError(
            f"{type(venv).__name__} has no DummyVecEnv inside: the expert labeller reads each "
            "env's simulator in this process (SubprocVecEnv cannot be labelled); build the "
            "VecEnv with evovla_sb3.training.envs.make_venv"
        )
    return layer


class ExpertLabeller:
    """One :class:`ScriptedExpert` per env of ``venv``, labelling the state each env is in.

    Args:
        venv: a VecEnv with a DummyVecEnv of Discoverse-L envs somewhere below its wrappers.
    """

    def __init__(self, venv):
        base = _dummy_vec_env(venv)
        self.envs = [env.unwrapped for env in base.envs]
        missing = [type(e).__name__ for e in self.envs if not hasattr(e, "expert_plan")]
        if missing:
            raise DaggerError(
                f"envs {sorted(set(missing))} have no scripted expert (expert_plan): DAgger "
                "labels with a Discoverse-L task's expert"
            )
        # no MIN_STATE_STEPS floor, and forward as well as back to what the physics shows: the
        # label is the action for the state the learner reached, not for the expert's own path
        self.experts = [ScriptedExpert(env, floor=False, follow=True) for env in self.envs]

    def reset(self, i: int) -> None:
        """Start env ``i``'s expert over (call right after that env reset)."""
        self.experts[i].reset()

    def label(self) -> np.ndarray:
        """The experts' actions ``(n_envs, 7)`` (env units) at the envs' current states."""
        return np.stack([expert.act() for expert in self.experts]).astype(np.float32)


@dataclass
class DaggerRollouts:
    """Mixed rollouts, every step labelled (arrays share their first axis N unless noted).

    Attributes:
        observations: what the policy saw, per key.
        actions: executed actions, env units ``(N, 7)``.
        expert_actions: the expert's labels, env units ``(N, 7)``.
        expert_acted: whether the executed action was the expert's ``(N,)``.
        rewards: the extrinsic rewards (``info["reward_extrinsic"]`` under shaping, else the
            VecEnv's reward) ``(N,)``.
        rewards_intrinsic: ``info["reward_intrinsic"]`` where the stack has shaping, else 0.
        episode: episode number within the collection ``(N,)``.
        seeds: reset seed of each episode ``(E,)``.
        successes: whether each episode succeeded ``(E,)``.
    """

    observations: dict[str, np.ndarray]
    actions: np.ndarray
    expert_actions: np.ndarray
    expert_acted: np.ndarray
    rewards: np.ndarray
    rewards_intrinsic: np.ndarray
    episode: np.ndarray
    seeds: np.ndarray
    successes: np.ndarray
    beta: float = 0.0
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.actions)

    def episodes(self):
        """``(start, stop)`` row ranges of each episode, in order."""
        bounds = np.flatnonzero(np.diff(self.episode)) + 1
        starts = np.concatenate([[0], bounds])
        stops = np.concatenate([bounds, [len(self.episode)]])
        return list(zip(starts.tolist(), stops.tolist(), strict=True))

    def save(self, path: str | Path) -> Path:
        """Write seeds, executed actions, labels and outcomes (no images) to ``path`` (.npz)."""
        arrays = dict(
            actions=self.actions,
            expert_actions=self.expert_actions,
            expert_acted=self.expert_acted,
            rewards=self.rewards,
            episode=self.episode,
            seeds=self.seeds,
            successes=self.successes,
            beta=np.float64(self.beta),
        )
        # the name ends in .npz, so that numpy does not append it to the temporary file's
        return atomic_write(path, lambda tmp: np.savez_compressed(tmp, **arrays), suffix=".npz")


def collect_dagger(
    venv,
    labeller: ExpertLabeller,
    policy_fn: Callable[[dict], np.ndarray],
    episodes: int,
    beta: float,
    seed: int,
    to_env: Callable[[np.ndarray], np.ndarray] | None = None,
    from_env: Callable[[np.ndarray], np.ndarray] | None = None,
    noise: float = 0.0,
    progress=None,
) -> DaggerRollouts:
    """Roll ``episodes`` episodes out on ``venv``, mixing policy and expert, labelling each step.

    Args:
        venv: the VecEnv the policy acts in (its DummyVecEnv envs are labelled).
        labeller: an :class:`ExpertLabeller` of the same ``venv``.
        policy_fn: ``obs -> actions (n_envs, 7)`` in the VecEnv's action space; an executor
            (:mod:`evovla_sb3.evaluation.executors`) has its ``reset`` called at the start of
            each batch of episodes and its ``episode_done`` after each step, so the rollouts
            visit the states the policy reaches as it is evaluated.
        episodes: episodes to collect, int >= 1; episode ``j`` resets from seed ``seed + j``.
        beta: probability, per env and step, that the expert's action is executed, in [0, 1].
        seed: first reset seed; also seeds the mixing and the noise.
        to_env: maps expert actions (env units) into the VecEnv's action space (e.g. the
            normalizer's ``normalize_action``); None: identical spaces.
        from_env: maps VecEnv actions back to env units (for the ``actions`` record); None:
            identical spaces.
        noise: DART noise, std of Gaussian noise added to the executed translation and rotation
            (VecEnv units, clipped to [-1, 1]), >= 0.
        progress: optional ``(rich Progress, task id)`` advanced per finished episode.
    """
    if episodes < 1:
        raise DaggerError(f"episodes={episodes} must be >= 1")
    if not 0.0 <= beta <= 1.0:
        raise DaggerError(f"beta={beta} must be in [0, 1]")
    if noise < 0:
        raise DaggerError(f"noise={noise} must be >= 0")
    to_env = to_env or (lambda a: a)
    from_env = from_env or (lambda a: a)
    rng = np.random.default_rng([seed, MIXING_STREAM])
    n = venv.num_envs
    rows: dict[str, list] = {}
    actions, labels, acted, rewards, r_int, episode = [], [], [], [], [], []
    successes: list[bool] = []
    # batches of n episodes side by side, as evaluation runs them: env i of the batch starting
    # at episode j resets from seed + j + i (SB3's VecEnv.seed), so each episode has one seed
    for start in range(0, episodes, n):
        active = np.arange(n) < min(n, episodes - start)
        venv.seed(seed + start)
        obs = venv.reset()
        for i in range(n):
            labeller.reset(i)
        if hasattr(policy_fn, "reset"):
            policy_fn.reset(n)
        finished = ~active
        outcome = np.zeros(n, bool)
        while not finished.all():
            label = labeller.label()
            policy_action = np.asarray(policy_fn(obs), dtype=np.float32)
            expert_action = np.clip(to_env(label), -1.0, 1.0).astype(np.float32)
            use_expert = rng.random(n) < beta
            executed = np.where(use_expert[:, None], expert_action, policy_action)
            if noise > 0:
                executed[:, :6] += rng.normal(0.0, noise, (n, 6)).astype(np.float32)
            executed = np.clip(executed, -1.0, 1.0).astype(np.float32)
            live = ~finished
            for key, value in obs.items():
                rows.setdefault(key, []).append(np.asarray(value)[live].copy())
            actions.append(from_env(executed[live]))
            labels.append(label[live])
            acted.append(use_expert[live])
            episode.append((start + np.arange(n))[live])
            obs, reward, dones, infos = venv.step(executed)
            if hasattr(policy_fn, "episode_done"):
                policy_fn.episode_done(dones)
            r_e = [float(infos[i].get("reward_extrinsic", reward[i])) for i in range(n)]
            rewards.append(np.asarray(r_e, np.float32)[live])
            r_int.append(
                np.array(
                    [float(infos[i].get("reward_intrinsic", 0.0)) for i in np.flatnonzero(live)],
                    np.float32,
                )
            )
            for i in np.flatnonzero(np.asarray(dones) & live):
                outcome[i] = bool(infos[i].get("is_success", False))
                finished[i] = True
                if progress is not None:
                    progress[0].advance(progress[1], 1)
        successes.extend(outcome[active].tolist())
    ep = np.concatenate(episode)
    order = np.argsort(ep, kind="stable")
    return DaggerRollouts(
        observations={k: np.concatenate(v)[order] for k, v in rows.items()},
        actions=np.asarray(np.concatenate(actions)[order], np.float32),
        expert_actions=np.concatenate(labels)[order].astype(np.float32),
        expert_acted=np.concatenate(acted)[order],
        rewards=np.concatenate(rewards)[order],
        rewards_intrinsic=np.concatenate(r_int)[order],
        episode=ep[order],
        seeds=seed + np.arange(episodes),
        successes=np.array(successes, bool),
        beta=float(beta),
    )
