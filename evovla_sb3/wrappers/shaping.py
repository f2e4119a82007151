"""Gymnasium wrappers that apply the EvoVLA reward terms to one env, one term per wrapper.

Stack them innermost first (:func:`evovla_sb3.wrappers.stack.shape_env` does it)::

    env = StageAlignedReward(env, scorer, dictionary)   # r_stage, obs "stage", "instruction"
    env = PoseCuriosity(env, pose_provider)             # r_cur, r_base
    env = MemoryGatedProgress(env)                      # r_prog = p * r_base, obs "memory"
    env = CappedExploration(env, budget=0.5)            # r_budget (optional)
    env = IntrinsicReward(env, rho=0.6)                 # reward = r_e + rho * intrinsic

Inner wrappers leave the reward untouched and report their term in ``info["reward_<term>"]``;
:class:`IntrinsicReward` reads the terms present (a missing one counts 0) and returns the
combined reward. Each wrapper holds the batched term of :mod:`evovla_sb3.rewards.terms` with one
env, so the math is the same code the VecEnv wrapper runs. For many envs prefer
:class:`~evovla_sb3.wrappers.vec.VecEvoVLAReward`: one scorer call per step and one world-model
update per ``update_every`` steps for the whole batch instead of one per env.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from evovla_sb3.rewards.budget import ExplorationBudget
from evovla_sb3.rewards.memory import MemoryConfig
from evovla_sb3.rewards.poe import POEConfig
from evovla_sb3.rewards.sar import SARConfig
from evovla_sb3.rewards.shaping import TERM_KEYS, check_rho, combine
from evovla_sb3.rewards.terms import CuriosityTerm, ProgressTerm, StageTerm, relative_pose_batch
from evovla_sb3.rewards.threads import REWARD_THREADS
from evovla_sb3.wrappers.observation import (
    add_keys,
    extend_space,
    instruction_space,
    memory_spaces,
)
from evovla_sb3.wrappers.providers import (
    ImageProvider,
    ObservationImageProvider,
    PoseProvider,
    default_pose_provider,
)

__all__ = [
    "CappedExploration",
    "IntrinsicReward",
    "MemoryGatedProgress",
    "PoseCuriosity",
    "StageAlignedReward",
]

EMBEDDING_KEY = "image_embedding"  # info key passing the scorer's embedding to the memory


class StageAlignedReward(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Stage-Aligned Reward: scores each frame against the stage dictionary and gates stages.

    Adds ``info["reward_stage"]``, ``info["stage"]`` (active stage after the step),
    ``info["stage_scored"]``, ``info["stage_score"]`` (its score ``u``), ``info["stage_advanced"]``,
    ``info["stage_window_sum"]`` (the gate's window sum) and ``info["image_embedding"]``;
    observation keys ``stage`` and ``instruction``.

    Args:
        env: any env whose frames the image provider can read.
        scorer: frozen :class:`~evovla_sb3.rewards.scorer.ImageTextScorer`.
        dictionary: :class:`~evovla_sb3.stages.dictionary.StageDictionary`.
        image_provider: where frames come from (default: the ``image`` and ``wrist_image``
            observation keys, as many as the scorer reads).
        config: :class:`~evovla_sb3.rewards.sar.SARConfig`.
        threads: torch intra-op threads of the scorer call, int >= 1 or None (torch's setting;
            :mod:`~evovla_sb3.rewards.threads`).

    Example:
        >>> from evovla_sb3.envs import make_env
        >>> from evovla_sb3.rewards.compact import load_default_evaluator
        >>> from evovla_sb3.stages.pipeline import load_shipped_dictionary
        >>> env = StageAlignedReward(make_env("stack", obs_mode="both", image_size=64),
        ...                          load_default_evaluator("stack"),
        ...                          load_shipped_dictionary("stack"))
        >>> obs, info = env.reset(seed=0)
        >>> int(obs["stage"])
        0
    """

    def __init__(
        self,
        env: gym.Env,
        scorer,
        dictionary,
        image_provider: ImageProvider | None = None,
        config: SARConfig | None = None,
        threads: int | None = REWARD_THREADS,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self,
            scorer=scorer,
            dictionary=dictionary,
            image_provider=image_provider,
            config=config,
            threads=threads,
        )
        gym.Wrapper.__init__(self, env)
        self.images = image_provider or ObservationImageProvider(
            ("image", "wrist_image")[: max(1, scorer.num_views)]
        )
        self.images.bind(env)
        self.images.check(env.observation_space)
        self.term = StageTerm(scorer, dictionary, 1, config, threads=threads)
        self.stage_targets = self.term.targets
        self.stage_scorer = scorer
        text = getattr(env.unwrapped, "instruction", None) or dictionary.task_description
        self._instruction = scorer.encode_texts([text])[0]
        self.observation_space = extend_space(
            env.observation_space,
            {
                "stage": spaces.Discrete(dictionary.num_stages),
                "instruction": instruction_space(scorer.embed_dim),
            },
        )

    def _obs(self, obs):
        return add_keys(obs, {"stage": int(self.term.kappa[0]), "instruction": self._instruction})

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.term.reset()
        info["stage"] = 0
        return self._obs(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        out = self.term.step(self.images(obs, info)[None])
        info["reward_stage"] = float(out["r_stage"][0])
        info["stage"] = int(out["kappa"][0])
        info["stage_scored"] = int(out["kappa_scored"][0])
        info["stage_score"] = float(out["u_kappa"][0])
        info["stage_advanced"] = bool(out["advanced"][0])
        info["stage_window_sum"] = float(out["window_sum"][0])
        info[EMBEDDING_KEY] = out["embedding"][0]
        return self._obs(obs), reward, terminated, truncated, info


def _stage_targets(env: gym.Env) -> list | None:
    try:
        return env.get_wrapper_attr("stage_targets")
    except AttributeError:
        return None


class PoseCuriosity(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Pose-Based Object Exploration: curiosity of online world models over gripper-object pose.

    Reads the active stage's target object from an inner :class:`StageAlignedReward` (its
    dictionary's ``targets``; the provider's default object without one). Adds
    ``info["reward_curiosity"]``, ``info["reward_progress_base"]`` and ``info["poe_loss"]``.

    Args:
        env: the env (usually a :class:`StageAlignedReward`).
        pose_provider: where poses come from (default: our tasks' simulator).
        config: :class:`~evovla_sb3.rewards.poe.POEConfig` (``action_dim`` is set from the env).
        seed: seeds the world models.
        device: torch device of the world models.
        threads: their torch intra-op threads, int >= 1 or None (torch's setting).

    Example:
        >>> from evovla_sb3.envs import make_env
        >>> env = PoseCuriosity(make_env("stack"))
        >>> obs, info = env.reset(seed=0)
        >>> _, _, _, _, info = env.step(env.action_space.sample())
        >>> info["reward_curiosity"] >= 0
        True
    """

    def __init__(
        self,
        env: gym.Env,
        pose_provider: PoseProvider | None = None,
        config: POEConfig | None = None,
        seed: int = 0,
        device: str = "cpu",
        threads: int | None = REWARD_THREADS,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self, pose_provider=pose_provider, config=config, seed=seed, device=device,
            threads=threads,
        )  # fmt: skip
        gym.Wrapper.__init__(self, env)
        self.poses = pose_provider or default_pose_provider(env)
        self.poses.bind(env)
        action_dim = int(np.prod(env.action_space.shape))
        config = (config or POEConfig()).replace(action_dim=action_dim)
        self.term = CuriosityTerm(1, config, seed=seed, device=device, threads=threads)
        self._targets = _stage_targets(env)

    def _target(self, info: dict, key: str) -> str | None:
        if self._targets is None or key not in info:
            return None
        return self._targets[int(info[key])]

    def _z(self, obs, info, target) -> tuple[np.ndarray, np.ndarray]:
        """``z`` ``(1, 6)`` and whether the provider saw the poses ``(1,)``."""
        poses = self.poses(obs, info, target)
        if poses is None:  # e.g. the target's tag is occluded: no transition this step
            return np.zeros((1, 6)), np.zeros(1, bool)
        (p, q), (op, oq) = poses
        sym = self.poses.yaw_symmetry(target)
        return relative_pose_batch([p], [q], [op], [oq], [sym]), np.ones(1, bool)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.term.reset()
        self.term.observe(*self._z(obs, info, self._target(info, "stage")))
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        z_next, seen = self._z(obs, info, self._target(info, "stage_scored"))
        out = self.term.step(np.asarray(action, np.float32)[None], z_next, seen)
        info["reward_curiosity"] = float(out["r_cur"][0])
        info["reward_progress_base"] = float(out["r_base"][0])
        info["poe_loss"] = float(out["loss_forward"])
        self.term.begin_next(
            z_next,
            seen,
            [bool(info.get("stage_advanced"))],
            lambda rows: self._z(obs, info, self._target(info, "stage")),
        )
        self.term.launch()  # the world models' gradient step overlaps what runs next
        return obs, reward, terminated, truncated, info


class MemoryGatedProgress(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Long-Horizon Memory: gates the progress reward by a learned progress estimate.

    Needs an inner :class:`StageAlignedReward` (its image embedding is the memory's latent) and
    reads ``r_base`` from an inner :class:`PoseCuriosity` (0 without one). Adds
    ``info["reward_progress"]``, ``info["progress_gate"]`` and observation keys ``memory``
    ``(K, d)`` and ``memory_mask`` ``(K,)`` (all zeros / False at an episode's first step).

    Args:
        env: the env (a :class:`StageAlignedReward`, maybe under a :class:`PoseCuriosity`).
        config: :class:`~evovla_sb3.rewards.memory.MemoryConfig` (``input_dim`` is set from
            the scorer).
        seed: seeds the memory's weights.
        device: torch device of the memory.
        threads: its torch intra-op threads, int >= 1 or None (torch's setting).

    Example:
        >>> env = MemoryGatedProgress(StageAlignedReward(base_env, scorer, dictionary))
        >>> obs, info = env.reset(seed=0)
        >>> obs["memory_mask"].any()
        False
    """

    def __init__(
        self,
        env: gym.Env,
        config: MemoryConfig | None = None,
        seed: int = 0,
        device: str = "cpu",
        threads: int | None = REWARD_THREADS,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self, config=config, seed=seed, device=device, threads=threads
        )
        gym.Wrapper.__init__(self, env)
        try:
            scorer = env.get_wrapper_attr("stage_scorer")
        except AttributeError as exc:
            raise TypeError(
                "MemoryGatedProgress needs a StageAlignedReward below it (its image embedding "
                "is the memory's input): wrap the env with StageAlignedReward first"
            ) from exc
        config = (config or MemoryConfig()).replace(input_dim=int(scorer.embed_dim))
        self.term = ProgressTerm(1, config, seed=seed, device=device, threads=threads)
        self.observation_space = extend_space(
            env.observation_space, memory_spaces(config.top_k, config.dim)
        )

    def _obs(self, obs, context, mask):
        return add_keys(obs, {"memory": context[0], "memory_mask": mask[0].astype(np.int8)})

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.term.reset()
        return self._obs(obs, *self.term.empty_context()), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if EMBEDDING_KEY not in info:
            raise TypeError(
                "MemoryGatedProgress found no info['image_embedding']: put a StageAlignedReward "
                "below it"
            )
        r_base = np.array([info.get("reward_progress_base", 0.0)])
        out = self.term.step(info[EMBEDDING_KEY][None], r_base, [info["stage_window_sum"]])
        info["reward_progress"] = float(out["r_prog"][0])
        info["progress_gate"] = float(out["progress_gate"][0])
        return self._obs(obs, out["context"], out["mask"]), reward, terminated, truncated, info


class CappedExploration(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Exploration budget: ``r_cur + r_prog`` pay at most ``budget`` per stage of an episode.

    Reads ``info["reward_curiosity"]``, ``info["reward_progress"]`` (a missing one counts 0) and
    ``info["stage_advanced"]`` from the wrappers below; adds ``info["reward_budget"]`` (<= 0, the
    excess taken back; :mod:`evovla_sb3.rewards.budget`).

    Args:
        env: a shaped env (a :class:`StageAlignedReward` below it).
        budget: most exploration reward paid per stage, finite >= 0.

    Example:
        >>> env = IntrinsicReward(CappedExploration(PoseCuriosity(StageAlignedReward(
        ...     base_env, scorer, d)), budget=0.5))
        >>> _, reward, *_, info = env.step(action)
        >>> info["reward_budget"] <= 0
        True
    """

    def __init__(self, env: gym.Env, budget: float) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, budget=budget)
        gym.Wrapper.__init__(self, env)
        self.budget = ExplorationBudget(1, budget)

    def reset(self, **kwargs):
        self.budget.reset()
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        explore = float(info.get("reward_curiosity", 0.0)) + float(info.get("reward_progress", 0.0))
        advanced = bool(info.get("stage_advanced", False))
        info["reward_budget"] = float(self.budget.step([explore], [advanced])[0])
        return obs, reward, terminated, truncated, info


class IntrinsicReward(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Combines the terms below it: returns ``r_e + rho * (r_stage + r_cur + r_prog + r_budget)``.

    Writes every key of :data:`~evovla_sb3.rewards.shaping.TERM_KEYS` into ``info`` (a term whose
    wrapper is absent counts 0), ``reward_extrinsic`` being the reward the inner env returned.

    Args:
        env: the shaped env.
        rho: intrinsic weight, finite >= 0 (paper: 0.6); use 0 to log the terms without
            shaping (DualValuePPO applies rho itself).

    Example:
        >>> env = IntrinsicReward(PoseCuriosity(StageAlignedReward(base_env, scorer, d)))
        >>> _, reward, *_, info = env.step(action)
        >>> reward == info["reward_extrinsic"] + 0.6 * info["reward_intrinsic"]
        True
    """

    def __init__(self, env: gym.Env, rho: float = 0.6) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, rho=rho)
        gym.Wrapper.__init__(self, env)
        self.rho = check_rho(rho)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        keys = ("reward_stage", "reward_curiosity", "reward_progress", "reward_budget")
        terms = [float(info.get(k, 0.0)) for k in keys]
        r_stage, r_cur, r_prog, r_budget = terms
        shaped, intrinsic = combine(float(reward), r_stage, r_cur, r_prog, self.rho, r_budget)
        for key in TERM_KEYS:
            info.setdefault(key, 0.0)
        info["reward_extrinsic"] = float(reward)
        info["reward_intrinsic"] = float(intrinsic)
        return obs, float(shaped), terminated, truncated, info
