"""The BC warm start of ``evovla train``: demo replay, BC, DAgger rounds, log-std, critics.

:func:`warm_start` runs phase 3 of :mod:`evovla_sb3.training.pipeline` on the run's policy:
the demonstrations replayed through the shaping (:func:`~evovla_sb3.training.bc.replay_demos`),
L1 behaviour cloning of the action chunks, ``TrainConfig.dagger_rounds`` DAgger rounds with the
scripted expert as the labeller (:mod:`evovla_sb3.data.dagger`), the Gaussian's log-std, and the
critic warm-up. ``run`` is the pipeline's run state (config, out, model, venv, stats, shaping
config, prepared artefacts, history).
"""

from __future__ import annotations

import warnings

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from evovla_sb3.training.bundle import copy_shaping_weights
from evovla_sb3.training.envs import TRAIN_SEED_OFFSET, shaping_of

__all__ = ["DAGGER_ROUND_SEEDS", "DAGGER_SEED_OFFSET", "progress_bar", "warm_start"]

#: DAgger rollouts reset from seed + DAGGER_SEED_OFFSET + round * DAGGER_ROUND_SEEDS + i: apart
#: from the demos (seed + i), the training envs (TRAIN_SEED_OFFSET) and evaluation (1,000,000)
DAGGER_SEED_OFFSET, DAGGER_ROUND_SEEDS = 200_000, 10_000


def progress_bar(console: Console, *extra) -> Progress:
    """The rich progress display every phase of ``evovla train`` uses (stderr)."""
    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        *extra,
        TimeElapsedColumn(),
    )
    return Progress(*columns, console=console)


