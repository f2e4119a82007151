"""``evovla train`` end to end: validate, prepare (cached), BC warm start, PPO, evaluate, report.

Phases, each timed into the report:

1. **validate** everything before any work (:func:`validate_run`): the config, the backbone,
   a ``demos_dir``, the output folder, and on ``--resume`` the latest bundle's task and policy
   shape. A problem raises a typed error (the CLI exits 2 with its message).
2. **prepare** what is missing into the cache, each reused by the next run
   (:mod:`evovla_sb3.training.preparation`): demonstrations (``config.demos`` at the config's
   image size), the stage dictionary (offline discovery from them), the compact evaluator
   (``config.calibrate_epochs``), and the IoU map from discovered to ground-truth stages
   (evaluation only: it serves the HR metric).
3. **BC** (not for ``ppo``): replay the demos through the shaping, L1 on normalized action
   chunks, log-std to ``bc_log_std``, critic warm-up (:mod:`evovla_sb3.training.bc`); then the
   first bundle at step 0 (the clone), a BC-only evaluation, and the step-0 bundle again with
   it (a run killed during that evaluation resumes from the clone and evaluates it again).
4. **PPO**: DualValuePPO (evovla) or SB3 PPO (baselines) on ``n_envs`` DummyVecEnv envs,
   periodic evaluation and bundles (:class:`~evovla_sb3.training.callbacks.TrainCallback`),
   TensorBoard logs in ``out/tb``.
5. **eval**: ``eval_episodes`` held-out seeds; the final bundle in ``out/final``; the report,
   written last: ``report.json`` exists only for a run that has finished.

``source`` (an :class:`~evovla_sb3.training.envs.EnvSource`) runs phases 3-5 on other envs of
the same spaces (``evovla deploy --finetune-steps``: a robot under its safety monitor) and
``init_from`` starts BC from a bundle's policy weights instead of a fresh policy.

``--resume`` continues from the latest bundle in ``out/checkpoints``: model, optimizer, step
count, shaping states, RNG states and the history continue; episodes in progress restart. A
bundle is committed by renames (:mod:`~evovla_sb3.training.checkpoints`), so a kill leaves the
previous bundle or the new one, and the next run's :func:`recover_partial` settles which.
"""

from __future__ import annotations

import contextlib
import time
from pathlib import Path

from rich.console import Console
from rich.progress import (
    TextColumn,
)

from evovla_sb3.errors import EvoVLAError
from evovla_sb3.evaluation.checkpoint import EVAL_SEED_OFFSET, evaluate_model
from evovla_sb3.training.bundle import (
    Bundle,
    copy_shaping_weights,
    load_bundle,
    restore_rng,
    restore_shaping,
    save_bundle,
)
from evovla_sb3.training.checkpoints import (
    check_compatible,
    latest_bundle,
    prune_bundles,
    recover_partial,
)
from evovla_sb3.training.config import TrainConfig
from evovla_sb3.training.envs import TRAIN_SEED_OFFSET, make_venv, shaping_config_for, shaping_of
from evovla_sb3.training.model import (
    act_through_executor,
    build_model,
    clones,
    hold_memory,
    start_fine_tuning,
)
from evovla_sb3.training.preparation import Prepared, cache_root, prepare
from evovla_sb3.training.report import (
    build_report,
    new_history,
    write_evaluations,
    write_figures,
    write_report,
)
from evovla_sb3.training.warm_start import progress_bar as _progress
from evovla_sb3.training.warm_start import warm_start

# cache_root and prepare are preparation's, importable from here as before the split
__all__ = ["DEVICES", "TrainInputError", "cache_root", "prepare", "run_training", "validate_run"]

DEVICES = ("cpu", "cuda", "auto")
KEEP_BUNDLES = 3  # newest periodic bundles kept (older deleted; step 0, the clone, stays)


class TrainInputError(EvoVLAError, ValueError):
    """Inputs of ``evovla train`` that do not fit together (checked before any work)."""


