"""Checkpoint bundles: everything that rebuilds a training run's policy and observations.

DESIGN section 10. A bundle is a folder, written atomically (a temporary sibling folder, then
one rename), so a run killed at any moment leaves only complete bundles behind::

    step_00004096/
      bundle.json          format, task, baseline, step, policy spec, file list (written last)
      model.zip            the SB3 model: policy weights, optimizer state, num_timesteps
      train_config.json    the TrainConfig of the run
      shaping_config.json  ShapingConfig.to_dict() (null for the baselines without shaping)
      dictionary.json      the stage dictionary the evaluator scores against
      evaluator.pt         the compact evaluator checkpoint
      normalization.json   the task-aligned action / proprio stats
      shaping_state.pt     tracker, POE (models, optimizer, replay, RNG) and LHM state_dict()s
      rng.pt               torch / numpy / python RNG states
      history.json         the training history so far (periodic evals, reward terms, phases)

:func:`load_bundle` validates the format and reads the small files; the model and evaluator
are loaded on demand. :func:`check_compatible` refuses a bundle of another task, baseline or
policy shape, naming the mismatch (``--resume`` and ``evovla eval`` exit 2 on it).
"""

from __future__ import annotations

import json
import os
import random
import re
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from evovla_sb3.errors import EvoVLAError
from evovla_sb3.training.config import TrainConfig, config_from_dict

__all__ = [
    "BUNDLE_FORMAT",
    "Bundle",
    "BundleError",
    "check_compatible",
    "copy_shaping_weights",
    "latest_bundle",
    "load_bundle",
    "policy_spec",
    "prune_bundles",
    "restore_rng",
    "restore_shaping",
    "save_bundle",
    "shaping_state",
]

BUNDLE_FORMAT = "evovla-bundle-v1"
META = "bundle.json"
ANCHOR = "anchor_policy.pt"  # optional: the clone anchor's weights (tensors only)
STEP_DIR = re.compile(r"^step_(\d+)$")
# per-env buffers of LongHorizonMemory: episode state, reset at every episode start
_LHM_EPISODE_BUFFERS = ("items", "valid", "timestamps", "uses", "t", "gru_state", "prev_x")


class BundleError(EvoVLAError, ValueError):
    """A checkpoint bundle that is missing, incomplete, or does not fit the request."""


def policy_spec(observation_space, action_space) -> dict[str, Any]:
    """The shapes a policy was built for: observation key -> shape/size, action shape."""
    obs = {}
    for key, space in observation_space.spaces.items():
        shape = getattr(space, "n", None)
        obs[key] = [int(shape)] if shape is not None else [int(s) for s in space.shape]
    return {"observation": obs, "action": [int(s) for s in action_space.shape]}


def rng_state() -> dict:
    return {
        "torch": th.get_rng_state(),
        "numpy": np.random.get_state(),  # noqa: NPY002 - SB3 seeds the legacy global one
        "python": random.getstate(),
    }


def restore_rng(state: dict) -> None:
    """Restore :func:`rng_state` output (the global torch / numpy / python generators)."""
    th.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])  # noqa: NPY002
    random.setstate(state["python"])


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
    model.save(tmp / "model.zip")
    (tmp / "train_config.json").write_text(json.dumps(config.to_dict(), indent=1) + "\n")
    shaping_json = None if shaping_config is None else shaping_config.to_dict()
    (tmp / "shaping_config.json").write_text(json.dumps(shaping_json, indent=1) + "\n")
    dictionary.save(tmp / "dictionary.json")
    evaluator.save(tmp / "evaluator.pt")
    (tmp / "normalization.json").write_text(json.dumps(stats, indent=1) + "\n")
    th.save(shaping_state(shaping), tmp / "shaping_state.pt")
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
        "files": sorted(p.name for p in tmp.iterdir()),
        **(extra or {}),
    }
    (tmp / META).write_text(json.dumps(meta, indent=1) + "\n")  # last: marks it complete
    old = folder.with_name(f".old-{folder.name}-{os.getpid()}")
    if folder.exists():
        os.replace(folder, old)
    os.replace(tmp, folder)
    shutil.rmtree(old, ignore_errors=True)
    return folder


@dataclass
class Bundle:
    """A loaded bundle's small parts; :meth:`load_model` / :meth:`load_evaluator` load the rest."""

    path: Path
    meta: dict
    config: TrainConfig
    shaping_config: Any
    stats: dict
    history: dict

    @property
    def task(self) -> str:
        return self.meta["task"]

    @property
    def step(self) -> int:
        return int(self.meta["step"])

    def load_dictionary(self):
        from evovla_sb3.stages.dictionary import load_dictionary

        return load_dictionary(self.path / "dictionary.json")

    def load_evaluator(self, device: str = "cpu"):
        from evovla_sb3.rewards.compact import CompactEvaluator

        return CompactEvaluator.load(self.path / "evaluator.pt", device=device)

    def shaping_state(self) -> dict | None:
        return th.load(self.path / "shaping_state.pt", weights_only=False)

    def rng_state(self) -> dict:
        return th.load(self.path / "rng.pt", weights_only=False)

    def anchor_state(self) -> dict | None:
        """The clone anchor's policy weights (None: the run kept no anchor)."""
        path = self.path / ANCHOR
        return th.load(path, weights_only=True) if path.is_file() else None

    def load_model(self, env=None, device: str = "cpu"):
        """The SB3 model (DualValuePPO or PPO as saved), optionally bound to ``env``."""
        from stable_baselines3 import PPO

        from evovla_sb3.algos import DualValuePPO

        cls = DualValuePPO if self.meta["algorithm"] == "DualValuePPO" else PPO
        return cls.load(self.path / "model.zip", env=env, device=device)