def warm_start(run, console: Console) -> None:
    """BC on the replayed demos, log-std, critic warm-up (history["bc"] gets the losses)."""
    from evovla_sb3.data.demos import load_demos
    from evovla_sb3.data.stats import Normalizer
    from evovla_sb3.envs import task_class
    from evovla_sb3.rewards.shaping import EvoVLAShaping
    from evovla_sb3.training import bc

    config, policy = run.config, run.model.policy
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=UserWarning, module=r"minari(\.|$)")
        demos = load_demos(run.prepared.demos_dir, config.skip_corrupt)
    cls = task_class(config.task)
    replay_shaping = None
    if run.shaping_config is not None:
        cfg = run.shaping_config
        if cfg.poe is not None:  # as VecEvoVLAReward sets it
            cfg = cfg.replace(poe=cfg.poe.replace(action_dim=7))
        replay_shaping = EvoVLAShaping(
            run.prepared.evaluator, run.prepared.dictionary, 1, cfg, cls.instruction
        )
    steps = sum(len(d) for d in demos)
    batches = -(-steps // 64) * config.bc_epochs
    with progress_bar(console) as progress:
        replay_bar = progress.add_task("BC replay (demo steps)", total=steps)
        data = bc.replay_demos(
            demos,
            Normalizer(run.stats),
            policy.chunk_size,
            config.ppo.gamma,
            replay_shaping,
            cls.object_names,
            (progress, replay_bar),
            keys=("proprio", "state") if config.privileged else bc.POLICY_BASE_KEYS,
        )
        if replay_shaping is not None:  # the world models and memory keep what they learned
            copy_shaping_weights(replay_shaping, shaping_of(run.venv))
        bc_bar = progress.add_task("BC (minibatches)", total=batches)
        before = bc.bc_l1(policy, data)
        losses = bc.behaviour_clone(
            policy,
            data,
            config.bc_epochs,
            seed=config.seed,
            progress=(progress, bc_bar),
            shift=config.bc_shift,
            lr=config.bc_lr,
        )
        demo_rows = len(data)
        data, dagger = _dagger(run, data, progress)
    bc.set_log_std(policy, config.bc_log_std)
    critic = bc.warm_up_critics(
        policy,
        data,
        config.critic_warmup_epochs,
        dual=config.baseline == "evovla",
        seed=config.seed,
    )
    run.history["bc"].update(
        samples=len(data),
        demo_samples=demo_rows,
        l1_before=before,
        losses=losses,
        critic=critic,
        demos=len(demos),
        dagger=dagger,
    )


def _dagger(run, data, progress) -> tuple[object, list[dict]]:
    """DAgger rounds after BC (TrainConfig.dagger_*): roll out, label, aggregate, refit.

    Returns the aggregated BC data and one summary per round (rollout SR, expert share, rows,
    the BC loss after the refit). Each round's seeds, executed actions and expert labels are
    written to ``out/dagger/round_<k>.npz`` (BC's own folder; no images, no ground truth).
    """
    from evovla_sb3.data.dagger import ExpertLabeller, beta_schedule, collect_dagger
    from evovla_sb3.data.stats import Normalizer
    from evovla_sb3.evaluation.executors import make_executor
    from evovla_sb3.training import bc

    config, model = run.config, run.model
    if config.dagger_rounds == 0:
        return data, []
    normalizer = Normalizer(run.stats)
    venv = _labelled_venv(run)
    labeller = ExpertLabeller(venv)
    summaries, parts = [], [data]
    offset = int(data.demo_index.max()) + 1 if len(data) else 0

    policy_fn = make_executor(config.dagger_executor, model)

    for r in range(1, config.dagger_rounds + 1):
        beta = beta_schedule(config.dagger_beta, config.dagger_beta_decay, r)
        bar = progress.add_task(
            f"DAgger {r} (episodes, expert {beta:.2f})", total=config.dagger_episodes
        )
        rollouts = collect_dagger(
            venv,
            labeller,
            policy_fn,
            config.dagger_episodes,
            beta,
            seed=config.seed + DAGGER_SEED_OFFSET + r * DAGGER_ROUND_SEEDS,
            to_env=normalizer.normalize_action,
            from_env=normalizer.unnormalize_action,
            noise=config.dagger_noise,
            progress=(progress, bar),
        )
        rollouts.save(run.out / "dagger" / f"round_{r}.npz")
        rows = bc.dagger_data(
            rollouts, normalizer, model.policy.chunk_size, config.ppo.gamma, offset
        )
        offset += config.dagger_episodes
        parts.append(rows)
        data = bc.concat_demo_data(parts)
        fit_bar = progress.add_task(
            f"DAgger {r} BC (minibatches)", total=-(-len(data) // 64) * config.dagger_epochs
        )
        losses = bc.behaviour_clone(
            model.policy,
            data,
            config.dagger_epochs,
            seed=config.seed + r,
            progress=(progress, fit_bar),
            shift=config.bc_shift,
            lr=config.bc_lr,
        )
        summaries.append(
            {
                "round": r,
                "beta": beta,
                "episodes": config.dagger_episodes,
                "rollout_success_rate": float(rollouts.successes.mean()),
                "expert_share": float(rollouts.expert_acted.mean()),
                "rows": len(rows),
                "total_rows": len(data),
                "loss": losses[-1] if losses else None,
            }
        )
    if venv is not run.venv:  # what the shaping learned during the rounds goes on with PPO
        if shaping_of(venv) is not None:
            copy_shaping_weights(shaping_of(venv), shaping_of(run.venv))
        venv.close()
    # PPO's first reset must come from the training seeds again
    run.venv.seed(config.seed + TRAIN_SEED_OFFSET)
    return data, summaries


def _labelled_venv(run):
    """The venv DAgger rolls out in: the training one, or with ``vec_env = "subproc"`` (whose
    simulators the expert cannot read from this process) a DummyVecEnv twin of it, its shaping
    starting from the training shaping's weights."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    if isinstance(run.venv.unwrapped, DummyVecEnv):
        return run.venv
    twin = run.make_venv(run.config.n_envs)
    if shaping_of(twin) is not None:
        copy_shaping_weights(shaping_of(run.venv), shaping_of(twin))
    return twin
