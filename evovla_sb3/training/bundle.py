"""Checkpoint bundles: everything that rebuilds a training run's policy and observations.

DESIGN section 10. A bundle is a folder, written atomically (a temporary sibling folder, then
one rename), so a run killed at any moment leaves only complete bundles behind::

    step_00004096/
      bundle.json          format, task, baseline, step, policy spec, the model's spaces,
                           schedules and classes (model_objects), file list and SHA-256
                           of every file (written last)
      model.zip            the SB3 model: policy weights, optimizer state, num_timesteps
      train_config.json    the TrainConfig of the run
      shaping_config.json  ShapingConfig.to_dict() (null for the baselines without shaping)
      dictionary.json      the stage dictionary the evaluator scores against
      evaluator.pt         the compact evaluator checkpoint
      normalization.json   the task-aligned action / proprio stats
      shaping_state.pt     tracker, POE (models, optimizer, replay, RNG) and LHM state_dict()s
      rng.pt               torch (uint8 tensor) / numpy / python (lists) RNG states
      history.json         the training history so far (periodic evals, reward terms, phases)

:func:`load_bundle` validates the format, checks every file against the SHA-256 manifest
(a truncated or corrupted copy is refused before anything loads; it is no signature: a sender
can rewrite the manifest) and reads the small files; the model and evaluator are loaded on
demand.

Bundles are untrusted input (DESIGN section 10): nothing in one is unpickled. The ``.pt`` files
hold tensors, numbers, strings, lists and dicts only (``torch.load(weights_only=True)``); the
SB3 zip's pickled attributes are rebuilt from ``bundle.json`` (:mod:`.safe_model`). A file that
would need unpickling, or a bundle of the format before this one, is refused
(:class:`UnsafeBundleError`) unless the caller passes ``trust_pickle=True`` (``--trust-pickle``;
it then warns, :class:`UnsafeBundleWarning`); :func:`upgrade_bundle` (``evovla bundle
upgrade``) converts a trusted old bundle.

:func:`check_compatible` refuses a bundle of another task, baseline or policy shape, naming
the mismatch (``--resume`` and ``evovla eval`` exit 2 on it).
"""

from __future__ import annotations

import json
import os
import random
import shutil
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from evovla_sb3.data.stats import StatsError, validate_stats
from evovla_sb3.fileio import file_sha256
from evovla_sb3.training.bundle_files import (
    ANCHOR,
    BUNDLE_FORMAT,
    LEGACY_FORMATS,
    META,
    MODEL,
    BundleError,
    CorruptBundleError,
    UnsafeBundleError,
    UnsafeBundleWarning,
    check_history,
    check_meta,
    fix_hint,
    needs_pickle,
    read_member,
    verify_manifest,
)
from evovla_sb3.training.config import TrainConfig, config_from_dict
from evovla_sb3.training.safe_model import (
    DamagedModelError,
    UnsafeFileError,
    load_model,
    save_model,
    weights_only_load,
)

__all__ = [
    "BUNDLE_FORMAT",
    "Bundle",
    "BundleError",
    "CorruptBundleError",
    "UnsafeBundleError",
    "UnsafeBundleWarning",
    "copy_shaping_weights",
    "load_bundle",
    "policy_spec",
    "restore_rng",
    "restore_shaping",
    "save_bundle",
    "shaping_state",
    "upgrade_bundle",
]

# per-env buffers of LongHorizonMemory: episode state, reset at every episode start
_LHM_EPISODE_BUFFERS = ("items", "valid", "timestamps", "uses", "t", "gru_state", "prev_x")