# ------------------------------------------------------------------------------ validation
def validate_run(
    config: TrainConfig, out: Path, resume: bool, source=None, trust_pickle: bool = False
) -> Bundle | None:
    """Check the whole request before any work; returns the bundle to resume from (or None).

    ``source``: the EnvSource the run will train on (None: the simulator); ``trust_pickle``:
    resume from a bundle whose files need unpickling (one written before safe bundles)."""
    from evovla_sb3.policies import BACKBONES

    if source is not None and config.dagger_rounds > 0:
        raise TrainInputError(
            f"dagger_rounds = {config.dagger_rounds}: DAgger labels what the policy visits with "
            "the simulator's scripted expert, which envs from a source (a robot) do not have; "
            "set dagger_rounds = 0 in the config"
        )
    if config.backbone not in BACKBONES:
        raise TrainInputError(
            f"backbone = {config.backbone!r} is not a registered backbone; choose one of "
            f"{', '.join(sorted(BACKBONES))}"
        )
    if config.device not in DEVICES:
        raise TrainInputError(f"device = {config.device!r}; choose one of {', '.join(DEVICES)}")
    if config.demos_dir is not None:
        from evovla_sb3.data.demos import read_manifest

        manifest = read_manifest(config.demos_dir)  # DemosError: missing / unfinished
        if manifest.task != config.task:
            raise TrainInputError(
                f"demos_dir {config.demos_dir} holds demonstrations of {manifest.task!r}, not "
                f"{config.task!r}; pass another folder or --task {manifest.task}"
            )
        from evovla_sb3.data.checksums import check_dataset

        # CorruptDemosError (exit 2) before any work, unless skip_corrupt
        check_dataset(config.demos_dir, manifest, config.skip_corrupt)
    if out.exists() and not out.is_dir():
        raise TrainInputError(f"--out {out} is a file; pass a folder")
    checkpoints = out / "checkpoints"
    recover_partial(checkpoints)  # settle a bundle a killed run was replacing, then look
    latest = latest_bundle(checkpoints)
    if resume:
        if latest is None:
            raise TrainInputError(
                f"--resume: {checkpoints} holds no complete checkpoint bundle (a run killed "
                "before its first one, the BC clone, has nothing to continue); start the run "
                "without --resume"
            )
        bundle = load_bundle(latest, trust_pickle)
        check_compatible(bundle, config)
        return bundle
    if latest is not None:
        raise TrainInputError(
            f"--out {out} already holds a run (checkpoint {latest.name}); pass --resume to "
            "continue it or choose another --out"
        )
    return None


