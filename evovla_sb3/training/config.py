"""Training configuration: one typed config tree, from code, TOML/JSON or ``--set``.

:class:`TrainConfig` holds the run's settings and its tables ``[ppo]``
(:class:`~evovla_sb3.algos.settings.PPOSettings`), ``[sar]``, ``[poe]`` and ``[memory]`` (the
shaping's :class:`~evovla_sb3.rewards.sar.SARConfig`, :class:`~evovla_sb3.rewards.poe.POEConfig`,
:class:`~evovla_sb3.rewards.memory.MemoryConfig`). Each field carries its range
(:mod:`evovla_sb3.settings`): a config built in code, read by :func:`load_config`, changed by
assignment or overridden by ``evovla train --set KEY=VALUE`` is validated the same way, and an
error names the file, the dotted key, the value and the valid range. ``baseline`` selects the
paper's comparison rows, all configs of the same code:

* ``evovla``: BC warm start, then DualValuePPO with the full shaping (SAR + POE + LHM);
* ``bc_ppo``: BC warm start, then PPO on the extrinsic reward only (the "OpenVLA-OFT" row: the
  same backbone without our shaping);
* ``ppo``: PPO from scratch on the extrinsic reward (no demonstrations).

``ablations`` (``no_hard_negatives``, ``no_smoothing``, ``no_memory``, ``no_poe``) apply to
``evovla`` (see :class:`~evovla_sb3.rewards.shaping.ShapingConfig`).

Example ``train.toml``::

    task = "stack"
    total_steps = 20000
    ablations = ["no_memory"]
    [ppo]
    learning_rate = 3e-4
    [sar]
    tau = 0.1
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, field_validator, model_validator

from evovla_sb3.algos.settings import PPOSettings
from evovla_sb3.envs import TASKS
from evovla_sb3.evaluation.executors import EXECUTORS
from evovla_sb3.rewards.memory import MemoryConfig
from evovla_sb3.rewards.poe import POEConfig
from evovla_sb3.rewards.sar import SARConfig
from evovla_sb3.rewards.shaping import ABLATIONS
from evovla_sb3.settings import ConfigError, Settings, apply_overrides

__all__ = [
    "BASELINES",
    "ConfigError",
    "PPOSettings",
    "TrainConfig",
    "apply_overrides",
    "config_from_dict",
    "load_config",
]

BASELINES = ("evovla", "bc_ppo", "ppo")
HR_EVALUATORS = ("shipped", "run")
_EXECUTORS = tuple(EXECUTORS)


def _int(low: int, high: int | None = None):
    return Field(ge=low, le=high)


def _unit(low_open: bool = False, high_open: bool = False):
    """A finite float in [0, 1], either end open."""
    low = {"gt": 0} if low_open else {"ge": 0}
    high = {"lt": 1} if high_open else {"le": 1}
    return Field(allow_inf_nan=False, **low, **high)


class TrainConfig(Settings):
    """What ``evovla train`` runs. Defaults are the embedded main job (Stack, ~20 min on 2 cores).

    Attributes:
        task: CLI task name (stack, jujube_cup, block_bridge).
        baseline: one of :data:`BASELINES`.
        total_steps: PPO environment steps (all envs together), int >= 0.
        seed: seeds demos, evaluator, BC, PPO and evaluation, int >= 0.
        n_envs: parallel envs of PPO's rollouts, int in [1, 64].
        vec_env: where those envs run: ``"dummy"`` (one process, SB3's DummyVecEnv) or
            ``"subproc"`` (one process each, SubprocVecEnv; the shaping reads the poses from
            ``info``). Evaluations and DAgger's rollouts run in this process either way.
        image_size: camera resolution for training, int in [16, 256].
        demos: scripted demonstrations collected for BC and calibration, int >= 1.
        calibrate_epochs: compact-evaluator training epochs, int >= 1.
        bc_epochs: behaviour-cloning epochs, int >= 0 (0 skips BC).
        bc_shift: random-shift augmentation of the camera images during BC, px, int in [0, 16]
            (0, the default: none; measured at 4 px on Stack with 20 demos, docs/training.md).
        bc_lr: Adam learning rate of behaviour cloning (and of its DAgger refits), (0, 1).
        dagger_rounds: DAgger rounds after BC, int >= 0 (0: BC on the demos alone; default 2,
            which keeps the main job within 20 minutes; 4 rounds, with the expert in half the
            steps of every round and 4 epochs per refit, took the Stack pixel clone from 16% to
            70% ensembled in 11 minutes of BC: ``configs/clone_dagger4.toml``,
            docs/training.md). Each round
            rolls the policy out (mixed with the scripted expert), labels every visited state
            with the expert's action (:mod:`evovla_sb3.data.dagger`) and refits BC on the
            demos plus every round so far. Needs the simulator: 0 for runs on a robot.
        dagger_episodes: episodes rolled out per DAgger round, int >= 1.
        dagger_beta: share of the expert's actions executed in round 1, in [0, 1].
        dagger_beta_decay: factor on that share per later round, in [0, 1] (default 1: the
            same share every round; halving it, 5 rounds collapsed the Stack clone to 0%).
        dagger_epochs: BC epochs over the aggregate after each round, int >= 1 (default 4: with 8
            the Stack BC phase took 16 min instead of 11, at the same success rate).
        dagger_noise: DART noise std on the executed translation/rotation during DAgger
            rollouts (normalized action units), in [0, 1].
        privileged: the privileged-state diagnostic (and fast research mode): the policy sees
            ``proprio`` + the object poses ``state`` through MLPs, no cameras
            (``allow_privileged=True``); baselines ``bc_ppo`` and ``ppo`` only (the shaping's
            scorer needs pixels).
        policy_velocities: whether the policy reads all 28 ``proprio`` entries (True) or only the
            14 pose entries (False; :data:`~evovla_sb3.policies.extractor.PROPRIO_POLICY_INDICES`);
            None (the default) picks what measured best for each mode (docs/training.md, "What
            the policy reads"): True with cameras, False in the privileged mode, where a clone
            that sees the velocities copies them and stalls. The observation keeps all 28.
        bc_log_std: Gaussian log-std set after BC, in [-5, 1] (DESIGN: about -2).
        critic_warmup_epochs: value-head regression epochs after BC, int >= 0.
        eval_episodes: final evaluation episodes, int >= 1 (held-out seeds).
        bc_eval_episodes: episodes of the BC-only evaluation before PPO, int >= 1 (the final
            evaluation's held-out seeds, so BC-only and final SR compare episode by episode).
        executor: how the action chunk is executed: ``"ensemble"`` (the default: temporal
            ensembling, ACT; :mod:`evovla_sb3.evaluation.executors`) or ``"first"`` (its first
            action alone). Evaluations and PPO's rollouts act with it; PPO's Gaussian is over
            the newest chunk's first action either way, and with the ensemble its sample takes
            that action's place in the mean (:class:`~evovla_sb3.wrappers.VecTemporalEnsemble`).
        dagger_executor: how DAgger's rollouts execute the learner's chunk, ``"first"`` (the
            default: the 72% Stack pixel clone was rolled out so) or ``"ensemble"`` (the 94%
            privileged clone's recipe, ``configs/privileged_clone.toml``).
        eval_every: PPO steps between periodic evaluations, int >= 0 (0: only at the end).
        periodic_eval_episodes: episodes per periodic evaluation, int >= 1.
        checkpoint_every: PPO steps between checkpoint bundles, int >= 0 (0: only at the end).
        max_episode_steps: episode cap override for training and evaluation envs, int >= 8, or
            None for the task's cap (400; 1000 for block_bridge). For smoke tests; the paper's
            numbers use the task caps.
        near_miss_episodes: near-miss episodes per perturbation kind for calibration, int >= 0.
        demos_dir: an existing demonstration folder of the task to use instead of collecting
            ``demos`` into the cache (None: collect; all of its demos are used).
        skip_corrupt: train on the intact episodes of demonstrations whose files differ from
            their checksums (a warning names the skipped ones), bool; False (the default): such
            a folder stops the run before any work (exit 2). ``evovla train --skip-corrupt``.
        ablations: names from ``ABLATIONS`` applied to the shaping.
        backbone: policy image backbone name (see ``evovla_sb3.policies``).
        features_dim: width of the policy's fused trunk, int in [8, 4096].
        device: torch device for the policy, world models and memory ("cpu", "cuda", "auto").
        exploration_budget: the shaping's exploration budget per stage (evovla only), finite
            >= 0, or None for the paper's uncapped curiosity (the default 0.5 is
            :data:`~evovla_sb3.rewards.budget.DEFAULT_BUDGET`: the reward probes rank right
            with it on every task, docs/rewards.md).
        hr_evaluator: the scorer of the evaluations' Hallucination Rate: ``"run"`` (the
            default: the run's own evaluator, through its shaping; the baselines' through a
            probe of it) or ``"shipped"`` (the task's shipped compact evaluator for every
            method, so HR compares across baselines and ablations, as the studies in
            ``configs/studies`` set it; a second scorer pass per evaluation step: +25% of the
            evaluation time for evovla).
        freeze_memory: whether the LHM memory stops learning once BC is done, bool. Its context
            tokens are policy inputs; trained on online, they drift under the cloned policy
            (docs/training.md, "PPO from the clone"). The memory still gates r_prog.
        ppo: :class:`PPOSettings` (the ``[ppo]`` table).
        sar: :class:`~evovla_sb3.rewards.sar.SARConfig` (``[sar]``: tau, alpha, the gate,
            theta; evovla only; ``no_smoothing`` / ``no_hard_negatives`` switch their fields).
        poe: :class:`~evovla_sb3.rewards.poe.POEConfig` (``[poe]``: the world models;
            ``action_dim`` is set from the env; ``no_poe`` drops it).
        memory: :class:`~evovla_sb3.rewards.memory.MemoryConfig` (``[memory]``: the LHM;
            ``input_dim`` is set from the scorer; ``no_memory`` drops it).
    """

    _what = "config"

    task: Literal[tuple(TASKS)] = "stack"
    baseline: Literal[BASELINES] = "evovla"
    # sized for <= 20 min on 2 CPU cores from an empty cache (docs/cli.md, "evovla train": the
    # phases' wall times as measured; a failed 400-step evaluation batch of 4 episodes ~21 s)
    total_steps: Annotated[int, _int(0)] = 12288
    seed: Annotated[int, _int(0)] = 0
    n_envs: Annotated[int, _int(1, 64)] = 4
    vec_env: Literal["dummy", "subproc"] = "dummy"
    image_size: Annotated[int, _int(16, 256)] = 64
    demos: Annotated[int, _int(1)] = 50
    calibrate_epochs: Annotated[int, _int(1)] = 6
    bc_epochs: Annotated[int, _int(0)] = 20
    bc_shift: Annotated[int, _int(0, 16)] = 0
    bc_lr: Annotated[float, _unit(low_open=True, high_open=True)] = 1e-3
    dagger_rounds: Annotated[int, _int(0)] = 2
    dagger_episodes: Annotated[int, _int(1)] = 12
    dagger_beta: Annotated[float, _unit()] = 0.5
    dagger_beta_decay: Annotated[float, _unit()] = 1.0
    dagger_epochs: Annotated[int, _int(1)] = 4
    dagger_noise: Annotated[float, _unit()] = 0.0
    privileged: bool = False
    policy_velocities: bool | None = None
    bc_log_std: Annotated[float, Field(ge=-5, le=1, allow_inf_nan=False)] = -2.0
    critic_warmup_epochs: Annotated[int, _int(0)] = 3
    eval_episodes: Annotated[int, _int(1)] = 50
    bc_eval_episodes: Annotated[int, _int(1)] = 50
    executor: Literal[_EXECUTORS] = "ensemble"
    dagger_executor: Literal[_EXECUTORS] = "first"
    eval_every: Annotated[int, _int(0)] = 4096
    periodic_eval_episodes: Annotated[int, _int(1)] = 4
    checkpoint_every: Annotated[int, _int(0)] = 4096
    max_episode_steps: Annotated[int, _int(8)] | None = None
    near_miss_episodes: Annotated[int, _int(0)] = 4
    demos_dir: str | None = None
    skip_corrupt: bool = False
    ablations: list[Literal[ABLATIONS]] = Field(default_factory=list)
    backbone: Annotated[str, Field(min_length=1)] = "cnn"
    features_dim: Annotated[int, _int(8, 4096)] = 256
    device: Annotated[str, Field(min_length=1)] = "cpu"
    freeze_memory: bool = True
    hr_evaluator: Literal[HR_EVALUATORS] = "run"
    exploration_budget: Annotated[float, Field(ge=0, allow_inf_nan=False)] | None = 0.5
    ppo: PPOSettings = Field(default_factory=PPOSettings)
    sar: SARConfig = Field(default_factory=SARConfig)
    poe: POEConfig = Field(default_factory=POEConfig)
    memory: MemoryConfig = Field(default_factory=MemoryConfig)

    @field_validator("demos_dir")
    @classmethod
    def _a_folder(cls, value: str | None) -> str | None:
        if value is not None and not value:
            raise ValueError(f"demos_dir = {value!r} must be a folder path (or left out)")
        return value

    @model_validator(mode="after")
    def _consistent(self) -> TrainConfig:
        if self.privileged and self.baseline == "evovla":
            raise ValueError(
                "privileged = true needs baseline 'bc_ppo' or 'ppo': the evovla shaping scores "
                "camera images, which the privileged-state policy has none of"
            )
        if self.ablations and self.baseline != "evovla":
            raise ValueError(
                f"ablations apply to baseline 'evovla' only (got baseline {self.baseline!r}); "
                "remove them or set baseline = 'evovla'"
            )
        return self

    @property
    def reads_velocities(self) -> bool:
        """Whether the policy reads proprio's velocities: ``policy_velocities``, or when unset
        True with cameras and False in the privileged mode."""
        if self.policy_velocities is None:
            return not self.privileged
        return self.policy_velocities


def config_from_dict(data: Any, source: str | None = None) -> TrainConfig:
    """Validate ``data`` (as read from a file or built in code) into a :class:`TrainConfig`."""
    return TrainConfig.from_mapping(data, source)


def load_config(path: str | Path, overrides: tuple[str, ...] | list[str] = ()) -> TrainConfig:
    """Read a TOML (``.toml``) or JSON (``.json``) training config, then ``overrides``
    (``KEY=VALUE``, dotted keys for nested tables: ``ppo.learning_rate=3e-4``), validated."""
    from evovla_sb3.loading import read_mapping

    data = read_mapping(path, ConfigError, "config file")
    source = f"{path} + --set" if overrides else str(path)
    return config_from_dict(apply_overrides(data, overrides), source)
