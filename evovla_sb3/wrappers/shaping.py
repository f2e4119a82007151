"""Gymnasium wrappers that apply the EvoVLA reward terms to one env, one term per wrapper.

Stack them innermost first (:func:`evovla_sb3.wrappers.stack.shape_env` does it)::

    env = StageAlignedReward(env, scorer, dictionary)   # r_stage, obs "stage", "instruction"
    env = PoseCuriosity(env, pose_provider)             # r_cur, r_base
    env = MemoryGatedProgress(env)                      # r_prog = p * r_base, obs "memory"
    env = CappedExploration(env, budget=0.5)            # r_budget (optional)
    env = IntrinsicReward(env, rho=0.6)                 # reward = r_e + rho * intrinsic

Inner wrappers leave the reward untouched and report their term in ``info["reward_<term>"]``;
:class:`IntrinsicReward` writes every term (an absent one counts 0) and returns the combined
reward. For many envs prefer :class:`~evovla_sb3.wrappers.vec.VecEvoVLAReward`: one scorer call
per step and one world-model update per ``update_every`` steps for the whole batch.

One step order. The wrappers of a stack share one
:class:`~evovla_sb3.rewards.shaping.ShapingStep` with ``n_envs=1`` (an :class:`EnvShaping`):
the innermost shaping wrapper creates it, each wrapper adds its term to it (SAR its frame
source too, POE its pose source), and the innermost runs the whole step once, right after the
env's step; each wrapper then copies its own keys from that step's output into ``info`` and the
observation. So which term runs first, what each passes to the next, the budget and
:func:`~evovla_sb3.rewards.shaping.combine` are written once, in ``ShapingStep``, the code
VecEvoVLAReward runs for ``n`` envs, and the two entry points give the same rewards.

Why adapters over one shared step rather than one wrapper over the whole shaping: the per-term
wrappers are the public, composable API (a wrapper alone, an ablation that leaves one out,
``env.spec`` rebuilding the stack from each wrapper's ``RecordConstructorArgs``), and a wrapper
that ran its own term would need the previous term's outputs passed up through ``info`` and
would restate the order. What follows from it: the terms run in the documented order however
the wrappers are stacked; ``r_e`` is the reward of the env under the innermost shaping wrapper,
and the frames and poses are read from that env's observation and ``info``.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from evovla_sb3.rewards.budget import ExplorationBudget
from evovla_sb3.rewards.memory import MemoryConfig
from evovla_sb3.rewards.poe import POEConfig
from evovla_sb3.rewards.sar import SARConfig
from evovla_sb3.rewards.shaping import ShapingStackError, ShapingStep, check_rho, step_info
from evovla_sb3.rewards.terms import CuriosityTerm, ProgressTerm, StageTerm
from evovla_sb3.rewards.threads import REWARD_THREADS
from evovla_sb3.wrappers.observation import (
    add_keys,
    extend_space,
    instruction_space,
    memory_spaces,
)
from evovla_sb3.wrappers.providers import (
    ImageProvider,
    PoseProvider,
    default_image_provider,
    default_pose_provider,
    pose_reader,
)

__all__ = [
    "CappedExploration",
    "IntrinsicReward",
    "MemoryGatedProgress",
    "PoseCuriosity",
    "StageAlignedReward",
]


class EnvShaping:
    """One env's shaping, shared by the shaping wrappers of its stack (module doc).

    Attributes:
        core: the :class:`~evovla_sb3.rewards.shaping.ShapingStep` (``n_envs=1``) holding the
            stack's terms.
        images: SAR's frame source (None without a :class:`StageAlignedReward`).
        poses: POE's pose source (None without a :class:`PoseCuriosity`).
        out: the last step's output (:meth:`ShapingStep.step`), None after a reset.
    """

    def __init__(self) -> None:
        self.core = ShapingStep(1)
        self.images: ImageProvider | None = None
        self.poses: PoseProvider | None = None
        self.out: dict | None = None
        self._wrappers: set[str] = set()

    def claim(self, wrapper: str) -> None:
        """Record that ``wrapper`` (a class name) is in the stack; a second one is refused."""
        if wrapper in self._wrappers:
            raise ShapingStackError(
                f"the env is already wrapped in {wrapper}: apply each shaping wrapper once"
            )
        self._wrappers.add(wrapper)

    def _read(self, obs, info):
        return None if self.poses is None else pose_reader([self.poses], [obs], [info])

    def reset(self, obs, info: dict) -> None:
        self.core.observe_reset(np.ones(1, bool), self._read(obs, info))
        self.out = None

    def step(self, obs, info: dict, action, reward) -> None:
        images = None if self.images is None else self.images(obs, info)[None]
        action = np.asarray(action, np.float32).reshape(1, -1)
        self.out = self.core.step(images, action, [float(reward)], self._read(obs, info))


class _ShapingWrapper(gym.Wrapper):
    """What the shaping wrappers share: the stack's :class:`EnvShaping`, found on the wrappers
    below (or created, by the innermost one, which then resets and steps it)."""

    def __init__(self, env: gym.Env) -> None:
        gym.Wrapper.__init__(self, env)
        try:
            found = env.get_wrapper_attr("shaping")
        except AttributeError:
            found = None
        self.runs_shaping = not isinstance(found, EnvShaping)
        self.shaping: EnvShaping = EnvShaping() if self.runs_shaping else found

    def _join(self, **terms) -> None:
        """Add this wrapper and its ``terms`` to the stack's shaping: the last step of a
        constructor, so that one which fails leaves the stack below as it was."""
        self.shaping.claim(type(self).__name__)
        self.shaping.core.add(**terms)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        if self.runs_shaping:
            self.shaping.reset(obs, info)
        return self._reset(obs, info), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self.runs_shaping:
            self.shaping.step(obs, info, action, reward)
        obs, reward = self._step(obs, reward, info, self.shaping.out)
        return obs, reward, terminated, truncated, info

    def _reset(self, obs, info: dict):
        """The observation after a reset (``info`` may gain keys)."""
        return obs

    def _step(self, obs, reward, info: dict, out: dict):
        """``(obs, reward)`` of a step, this wrapper's keys written from ``out`` (one env's)."""
        return obs, reward


class StageAlignedReward(_ShapingWrapper, gym.utils.RecordConstructorArgs):
    """Stage-Aligned Reward: scores each frame against the stage dictionary and gates stages.

    Adds ``info["reward_stage"]``, ``info["stage"]`` (active stage after the step),
    ``info["stage_scored"]``, ``info["stage_score"]`` (its score ``u``), ``info["stage_advanced"]``,
    ``info["stage_window_sum"]`` (the gate's window sum) and ``info["image_embedding"]`` (the
    scorer's embedding of the frame); observation keys ``stage`` and ``instruction``.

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
        _ShapingWrapper.__init__(self, env)
        self.images = image_provider or default_image_provider(scorer)
        self.images.bind(env)
        self.images.check(env.observation_space)
        self.term = StageTerm(scorer, dictionary, 1, config, threads=threads)
        text = getattr(env.unwrapped, "instruction", None) or dictionary.task_description
        self._instruction = scorer.encode_texts([text])[0]
        self.observation_space = extend_space(
            env.observation_space,
            {
                "stage": spaces.Discrete(dictionary.num_stages),
                "instruction": instruction_space(scorer.embed_dim),
            },
        )
        self._join(stage=self.term)
        self.shaping.images = self.images

    def _obs(self, obs):
        return add_keys(obs, {"stage": int(self.term.kappa[0]), "instruction": self._instruction})

    def _reset(self, obs, info):
        info["stage"] = int(self.term.kappa[0])
        return self._obs(obs)

    def _step(self, obs, reward, info, out):
        info.update(step_info(out, 0, "stage"))
        info["image_embedding"] = out["embedding"][0]
        return self._obs(obs), reward


class PoseCuriosity(_ShapingWrapper, gym.utils.RecordConstructorArgs):
    """Pose-Based Object Exploration: curiosity of online world models over gripper-object pose.

    The target object is the active stage's, from the stack's :class:`StageAlignedReward` (its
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
        _ShapingWrapper.__init__(self, env)
        self.poses = pose_provider or default_pose_provider(env)
        self.poses.bind(env)
        action_dim = int(np.prod(env.action_space.shape))
        config = (config or POEConfig()).replace(action_dim=action_dim)
        self.term = CuriosityTerm(1, config, seed=seed, device=device, threads=threads)
        self._join(curiosity=self.term)
        self.shaping.poses = self.poses

    def _step(self, obs, reward, info, out):
        info.update(step_info(out, 0, "curiosity"))
        info["poe_loss"] = float(out["loss_forward"])
        return obs, reward


class MemoryGatedProgress(_ShapingWrapper, gym.utils.RecordConstructorArgs):
    """Long-Horizon Memory: gates the progress reward by a learned progress estimate.

    Needs a :class:`StageAlignedReward` below it (its image embedding is the memory's latent)
    and takes ``r_base`` from the stack's :class:`PoseCuriosity` (0 without one). Adds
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
        >>> from evovla_sb3.envs import make_env
        >>> from evovla_sb3.rewards.compact import load_default_evaluator
        >>> from evovla_sb3.stages.pipeline import load_shipped_dictionary
        >>> sar = StageAlignedReward(make_env("stack", obs_mode="both", image_size=64),
        ...                          load_default_evaluator("stack"),
        ...                          load_shipped_dictionary("stack"))
        >>> env = MemoryGatedProgress(sar)
        >>> obs, info = env.reset(seed=0)
        >>> bool(obs["memory_mask"].any())  # the store is empty at an episode's start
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
        _ShapingWrapper.__init__(self, env)
        stage = self.shaping.core.stage
        if stage is None:
            raise ShapingStackError(
                "MemoryGatedProgress needs a StageAlignedReward below it (its image embedding "
                "is the memory's input): wrap the env with StageAlignedReward first"
            )
        config = (config or MemoryConfig()).replace(input_dim=int(stage.scorer.embed_dim))
        self.term = ProgressTerm(1, config, seed=seed, device=device, threads=threads)
        self.observation_space = extend_space(
            env.observation_space, memory_spaces(config.top_k, config.dim)
        )
        self._join(progress=self.term)

    def _obs(self, obs, context, mask):
        return add_keys(obs, {"memory": context[0], "memory_mask": mask[0].astype(np.int8)})

    def _reset(self, obs, info):
        return self._obs(obs, *self.term.empty_context())

    def _step(self, obs, reward, info, out):
        info.update(step_info(out, 0, "progress"))
        return self._obs(obs, out["memory"], out["memory_mask"]), reward


class CappedExploration(_ShapingWrapper, gym.utils.RecordConstructorArgs):
    """Exploration budget: ``r_cur + r_prog`` pay at most ``budget`` per stage of an episode.

    Charges the stack's ``r_cur + r_prog`` (an absent term counts 0) to the active stage, which
    the stack's :class:`StageAlignedReward` advances (without one, the episode is one stage);
    adds ``info["reward_budget"]`` (<= 0, the excess taken back;
    :mod:`evovla_sb3.rewards.budget`).

    Args:
        env: a shaped env (a :class:`StageAlignedReward` below it).
        budget: most exploration reward paid per stage, finite >= 0.

    Example:
        >>> from evovla_sb3.envs import make_env
        >>> from evovla_sb3.rewards.compact import load_default_evaluator
        >>> from evovla_sb3.stages.pipeline import load_shipped_dictionary
        >>> sar = StageAlignedReward(make_env("stack", obs_mode="both", image_size=64),
        ...                          load_default_evaluator("stack"),
        ...                          load_shipped_dictionary("stack"))
        >>> env = CappedExploration(PoseCuriosity(sar), budget=0.0)  # exploration pays nothing
        >>> obs, info = env.reset(seed=0)
        >>> _, _, _, _, info = env.step(env.action_space.sample())
        >>> info["reward_budget"] == -info["reward_curiosity"]
        True
    """

    def __init__(self, env: gym.Env, budget: float) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, budget=budget)
        _ShapingWrapper.__init__(self, env)
        self.budget = ExplorationBudget(1, budget)
        self._join(budget=self.budget)

    def _step(self, obs, reward, info, out):
        info.update(step_info(out, 0, "budget"))
        return obs, reward


class IntrinsicReward(_ShapingWrapper, gym.utils.RecordConstructorArgs):
    """Combines the terms of the stack: returns ``r_e + rho * (r_stage + r_cur + r_prog +
    r_budget)``.

    Writes every key of :data:`~evovla_sb3.rewards.shaping.TERM_KEYS` into ``info`` (a term whose
    wrapper is absent counts 0), ``reward_extrinsic`` being the reward the env under the stack's
    innermost shaping wrapper returned.

    Args:
        env: the shaped env.
        rho: intrinsic weight, finite >= 0 (paper: 0.6); use 0 to log the terms without
            shaping (DualValuePPO applies rho itself).

    Example:
        >>> from evovla_sb3.envs import make_env
        >>> from evovla_sb3.rewards.compact import load_default_evaluator
        >>> from evovla_sb3.stages.pipeline import load_shipped_dictionary
        >>> sar = StageAlignedReward(make_env("stack", obs_mode="both", image_size=64),
        ...                          load_default_evaluator("stack"),
        ...                          load_shipped_dictionary("stack"))
        >>> env = IntrinsicReward(PoseCuriosity(sar), rho=0.6)
        >>> obs, info = env.reset(seed=0)
        >>> _, reward, _, _, info = env.step(env.action_space.sample())
        >>> reward == info["reward_extrinsic"] + 0.6 * info["reward_intrinsic"]
        True
    """

    def __init__(self, env: gym.Env, rho: float = 0.6) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, rho=rho)
        _ShapingWrapper.__init__(self, env)
        self.rho = check_rho(rho)
        self._join()
        self.shaping.core.rho = self.rho

    def _step(self, obs, reward, info, out):
        info.update(step_info(out, 0, "combined"))
        return obs, float(out["reward"][0])