# ------------------------------------------------------------------------------ the run
class _Run:
    """State shared by the phases of one run (the phases are the functions after run_training)."""

    def __init__(self, config, out, console, history, prepared, stats, shaping_config, source):
        self.config, self.out, self.console = config, out, console
        self.source = source
        self.history, self.prepared, self.stats = history, prepared, stats
        self.shaping_config = shaping_config
        self.model = self.venv = self.eval_venv = None
        self.progress = None  # the live progress display, when one is up (rich allows one)
        self.eval_seed = config.seed + EVAL_SEED_OFFSET
        self.memory_frozen = False  # the LHM memory's weights held (after BC, freeze_memory)
        self.shipped_evaluator = None  # loaded on the first evaluation (hr_evaluator)

    def meta(self) -> dict:
        p = self.prepared
        return {
            "hr_stage_map": None
            if p.stage_map is None
            else {str(k): v for k, v in p.stage_map.items()},
            "hr_stage_map_source": p.stage_map_source,
            "demos_dir": str(p.demos_dir) if p.demos_dir is not None else None,
        }

    def checkpoint(self, folder: Path | None = None) -> Path:
        step = int(self.model.num_timesteps)
        periodic = folder is None
        folder = folder or self.out / "checkpoints" / f"step_{step:08d}"
        path = save_bundle(
            folder,
            model=self.model,
            config=self.config,
            shaping_config=self.shaping_config,
            dictionary=self.prepared.dictionary,
            evaluator=self.prepared.evaluator,
            stats=self.stats,
            shaping=shaping_of(self.venv),
            history=self.history,
            extra=self.meta(),
        )
        if periodic:
            prune_bundles(self.out / "checkpoints", KEEP_BUNDLES)
        return path

    def _shipped_evaluator(self):
        """The shipped evaluator that scores every method's HR (``hr_evaluator = "shipped"``),
        or None: the run's own scores it (asked for, no camera, or a task that ships none,
        e.g. an unseen task of ``evovla deploy``)."""
        from evovla_sb3.rewards.compact import SHIPPED_DIR, load_default_evaluator

        cfg = self.config
        path = SHIPPED_DIR / f"{cfg.task}.pt"
        if cfg.privileged or cfg.hr_evaluator != "shipped" or not path.is_file():
            return None
        if self.shipped_evaluator is None:
            self.shipped_evaluator = load_default_evaluator(cfg.task)
        return self.shipped_evaluator

    def make_venv(self, n_envs: int, vec_env: str = "dummy"):
        """Policy envs of this run (its task, images, normalization, shaping, source)."""
        cfg, prepared = self.config, self.prepared
        return make_venv(
            cfg.task,
            n_envs,
            cfg.image_size,
            self.stats,
            self.shaping_config,
            prepared.evaluator,
            prepared.dictionary,
            cfg.max_episode_steps,
            self.source,
            cfg.privileged,
            vec_env=vec_env,
        )

    def make_training_venv(self):
        """PPO's envs: ``n_envs`` of them, where ``vec_env`` says."""
        return self.make_venv(self.config.n_envs, self.config.vec_env)

    def evaluate(self, episodes: int, label: str) -> dict:
        from evovla_sb3.rewards.sar import SARConfig

        if self.eval_venv is None:
            cfg = self.config
            self.eval_venv = self.make_venv(
                min(cfg.n_envs, max(episodes, cfg.periodic_eval_episodes))
            )
        train_shaping = shaping_of(self.venv)
        if train_shaping is not None:  # the eval shaping starts from the training weights
            copy_shaping_weights(train_shaping, shaping_of(self.eval_venv))
            hold_memory(self, shaping_of(self.eval_venv))
        probe = None
        shipped = self._shipped_evaluator()
        if shipped is not None:
            probe = (shipped, self.prepared.dictionary, SARConfig())
        elif self.shaping_config is None and not self.config.privileged:
            probe = (self.prepared.evaluator, self.prepared.dictionary, SARConfig())
        own = self.progress is None
        progress = _progress(self.console, TextColumn("SR {task.fields[sr]}")) if own else None
        if own:
            progress.start()
        else:
            progress = self.progress
        bar = progress.add_task(f"eval {label}", total=episodes, sr="-", rate=0.0)

        def tick(res):
            progress.update(bar, advance=1, sr=f"{res.success_rate:.0%}")

        try:
            result = evaluate_model(
                self.model,
                self.eval_venv,
                episodes,
                self.eval_seed,
                self.prepared.stage_map,
                probe=probe,
                on_episode=tick,
                executor=self.config.executor,
                score=not self.config.privileged,
            )
        finally:
            if own:
                progress.stop()
            else:
                progress.remove_task(bar)
        out = {"step": int(self.model.num_timesteps), "label": label, **result.to_json()}
        out["hr_stage_map"] = self.prepared.stage_map_source
        out["hr_evaluator"] = "shipped" if shipped is not None else "run"
        out["executor"] = self.config.executor
        return out


def _check_same_policy(bundle: Bundle, config: TrainConfig) -> None:
    """``init_from``'s policy must have the architecture ``config`` builds (its task may
    differ): the same baseline, image size, backbone, width and ablations."""
    from evovla_sb3.training.checkpoints import POLICY_FIELDS, shape_diff

    for key, (theirs, ours) in shape_diff(bundle, config, POLICY_FIELDS).items():
        raise TrainInputError(
            f"init_from {bundle.path}: its policy has {key} = {theirs!r}, this run {ours!r}; "
            f"set {key} = {theirs!r} in the config"
        )