def load_bundle(path: str | Path) -> Bundle:
    """Read a bundle folder; :class:`BundleError` says why it is not one."""
    from evovla_sb3.rewards.shaping import ShapingConfig

    path = Path(path)
    meta_file = path / META
    if not path.is_dir() or not meta_file.is_file():
        raise BundleError(
            f"{path} is not a checkpoint bundle (no {META}); pass a folder written by "
            "`evovla train`, e.g. OUT/final or OUT/checkpoints/step_N"
        )
    try:
        meta = json.loads(meta_file.read_text())
        if meta.get("format") != BUNDLE_FORMAT:
            raise BundleError(
                f"{meta_file}: format {meta.get('format')!r}, expected {BUNDLE_FORMAT!r}"
            )
        missing = [f for f in meta["files"] if not (path / f).is_file()]
        if missing:
            raise BundleError(f"{path} is incomplete: missing {missing}")
        saved = json.loads((path / "train_config.json").read_text())
        # bundles saved before policy_velocities existed read all 28 proprio entries
        if isinstance(saved, dict):
            saved.setdefault("policy_velocities", True)
        config = config_from_dict(saved, str(path / "train_config.json"))
        shaping_json = json.loads((path / "shaping_config.json").read_text())
        shaping_config = None if shaping_json is None else ShapingConfig.from_dict(shaping_json)
        stats = json.loads((path / "normalization.json").read_text())
        history = json.loads((path / "history.json").read_text())
    except (json.JSONDecodeError, KeyError, UnicodeDecodeError) as err:
        raise BundleError(f"{path} is damaged ({err}); use another checkpoint") from err
    return Bundle(path, meta, config, shaping_config, stats, history)


def latest_bundle(checkpoints: str | Path) -> Path | None:
    """The complete bundle with the highest step under ``checkpoints`` (None if none)."""
    folder = Path(checkpoints)
    if not folder.is_dir():
        return None
    best, best_step = None, -1
    for child in folder.iterdir():
        match = STEP_DIR.match(child.name)
        if match and (child / META).is_file() and int(match.group(1)) > best_step:
            best, best_step = child, int(match.group(1))
    return best


def prune_bundles(checkpoints: str | Path, keep: int = 3) -> list[Path]:
    """Delete all but the ``keep`` highest-step complete bundles under ``checkpoints``, and
    the step-0 bundle: the BC clone PPO started from (``init_from`` of later studies)."""
    folder = Path(checkpoints)
    steps = []
    for child in folder.iterdir() if folder.is_dir() else []:
        match = STEP_DIR.match(child.name)
        if match and (child / META).is_file():
            steps.append((int(match.group(1)), child))
    doomed = [path for step, path in sorted(steps)[:-keep] if step > 0] if keep > 0 else []
    for path in doomed:
        shutil.rmtree(path, ignore_errors=True)
    return doomed


def clean_partial(checkpoints: str | Path) -> list[Path]:
    """Remove the temporary folders a killed :func:`save_bundle` left; returns them."""
    folder = Path(checkpoints)
    removed = []
    if folder.is_dir():
        for child in folder.iterdir():
            if child.name.startswith((".tmp-", ".old-")):
                shutil.rmtree(child, ignore_errors=True)
                removed.append(child)
    return removed


# the config fields that change what the policy sees or how it is built
SHAPE_FIELDS = (
    "task",
    "baseline",
    "image_size",
    "backbone",
    "features_dim",
    "ablations",
    "privileged",
    "policy_velocities",
)


#: the fields that fix the policy's architecture (its observation keys and sizes)
POLICY_FIELDS = tuple(k for k in SHAPE_FIELDS if k != "task")


def _shape_view(config: TrainConfig) -> dict:
    # the velocities field compares by its effect (unset resolves per mode)
    return {**config.to_dict(), "policy_velocities": config.reads_velocities}


def shape_diff(bundle: Bundle, config: TrainConfig, fields=SHAPE_FIELDS) -> dict[str, tuple]:
    """``{field: (bundle's value, config's value)}`` for the ``fields`` where they differ."""
    theirs, ours = _shape_view(bundle.config), _shape_view(config)
    return {k: (theirs.get(k), ours.get(k)) for k in fields if theirs.get(k) != ours.get(k)}


def check_compatible(bundle: Bundle, config: TrainConfig, where: str = "--resume") -> None:
    """Raise :class:`BundleError` if ``bundle`` cannot continue / serve ``config``."""
    theirs = bundle.config.to_dict()
    ours = config.to_dict()
    diff = shape_diff(bundle, config)
    if diff:
        detail = ", ".join(f"{k}: bundle {a!r} vs requested {b!r}" for k, (a, b) in diff.items())
        raise BundleError(
            f"{where}: checkpoint {bundle.path} does not fit this run ({detail}); use the "
            "same settings, or another --out folder for a new run"
        )
    if theirs["n_envs"] != ours["n_envs"]:
        raise BundleError(
            f"{where}: checkpoint {bundle.path} was trained with n_envs={theirs['n_envs']}, "
            f"this run asks n_envs={ours['n_envs']}; resume with the same n_envs"
        )