def _tensors_only(obj):
    """``obj`` with numpy arrays as tensors, numpy scalars as Python numbers (weights-only)."""
    if isinstance(obj, dict):
        return {k: _tensors_only(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_tensors_only(v) for v in obj)
    if isinstance(obj, np.ndarray):
        return th.from_numpy(obj.copy())
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def policy_spec(observation_space, action_space) -> dict[str, Any]:
    """The shapes a policy was built for: observation key -> shape/size, action shape."""
    obs = {}
    for key, space in observation_space.spaces.items():
        shape = getattr(space, "n", None)
        obs[key] = [int(shape)] if shape is not None else [int(s) for s in space.shape]
    return {"observation": obs, "action": [int(s) for s in action_space.shape]}


def rng_state() -> dict:
    """The global torch / numpy / python RNG states: a uint8 tensor, ints and lists only."""
    numpy_state = np.random.get_state()  # noqa: NPY002 - SB3 seeds the legacy global one
    return _safe_rng(
        {"torch": th.get_rng_state(), "numpy": numpy_state, "python": random.getstate()}
    )


def restore_rng(state: dict) -> None:
    """Restore :func:`rng_state` output (the global torch / numpy / python generators);
    also the numpy / tuple states of bundles written before safe bundles."""
    th.set_rng_state(state["torch"])
    name, key, pos, has_gauss, gauss = state["numpy"]
    np.random.set_state((name, np.asarray(key, np.uint32), pos, has_gauss, gauss))  # noqa: NPY002
    version, internal, gauss_next = state["python"]
    random.setstate((version, tuple(internal), gauss_next))


def shaping_state(shaping) -> dict | None:
    """The tracker / POE / LHM ``state_dict()``s of an EvoVLAShaping (None without shaping)."""
    if shaping is None:
        return None
    out: dict[str, Any] = {"tracker": shaping.stage.tracker.state_dict(), "poe": None, "lhm": None}
    if shaping.curiosity is not None:
        out["poe"] = shaping.curiosity.model.state_dict()
    if shaping.progress is not None:
        out["lhm"] = shaping.progress.memory.state_dict()
    return out


def _fit_memory(state: dict, memory) -> dict:
    """An LHM state for ``memory``'s env count: the learned weights and optimizer of ``state``,
    this instance's (reset) per-env episode buffers where the counts differ."""
    if state["n_envs"] == memory.n_envs:
        return state
    own = memory.state_dict()["module"]
    module = {
        k: (own[k] if k.split(".")[-1] in _LHM_EPISODE_BUFFERS else v)
        for k, v in state["module"].items()
    }
    return {**state, "n_envs": memory.n_envs, "module": module}


def restore_shaping(shaping, state: dict | None, episodes: bool = True) -> None:
    """Load :func:`shaping_state` output into ``shaping``.

    Args:
        shaping: an EvoVLAShaping built with the bundle's shaping config.
        state: the saved state (None: nothing to restore).
        episodes: also restore the tracker (only when the env counts match; episodes in
            progress restart anyway, so the tracker matters only between resets).
    """
    if state is None or shaping is None:
        return
    if (state["poe"] is None) != (shaping.curiosity is None) or (state["lhm"] is None) != (
        shaping.progress is None
    ):
        raise BundleError(
            "the bundle's shaping state has POE/LHM where this shaping has none (or the other "
            "way round): rebuild the shaping from the bundle's shaping_config.json"
        )
    tracker = shaping.stage.tracker
    if episodes and len(state["tracker"]["kappa"]) == tracker.n_envs:
        tracker.load_state_dict(state["tracker"])
    if state["poe"] is not None:
        shaping.curiosity.model.load_state_dict(state["poe"])
    if state["lhm"] is not None:
        shaping.progress.memory.load_state_dict(_fit_memory(state["lhm"], shaping.progress.memory))


def copy_shaping_weights(source, target) -> None:
    """Hand ``source``'s learned POE / LHM weights to ``target`` (any env counts)."""
    restore_shaping(target, shaping_state(source), episodes=False)


def save_bundle(
    folder: str | Path,
    *,
    model,
    config: TrainConfig,
    shaping_config,
    dictionary,
    evaluator,
    stats: dict,
    shaping,
    history: dict,
    extra: dict | None = None,
) -> Path:
    """Write a bundle to ``folder`` atomically; replaces an existing bundle of that name.

    Args:
        folder: the bundle folder to create (e.g. ``out/checkpoints/step_00004096``).
        model: the SB3 model (PPO or DualValuePPO); its ``num_timesteps`` is the step count.
        config: the run's TrainConfig.
        shaping_config: the ShapingConfig, or None for baselines without shaping.
        dictionary: the StageDictionary.
        evaluator: the CompactEvaluator.
        stats: the normalization stats dict.
        shaping: the training EvoVLAShaping (its states are saved), or None.
        history: JSON-serializable training history.
        extra: more JSON metadata for ``bundle.json`` (e.g. the HR stage map).
    """
    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = folder.with_name(f".tmp-{folder.name}-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        model_objects = save_model(model, tmp / MODEL)
    except TypeError as err:
        raise BundleError(f"{folder}: cannot write the model without pickles ({err})") from err
    (tmp / "train_config.json").write_text(json.dumps(config.to_dict(), indent=1) + "\n")
    shaping_json = None if shaping_config is None else shaping_config.to_dict()
    (tmp / "shaping_config.json").write_text(json.dumps(shaping_json, indent=1) + "\n")
    dictionary.save(tmp / "dictionary.json")
    evaluator.save(tmp / "evaluator.pt")
    (tmp / "normalization.json").write_text(json.dumps(stats, indent=1) + "\n")
    th.save(_tensors_only(shaping_state(shaping)), tmp / "shaping_state.pt")
    th.save(rng_state(), tmp / "rng.pt")
    anchor = getattr(model, "anchor_policy", None)
    if anchor is not None:  # the clone DualValuePPO's anchor loss holds the policy to
        th.save(anchor.state_dict(), tmp / ANCHOR)
    (tmp / "history.json").write_text(json.dumps(history, indent=1) + "\n")
    meta = {
        "format": BUNDLE_FORMAT,
        "task": config.task,
        "baseline": config.baseline,
        "step": int(model.num_timesteps),
        "algorithm": type(model).__name__,
        "policy": policy_spec(model.observation_space, model.action_space),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        **(extra or {}),
        "model_objects": model_objects,
    }
    return _finish(tmp, folder, meta)


def _finish(tmp: Path, folder: Path, meta: dict) -> Path:
    """Add the file list and SHA-256 manifest, write ``bundle.json`` last (it marks the bundle
    complete) and move ``tmp`` to ``folder`` atomically."""
    files = sorted(p.name for p in tmp.iterdir() if p.name != META)
    meta = {**meta, "files": files, "sha256": {name: file_sha256(tmp / name) for name in files}}
    (tmp / META).write_text(json.dumps(meta, indent=1) + "\n")
    old = folder.with_name(f".old-{folder.name}-{os.getpid()}")
    if folder.exists():
        os.replace(folder, old)
    os.replace(tmp, folder)
    shutil.rmtree(old, ignore_errors=True)
    return folder


@dataclass
class Bundle:
    """A loaded bundle's small parts; :meth:`load_model` / :meth:`load_evaluator` load the rest.

    ``trust_pickle``: the user allowed unpickling (``--trust-pickle``); ``unpickled`` names the
    files that needed it."""

    path: Path
    meta: dict
    config: TrainConfig
    shaping_config: Any
    stats: dict
    history: dict
    trust_pickle: bool = False
    unpickled: list[str] = field(default_factory=list)

    @property
    def task(self) -> str:
        return self.meta["task"]

    @property
    def step(self) -> int:
        return int(self.meta["step"])

    def _load(self, name: str):
        try:
            return weights_only_load(self.path / name, self.trust_pickle, fix_hint(self.path))
        except UnsafeFileError as err:
            raise UnsafeBundleError(str(err)) from None

    def load_dictionary(self):
        from evovla_sb3.stages.dictionary import load_dictionary

        return load_dictionary(self.path / "dictionary.json")

    def load_evaluator(self, device: str = "cpu"):
        import pickle

        from evovla_sb3.rewards.compact import CompactEvaluator

        try:
            return CompactEvaluator.load(self.path / "evaluator.pt", device=device)
        except pickle.UnpicklingError:
            raise UnsafeBundleError(
                f"{self.path / 'evaluator.pt'}: it holds pickled objects; loading it would run "
                f"code the file names: refused. {fix_hint(self.path)}"
            ) from None

    def shaping_state(self) -> dict | None:
        state = self._load("shaping_state.pt")
        if state is not None and state.get("tracker") is not None:  # the tracker keeps numpy
            state["tracker"] = {
                k: v.numpy() if isinstance(v, th.Tensor) else v for k, v in state["tracker"].items()
            }
        return state

    def rng_state(self) -> dict:
        return self._load("rng.pt")

    def anchor_state(self) -> dict | None:
        """The clone anchor's policy weights (None: the run kept no anchor)."""
        return self._load(ANCHOR) if (self.path / ANCHOR).is_file() else None

    def load_model(self, env=None, device: str = "cpu"):
        """The SB3 model (DualValuePPO or PPO as saved), optionally bound to ``env``; its
        spaces, schedules and classes come from ``bundle.json`` (nothing is unpickled)."""
        from stable_baselines3 import PPO

        from evovla_sb3.algos import DualValuePPO

        cls = DualValuePPO if self.meta["algorithm"] == "DualValuePPO" else PPO
        objects = self.meta.get("model_objects")
        try:
            return load_model(
                cls, self.path / MODEL, objects, env, device, self.trust_pickle, fix_hint(self.path)
            )
        except UnsafeFileError as err:
            raise UnsafeBundleError(str(err)) from None
        except DamagedModelError as err:
            raise CorruptBundleError(f"{err}; use another checkpoint") from None


def load_bundle(path: str | Path, trust_pickle: bool = False) -> Bundle:
    """Read a bundle folder; :class:`BundleError` says why it is not one.

    Checked before anything loads: the format, the SHA-256 of every file
    (:class:`CorruptBundleError`), and that no file needs unpickling
    (:class:`UnsafeBundleError`, unless ``trust_pickle``: then the bundle loads, and warns with
    :class:`UnsafeBundleWarning`)."""
    from evovla_sb3.rewards.shaping import ShapingConfig

    path = Path(path)
    meta_file = path / META
    if not path.is_dir() or not meta_file.is_file():
        raise BundleError(
            f"{path} is not a checkpoint bundle (no {META}); pass a folder written by "
            "`evovla train`, e.g. OUT/final or OUT/checkpoints/step_N"
        )
    meta = read_member(path, META)
    fmt = meta.get("format") if isinstance(meta, dict) else None
    if fmt != BUNDLE_FORMAT and fmt not in LEGACY_FORMATS:
        raise BundleError(f"{meta_file}: format {fmt!r:.60}, expected {BUNDLE_FORMAT!r}")
    check_meta(meta, meta_file)
    try:
        missing = [f for f in meta["files"] if not (path / f).is_file()]
        if missing:
            raise BundleError(f"{path} is incomplete: missing {missing}")
        if fmt in LEGACY_FORMATS:
            if not trust_pickle:
                raise UnsafeBundleError(
                    f"{path} was written before safe bundles ({fmt}): its {MODEL}, rng.pt and "
                    "shaping_state.pt hold pickled objects, and loading them would run code the "
                    f"files name: refused. {fix_hint(path)}"
                )
            unpickled = [f for f in meta["files"] if f in (MODEL, "rng.pt", "shaping_state.pt")]
        else:
            verify_manifest(path, meta)
            unsafe = needs_pickle(path, meta)
            if unsafe and not trust_pickle:
                raise UnsafeBundleError(unsafe[0][1])
            unpickled = [name for name, _ in unsafe]
        saved = read_member(path, "train_config.json")
        # bundles saved before policy_velocities existed read all 28 proprio entries
        if isinstance(saved, dict):
            saved.setdefault("policy_velocities", True)
        config = config_from_dict(saved, str(path / "train_config.json"))
        shaping_json = read_member(path, "shaping_config.json")
        shaping_config = None if shaping_json is None else ShapingConfig.from_dict(shaping_json)
        stats = validate_stats(
            read_member(path, "normalization.json"), str(path / "normalization.json")
        )
        history = check_history(read_member(path, "history.json"), path / "history.json")
    except (KeyError, StatsError) as err:
        raise BundleError(f"{path} is damaged ({err}); use another checkpoint") from err
    if unpickled:
        warnings.warn(
            f"--trust-pickle: {path}: {', '.join(unpickled)} load by unpickling, which runs any "
            "code they hold (you said you trust this bundle)",
            UnsafeBundleWarning,
            stacklevel=2,
        )
    return Bundle(path, meta, config, shaping_config, stats, history, trust_pickle, unpickled)


def upgrade_bundle(old: str | Path, out: str | Path | None = None) -> Path:
    """Rewrite a bundle (of the old format, or holding pickles) as a safe one at ``out``
    (default: in place, atomically). Loading ``old`` unpickles it: call it only on bundles from
    a source the user trusts. Returns the new bundle's folder."""
    with warnings.catch_warnings():  # the caller trusts it: that is what upgrading means
        warnings.simplefilter("ignore", UnsafeBundleWarning)
        bundle = load_bundle(old, trust_pickle=True)
    folder = Path(out) if out is not None else bundle.path
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = folder.with_name(f".tmp-{folder.name}-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        model = bundle.load_model(device="cpu")
        try:
            model_objects = save_model(model, tmp / MODEL)
        except TypeError as err:
            raise BundleError(f"{old}: cannot write its model without pickles ({err})") from err
        for name in bundle.meta["files"]:
            if name.endswith(".json"):
                shutil.copy2(bundle.path / name, tmp / name)
        try:  # tensors only in every format: copied as it is
            bundle.load_evaluator()
        except UnsafeBundleError:
            raise UnsafeBundleError(
                f"{bundle.path / 'evaluator.pt'}: it holds pickled objects, which no version "
                "writes there (the file was altered): it cannot be upgraded; use another copy"
            ) from None
        shutil.copy2(bundle.path / "evaluator.pt", tmp / "evaluator.pt")
        th.save(_tensors_only(bundle.shaping_state()), tmp / "shaping_state.pt")
        th.save(_safe_rng(bundle.rng_state()), tmp / "rng.pt")
        anchor = bundle.anchor_state()
        if anchor is not None:
            th.save(_tensors_only(dict(anchor)), tmp / ANCHOR)
        keep = {k: v for k, v in bundle.meta.items() if k not in ("files", "sha256")}
        meta = {**keep, "format": BUNDLE_FORMAT, "model_objects": model_objects,
                "upgraded_from": bundle.meta.get("format")}  # fmt: skip
        if bundle.meta.get("format") == BUNDLE_FORMAT:
            meta["upgraded_from"] = f"{BUNDLE_FORMAT} with pickles ({', '.join(bundle.unpickled)})"
        folder = _finish(tmp, folder, meta)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    load_bundle(folder)  # the result loads with no unpickling (UnsafeBundleError if not)
    return folder


def _safe_rng(state: dict) -> dict:
    """An :func:`rng_state` of any format as the safe one (uint8 tensor, ints, lists)."""
    name, key, pos, has_gauss, gauss = state["numpy"]
    version, internal, gauss_next = state["python"]
    return {
        "torch": th.as_tensor(state["torch"], dtype=th.uint8).clone(),
        "numpy": [str(name), [int(k) for k in key], int(pos), int(has_gauss), float(gauss)],
        "python": [int(version), [int(v) for v in internal], gauss_next],
    }
