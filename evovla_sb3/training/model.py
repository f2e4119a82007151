"""The model PPO fine-tunes: EvoVLAPolicy's arguments, DualValuePPO for every baseline, and
what the fine-tuning needs once BC is done (the clone anchor, the frozen LHM memory, PPO acting
through the temporal ensemble). ``run`` arguments are the pipeline's run state."""

from __future__ import annotations

from pathlib import Path

from evovla_sb3.training.config import TrainConfig
from evovla_sb3.training.envs import shaping_of

__all__ = ["act_through_executor", "build_model", "clones", "hold_memory", "policy_kwargs_for",
           "start_fine_tuning"]  # fmt: skip

CHUNK_SIZE = 8  # DESIGN section 6 / paper Table 7


def policy_kwargs_for(config: TrainConfig) -> dict:
    """EvoVLAPolicy's arguments for ``config``: the pixel policy, or the privileged-state MLP
    (wider vector encoders and a 2 x 512 actor trunk: it must resolve millimetres)."""
    from evovla_sb3.policies.extractor import PROPRIO_POLICY_INDICES

    kwargs = dict(backbone=config.backbone, chunk_size=CHUNK_SIZE, features_dim=config.features_dim)
    extractor: dict = {}
    if not config.reads_velocities:
        extractor["proprio_indices"] = PROPRIO_POLICY_INDICES
    if config.privileged:
        kwargs.update(allow_privileged=True, net_arch=dict(pi=[512, 512], vf=[256]))
        extractor["vector_dim"] = 256
    if extractor:
        kwargs["features_extractor_kwargs"] = extractor
    return kwargs


def build_model(config: TrainConfig, venv, out: Path):
    from evovla_sb3.algos import DualValuePPO
    from evovla_sb3.policies import EvoVLAPolicy

    p = config.ppo
    # PPOSettings' fields are DualValuePPO's keyword names
    kwargs = p.to_dict()
    kwargs.update(
        seed=config.seed,
        device=config.device,
        tensorboard_log=str(out / "tb"),
        policy_kwargs=policy_kwargs_for(config),
        verbose=0,
    )
    if config.baseline != "evovla":
        # the baselines: no intrinsic stream, so rho = 0 gives SB3 PPO's advantages and
        # returns exactly (tests/test_dual_ppo.py), with the same fine-tuning levers as evovla
        kwargs.update(rho=0.0, vf_coef_intrinsic=0.0)
    return DualValuePPO(EvoVLAPolicy, venv, **kwargs)


def start_fine_tuning(run, cloned: bool, anchor: dict | None = None) -> None:
    """What PPO needs once BC is done: the clone anchor (``ppo.anchor_coef``; ``anchor``: the
    weights a resumed run saved) and the frozen LHM memory (``freeze_memory``). ``cloned``:
    whether the policy is a clone (BC ran, or ``init_from``); PPO from scratch has nothing
    to anchor to, and its memory keeps learning."""
    if cloned:
        run.model.set_anchor(anchor)
    run.memory_frozen = run.config.freeze_memory and cloned
    hold_memory(run, shaping_of(run.venv))


def clones(config: TrainConfig) -> bool:
    """Whether the run's PPO starts from a BC clone."""
    return config.baseline != "ppo" and config.bc_epochs > 0


def hold_memory(run, shaping) -> None:
    if shaping is not None and shaping.progress is not None:
        shaping.progress.learning = not run.memory_frozen


def act_through_executor(run) -> None:
    """PPO's rollouts execute the chunk as the evaluation does: through the temporal ensemble
    when ``executor = "ensemble"`` (:class:`~evovla_sb3.wrappers.VecTemporalEnsemble`).

    Only PPO acts through the wrapper: DAgger's rollouts (which mix in the expert's actions)
    and the critic warm-up run before it is put on, on the plain training envs."""
    if run.config.executor == "ensemble":
        from evovla_sb3.wrappers import VecTemporalEnsemble

        run.venv = VecTemporalEnsemble(run.venv, run.model.policy)
        run.model.set_env(run.venv)
