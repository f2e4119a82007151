"""Study specs: a TOML (or JSON) file naming tasks, seeds and methods, expanded into trials.

A spec names the grid; every trial is one ``evovla train`` run of a resolved
:class:`~evovla_sb3.training.config.TrainConfig`: the defaults, then ``base``, then the
method's table, then the trial's ``task`` and ``seed``. Example ``study.toml``::

    name = "sample_efficiency"
    tasks = ["stack"]
    seeds = [0, 1, 2, 3, 4]
    reference = "bc_ppo"          # optional: the method paired differences are taken against

    [base]                         # any TrainConfig field, nested ppo included
    total_steps = 200000
    [base.ppo]
    learning_rate = 3e-4

    [methods.ppo]
    baseline = "ppo"
    seeds = [0, 1, 2]              # optional per-method seeds (replaces the study's)
    [methods.bc_ppo]
    baseline = "bc_ppo"
    [methods.evovla]
    baseline = "evovla"
    [methods.evovla_no_hn]
    baseline = "evovla"
    ablations = ["no_hard_negatives"]

:func:`expand` validates every trial's resolved config through
:func:`~evovla_sb3.training.config.config_from_dict` before anything runs, so a bad key or value
names the study file, the method and the key.
"""

from __future__ import annotations

import copy
import hashlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from evovla_sb3.errors import EvoVLAError

__all__ = ["StudyError", "StudySpec", "Trial", "config_hash", "expand", "load_spec"]

# names become folder names: keep them portable and free of path separators
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
_TOP_KEYS = {"name", "description", "tasks", "seeds", "methods", "base", "reference"}
# grid axes: set by the study for every trial, so a table may not set them
_AXES = ("task", "seed")


class StudyError(EvoVLAError, ValueError):
    """A study spec, study folder or pinned commit that cannot be used (CLI exit 2)."""


@dataclass
class StudySpec:
    """A validated study spec (:func:`load_spec`)."""

    name: str
    tasks: list[str]
    seeds: list[int]
    methods: dict[str, dict[str, Any]]  # method -> TrainConfig overrides (no "seeds")
    method_seeds: dict[str, list[int]]  # method -> its seeds (the study's unless overridden)
    base: dict[str, Any] = field(default_factory=dict)
    reference: str | None = None
    source: str = "study"
    raw: dict[str, Any] = field(default_factory=dict)  # the file's table, for the records


@dataclass
class Trial:
    """One ``evovla train`` run of the grid; ``overrides`` are the config before defaults."""

    task: str
    method: str
    seed: int
    overrides: dict[str, Any]
    source: str  # names the study file and table in error messages
    config: dict[str, Any] | None = None  # dataclasses.asdict of the resolved TrainConfig

    @property
    def trial_id(self) -> str:
        """``<task>/<method>/seed<k>``: also the trial's folder under ``trials/``."""
        return f"{self.task}/{self.method}/seed{self.seed}"


def config_hash(config: dict[str, Any]) -> str:
    """SHA-256 of ``json.dumps(config, sort_keys=True)`` (``config``: asdict of a TrainConfig)."""
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()


def _where(source: str, key: str) -> str:
    return f"{source}: {key}"


def _check_name(value: Any, key: str, source: str) -> str:
    if not isinstance(value, str) or not _NAME.match(value):
        raise StudyError(
            f"{_where(source, key)} = {value!r} must be a name of letters, digits, '_', '.' or "
            "'-' (it names folders)"
        )
    return value


def _check_seeds(value: Any, key: str, source: str) -> list[int]:
    ok = isinstance(value, list) and value
    ok = ok and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in value)
    if not ok:
        raise StudyError(f"{_where(source, key)} = {value!r} must be a non-empty list of ints >= 0")
    if len(set(value)) != len(value):
        raise StudyError(f"{_where(source, key)} = {value!r} repeats a seed")
    return list(value)