def run_training(
    config: TrainConfig,
    out: str | Path,
    cache: str | Path | None = None,
    resume: bool = False,
    console: Console | None = None,
    source=None,
    init_from: str | Path | None = None,
    trust_pickle: bool = False,
) -> dict:
    """Run ``evovla train``; returns the report (also written to ``out/report.json``).

    The phases, each a function below: the inputs (:func:`_inputs`: restored from the bundle
    to resume, else prepared into the cache), the model (:func:`_resumed_model` or
    :func:`_new_model`), the warm start and the BC-only evaluation (:func:`_warm_start`), PPO
    (:func:`_learn`), the final evaluation (:func:`_final_evaluation`) and the outputs
    (:func:`_write_outputs`).

    ``source`` replaces the simulator envs (see the module docstring); ``init_from`` is a
    bundle whose policy weights the new policy starts from (same backbone and sizes);
    ``trust_pickle``: either may be a bundle whose files need unpickling.

    Raises (before any work): ConfigError, TrainInputError, BundleError, DemosError.
    """
    console = console or Console(stderr=True)
    out, cache = Path(out), cache_root(cache)
    bundle = validate_run(config, out, resume, source, trust_pickle)
    init_bundle = None
    if init_from is not None and bundle is None:
        init_bundle = load_bundle(init_from, trust_pickle)  # BundleError: not a bundle
        _check_same_policy(init_bundle, config)
    out.mkdir(parents=True, exist_ok=True)
    recover_partial(out)  # final/ of a run killed while writing it
    run = _Run(config, out, console, *_inputs(config, bundle, cache, console, source), source)
    run.venv = run.make_training_venv()
    try:
        if bundle is not None:
            _resumed_model(run, bundle)
            if bundle.step == 0 and not run.history["evals"]:  # killed during the first one
                _first_evaluation(run)
        else:
            _new_model(run, init_bundle)
            _warm_start(run, cloned=clones(config) or init_bundle is not None)
        _learn(run, bundle is not None)
        final = _final_evaluation(run)
        return _write_outputs(run, final, resumed=bundle is not None)
    finally:
        run.venv.close()
        if run.eval_venv is not None:
            run.eval_venv.close()


@contextlib.contextmanager
def _timed(run: _Run, phase: str):
    """Add the block's wall time to ``history["phases"][phase]``."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        run.history["phases"][phase] += time.perf_counter() - t0


def _inputs(config, bundle, cache, console, source) -> tuple:
    """``(history, prepared, stats, shaping_config)``: the bundle's to resume, else new ones
    with the demos, dictionary and evaluator prepared into the cache."""
    if bundle is None:
        from evovla_sb3.data.stats import load_task_stats

        history = new_history()
        edits = source.scene_edits if source is not None else ()
        prepared = prepare(config, cache, console, history["phases"], edits)
        return history, prepared, load_task_stats(config.task), shaping_config_for(config)
    stage_map = {int(k): int(v) for k, v in (bundle.meta.get("hr_stage_map") or {}).items()}
    demos_dir = bundle.meta.get("demos_dir")
    prepared = Prepared(
        Path(demos_dir) if demos_dir else None,
        bundle.load_dictionary(),
        bundle.load_evaluator(config.device if config.device != "auto" else "cpu"),
        stage_map or None,
        bundle.meta.get("hr_stage_map_source", "identity"),
    )
    console.print(f"resuming from {bundle.path} (step {bundle.step})", highlight=False)
    return bundle.history, prepared, bundle.stats, bundle.shaping_config


def _resumed_model(run: _Run, bundle) -> None:
    """The bundle's model, shaping state, clone anchor and RNG states, acting as it did."""
    config = run.config
    run.model = bundle.load_model(env=run.venv, device=config.device)
    act_through_executor(run)
    run.model.tensorboard_log = str(run.out / "tb")
    restore_shaping(shaping_of(run.venv), bundle.shaping_state(), episodes=True)
    anchor = bundle.anchor_state()
    start_fine_tuning(run, anchor is not None or clones(config), anchor)
    restore_rng(bundle.rng_state())
    run.venv.seed(config.seed + TRAIN_SEED_OFFSET + run.model.num_timesteps)


def _new_model(run: _Run, init_bundle) -> None:
    """A new DualValuePPO; with ``init_from``, the bundle's policy weights and shaping state."""
    config = run.config
    run.model = build_model(config, run.venv, run.out)
    if init_bundle is not None:
        start = init_bundle.load_model(device=config.device)
        run.model.policy.load_state_dict(start.policy.state_dict())
        if not clones(config):  # BC sets it after cloning; here the bundle is the clone
            from evovla_sb3.training.bc import set_log_std

            set_log_std(run.model.policy, config.bc_log_std)
        # the shaping's world models and memory as the clone was trained beside them (the
        # memory's tokens are policy inputs; BundleError when the bundle's shaping differs)
        if run.shaping_config is not None:
            restore_shaping(shaping_of(run.venv), init_bundle.shaping_state(), episodes=False)
        run.history["init_from"] = str(init_bundle.path)
    run.venv.seed(config.seed + TRAIN_SEED_OFFSET)


def _warm_start(run: _Run, cloned: bool) -> None:
    """BC with its DAgger rounds (when the method clones), then PPO's fine-tuning setup, the
    step-0 bundle and the first evaluation."""
    warm = clones(run.config)
    with _timed(run, "bc"):
        if warm:
            warm_start(run, run.console)
    act_through_executor(run)  # after DAgger, which acts on the plain envs
    start_fine_tuning(run, cloned)
    run.checkpoint()  # the clone is committed before its evaluation, which may take minutes
    _first_evaluation(run)


def _first_evaluation(run: _Run) -> None:
    """The BC-only (or initial) evaluation at step 0, then the step-0 bundle again with it."""
    config, history = run.config, run.history
    warm = clones(config)
    with _timed(run, "eval"):
        episodes = config.bc_eval_episodes if warm else config.periodic_eval_episodes
        first = run.evaluate(episodes, "BC only" if warm else "initial")
    history["evals"].append(first)
    if warm:
        history["bc"]["bc_only"] = first
    run.checkpoint()


def _final_evaluation(run: _Run) -> dict:
    """The final evaluation on ``eval_episodes`` held-out seeds (the BC-only one when PPO took
    no step and it ran the same seeds)."""
    config = run.config
    bc_only = run.history["bc"].get("bc_only")
    with _timed(run, "eval"):
        if (
            run.model.num_timesteps == 0
            and bc_only is not None
            and bc_only["episodes"] == config.eval_episodes
        ):
            return {**bc_only, "label": "final"}
        return run.evaluate(config.eval_episodes, "final")


def _write_outputs(run: _Run, final: dict, resumed: bool) -> dict:
    """report.json, its figures, evaluations.npz and the final bundle; returns the report."""
    import torch as th

    history, out = run.history, run.out
    history["final"] = final
    history["resumed"] = bool(history.get("resumed")) or resumed
    final_bundle = out / "final"
    report = build_report(
        history,
        final,
        run.config.to_dict(),
        run.model.num_timesteps,
        {
            "final_bundle": str(final_bundle),
            "resumed": history["resumed"],
            "torch_threads": th.get_num_threads(),
        },
    )
    report["figures"] = [str(p) for p in write_figures(report, out)]
    write_evaluations([*history["evals"], final], run.config.periodic_eval_episodes, out)
    run.checkpoint(final_bundle)
    write_report(report, out)  # last: a report says the run finished and final/ is there
    return report


def _learn(run: _Run, resumed: bool) -> None:
    from evovla_sb3.training.callbacks import TrainCallback

    config, model, phases = run.config, run.model, run.history["phases"]
    remaining = config.total_steps - int(model.num_timesteps)
    if remaining <= 0:
        return
    eval_time = {"s": 0.0}

    def periodic() -> dict:
        result = run.evaluate(config.periodic_eval_episodes, f"step {model.num_timesteps}")
        run.history["evals"].append(result)
        return result

    def add_time(name: str, seconds: float) -> None:
        phases[name] += seconds
        eval_time["s"] += seconds

    rate = TextColumn("{task.fields[rate]:.1f} steps/s")
    with _progress(run.console, TextColumn("SR {task.fields[sr]}"), rate) as progress:
        bar = progress.add_task(
            "PPO", total=config.total_steps, completed=model.num_timesteps, sr="-", rate=0.0
        )
        run.progress = progress
        callback = TrainCallback(
            run.history,
            periodic,
            run.checkpoint,
            config.eval_every,
            config.checkpoint_every,
            (progress, bar),
            add_time,
        )
        t0 = time.perf_counter()
        model.learn(
            remaining,
            callback=callback,
            reset_num_timesteps=not resumed,
            tb_log_name=config.baseline,
        )
        run.progress = None
        phases["ppo"] += time.perf_counter() - t0 - eval_time["s"]
    run.checkpoint()  # the last step count, for a resume killed during the final evaluation