def _check_overrides(value: Any, key: str, source: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise StudyError(f"{_where(source, key)} must be a table of TrainConfig settings")
    for axis in _AXES:
        if axis in value:
            raise StudyError(
                f"{_where(source, f'{key}.{axis}')}: the study sets {axis!r} for every trial "
                f"(the top-level {axis}s list); remove it from [{key}]"
            )
    return copy.deepcopy(value)


def spec_from_dict(data: dict[str, Any], source: str = "study") -> StudySpec:
    """Validate the study table ``data`` (as read from ``source``) into a :class:`StudySpec`.

    Checks the study's own keys only; :func:`expand` validates the trials' TrainConfigs.
    """
    from evovla_sb3.envs import TASKS

    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        raise StudyError(f"{source}: unknown key(s) {unknown}; valid keys: {sorted(_TOP_KEYS)}")
    for key in ("name", "tasks", "seeds", "methods"):
        if key not in data:
            raise StudyError(f"{source}: missing {key!r} (see docs/results.md for a study file)")
    name = _check_name(data["name"], "name", source)
    tasks = data["tasks"]
    if not isinstance(tasks, list) or not tasks or any(t not in TASKS for t in tasks):
        raise StudyError(
            f"{_where(source, 'tasks')} = {tasks!r} must be a non-empty list of tasks from "
            f"{', '.join(TASKS)}"
        )
    if len(set(tasks)) != len(tasks):
        raise StudyError(f"{_where(source, 'tasks')} = {tasks!r} repeats a task")
    seeds = _check_seeds(data["seeds"], "seeds", source)
    base = _check_overrides(data.get("base", {}), "base", source)
    methods_in = data["methods"]
    if not isinstance(methods_in, dict) or not methods_in:
        raise StudyError(
            f"{_where(source, 'methods')} must hold at least one [methods.NAME] table of "
            "TrainConfig overrides"
        )
    methods, method_seeds = {}, {}
    for method, table in methods_in.items():
        _check_name(method, f"methods.{method}", source)
        table = _check_overrides(table, f"methods.{method}", source)
        own = table.pop("seeds", None)
        method_seeds[method] = (
            seeds if own is None else _check_seeds(own, f"methods.{method}.seeds", source)
        )
        methods[method] = table
    reference = data.get("reference")
    if reference is not None and (not isinstance(reference, str) or reference not in methods):
        raise StudyError(
            f"{_where(source, 'reference')} = {reference!r} is not a method; choose one of "
            f"{', '.join(methods)}"
        )
    return StudySpec(name, list(tasks), seeds, methods, method_seeds, base, reference, source, data)


def load_spec(path: str | Path) -> StudySpec:
    """Read and validate a study spec (``.toml`` or ``.json``); :class:`StudyError` if bad."""
    from evovla_sb3.loading import read_mapping

    return spec_from_dict(read_mapping(path, StudyError, "study file"), str(path))


def merge(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    """``base`` updated by ``top``; the nested ``ppo`` table is merged key by key, so a method's
    ``[methods.m.ppo]`` changes only the settings it names."""
    out = copy.deepcopy(base)
    for key, value in top.items():
        if key == "ppo" and isinstance(value, dict) and isinstance(out.get("ppo"), dict):
            out["ppo"] = {**out["ppo"], **copy.deepcopy(value)}
        else:
            out[key] = copy.deepcopy(value)
    return out


def expand(spec: StudySpec, validate: bool = True) -> list[Trial]:
    """The trials of ``spec``: per task, seed by seed, every method that runs that seed.

    Seed-major, so that a study cut short (a session's end, a kill) holds complete pairs of
    methods on the first seeds rather than every seed of the first method.

    With ``validate`` every trial's config goes through ``config_from_dict`` (of the code
    running this), filling ``Trial.config``; a bad key raises :class:`StudyError` naming the
    study file and the method's table.
    """
    from evovla_sb3.training.config import ConfigError, config_from_dict

    trials = []
    seeds: list[int] = []
    for method in spec.methods:
        seeds += [s for s in spec.method_seeds[method] if s not in seeds]
    for task in spec.tasks:
        for seed in seeds:
            for method, table in spec.methods.items():
                if seed not in spec.method_seeds[method]:
                    continue
                overrides = merge(spec.base, table)
                trial = Trial(
                    task,
                    method,
                    seed,
                    {**overrides, "task": task, "seed": seed},
                    f"{spec.source} [methods.{method}] + [base] (task {task}, seed {seed})",
                )
                if validate:
                    try:
                        cfg = config_from_dict(trial.overrides, trial.source)
                    except ConfigError as err:
                        raise StudyError(str(err)) from err
                    trial.config = cfg.to_dict()
                trials.append(trial)
    return trials
