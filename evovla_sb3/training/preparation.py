"""Phase 2 of ``evovla train``: what training needs before BC, made once into a shared cache.

:func:`prepare` returns a :class:`Prepared`: the demonstrations (``config.demos`` expert
episodes at the config's image size, or the user's ``demos_dir``), the stage dictionary
(offline discovery from them), the IoU map from discovered to ground-truth stages (evaluation
only: it serves the HR metric), and the compact evaluator (``config.calibrate_epochs``). Each
is made only when the cache lacks it and reused by the next run with the same key.

Cache layout, under ``cache_root() / task``::

    <key>/                                           the demos (a Minari dataset root)
    <key>.discovery<fp>.dictionary.json              the stage dictionary
    <key>.discovery<fp>.stage_map.json               the HR stage map and its source
    <key>.evaluator-e<epochs>-nm<near misses>[-nohn].pt   the calibrated evaluator
    <key>.evaluator-...pt.partial                    its epochs so far, while it is calibrated
    <key>.lock                                       held while a run prepares this key

The key (:func:`_demo_key`) carries the demos' count, seed and image size and the simulator's
fingerprint (and the scene edits of ``evovla deploy``), the dictionary's the discovery's own
version: changed tasks, experts or discovery never reuse stale files. A user's ``demos_dir`` is
keyed by its path and the digest of its ``checksums.json`` (another collection there is another
key), and ``skip_corrupt`` has keys of its own (the intact episodes only). Concurrent runs sharing
one cache prepare one key at a time (a file lock; each file is written atomically), so the
second run waits, then reuses what the first made (DESIGN section 10).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

from rich.console import Console

from evovla_sb3.errors import EvoVLAError
from evovla_sb3.training.config import TrainConfig
from evovla_sb3.training.warm_start import progress_bar

__all__ = ["Prepared", "cache_root", "prepare"]


def cache_root(cache: str | Path | None = None) -> Path:
    """``cache``, else ``$EVOVLA_CACHE``, else ``~/.cache/evovla``."""
    if cache is not None:
        return Path(cache)
    return Path(os.environ.get("EVOVLA_CACHE") or Path.home() / ".cache" / "evovla")


@dataclass
class Prepared:
    """What the prepare phase gives the rest: demos folder, dictionary, evaluator, HR map."""

    demos_dir: Path
    dictionary: object
    evaluator: object
    stage_map: dict[int, int] | None
    stage_map_source: str


def prepare(
    config: TrainConfig, cache: Path, console: Console, phases: dict, scene_edits: tuple = ()
) -> Prepared:
    """Demos, dictionary, evaluator and HR stage map for ``config``, from the cache or made
    (demos and near misses rendered with ``scene_edits``); adds each part's wall time to
    ``phases`` (``prepare_demos``, ``prepare_dictionary``, ``prepare_evaluator``)."""
    from evovla_sb3.fileio import file_lock

    folder = cache / config.task
    key = _demo_key(config, scene_edits)
    with file_lock(folder / f"{key}.lock"):
        t0 = time.perf_counter()
        demos_dir, manifest = _demos(config, folder, key, console, scene_edits)
        t1 = time.perf_counter()
        dictionary, stage_map, source = _dictionary(config, folder, key, demos_dir)
        t2 = time.perf_counter()
        evaluator = _evaluator(
            config, folder, key, dictionary, demos_dir, manifest.image_size, console, scene_edits
        )
        t3 = time.perf_counter()
    phases["prepare_demos"] += t1 - t0
    phases["prepare_dictionary"] += t2 - t1
    phases["prepare_evaluator"] += t3 - t2
    return Prepared(demos_dir, dictionary, evaluator, stage_map, source)


def _demo_key(config: TrainConfig, scene_edits: tuple = ()) -> str:
    if config.demos_dir is not None:
        from evovla_sb3.data.checksums import CHECKSUMS

        folder = Path(config.demos_dir)
        key = f"custom-{hashlib.sha1(str(folder.resolve()).encode()).hexdigest()[:10]}"
        sums = folder / CHECKSUMS  # the folder's content: another collection there is another key
        if sums.is_file():
            key += f"-sums{hashlib.sha1(sums.read_bytes()).hexdigest()[:8]}"
        return key + ("-skipcorrupt" if config.skip_corrupt else "")
    from evovla_sb3.data.demos import envs_fingerprint

    # the simulator's fingerprint is part of the key: changed tasks or experts never reuse
    # stale demos, dictionaries or evaluators
    key = f"demos-n{config.demos}-s{config.seed}-px{config.image_size}-env{envs_fingerprint()}"
    if scene_edits:
        scene = "; ".join(repr(edit) for edit in scene_edits)
        key += f"-scene{hashlib.sha1(scene.encode()).hexdigest()[:8]}"
    return key


def _demos(config: TrainConfig, folder: Path, key: str, console: Console, scene_edits) -> tuple:
    """``(folder, manifest)`` of the demos: the user's ``demos_dir``, else the cached ones
    (collected if absent)."""
    from evovla_sb3.data.collect import collect_demos
    from evovla_sb3.data.demos import read_manifest

    if config.demos_dir is not None:
        demos_dir = Path(config.demos_dir)
    else:
        demos_dir = folder / key
        collect_demos(
            config.task,
            config.demos,
            demos_dir,
            seed=config.seed,
            image_size=config.image_size,
            console=console,
            scene_edits=scene_edits,
        )
    return demos_dir, read_manifest(demos_dir)  # DemosError: missing or unfinished


def _dictionary(config: TrainConfig, folder: Path, key: str, demos_dir: Path) -> tuple:
    """``(dictionary, stage_map, source)``: the discovered stage dictionary and the HR map
    (``{int: int}``, or None: the identity, when the demos carry no ground truth)."""
    from evovla_sb3.fileio import atomic_write_text
    from evovla_sb3.stages.dictionary import load_dictionary
    from evovla_sb3.stages.offline import discovery_fingerprint
    from evovla_sb3.stages.pipeline import discover_folder, recall_folder

    # the discovery's own version too: changed event detection or wording rediscovers
    dict_key = f"{key}.discovery{discovery_fingerprint()}"
    dict_file = folder / f"{dict_key}.dictionary.json"
    if dict_file.is_file():
        dictionary = load_dictionary(dict_file)
    else:
        dictionary = discover_folder(config.task, demos_dir, skip_corrupt=config.skip_corrupt)
        dictionary.save(dict_file)
    map_file = folder / f"{dict_key}.stage_map.json"
    if map_file.is_file():
        saved = json.loads(map_file.read_text())
        stage_map, source = saved["stage_map"], saved["source"]
    else:
        try:  # evaluation only: the IoU map serves the HR metric, never training
            result = recall_folder(config.task, dictionary, demos_dir, config.skip_corrupt)
            stage_map, source = {str(k): v for k, v in result.stage_map.items()}, "iou"
        except EvoVLAError:
            stage_map, source = None, "identity (no ground truth in the demos folder)"
        atomic_write_text(map_file, json.dumps({"stage_map": stage_map, "source": source}) + "\n")
    if stage_map is not None:  # JSON keys are strings
        stage_map = {int(k): int(v) for k, v in stage_map.items()}
    return dictionary, stage_map, source


def _evaluator(
    config: TrainConfig,
    folder: Path,
    key: str,
    dictionary,
    demos_dir: Path,
    image_size: int,
    console: Console,
    scene_edits,
):
    """The compact evaluator calibrated for ``dictionary`` on the demos (rendered at
    ``image_size``); recalibrated when the cached one was calibrated for another dictionary."""
    from evovla_sb3.data.demos import load_demos
    from evovla_sb3.rewards.calibration import CalibrationConfig, calibrate
    from evovla_sb3.rewards.calibration_state import partial_path
    from evovla_sb3.rewards.compact import CompactEvaluator, dictionary_fingerprint

    hard = "no_hard_negatives" not in config.ablations
    ev_file = folder / (
        f"{key}.evaluator-e{config.calibrate_epochs}-nm{config.near_miss_episodes}"
        f"{'' if hard else '-nohn'}.pt"
    )
    if ev_file.is_file():
        evaluator = CompactEvaluator.load(ev_file)
        if evaluator.fingerprint == dictionary_fingerprint(dictionary):
            return evaluator
    cal = CalibrationConfig(
        epochs=config.calibrate_epochs,
        seed=config.seed,
        hard_negatives=hard,
        near_miss_episodes=config.near_miss_episodes,
    )
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=UserWarning, module=r"minari(\.|$)")
        episodes = load_demos(demos_dir, config.skip_corrupt)
    partial = partial_path(ev_file)  # epochs committed so far
    with progress_bar(console) as progress:
        evaluator, _ = calibrate(
            config.task, episodes, dictionary, cal, image_size, progress, scene_edits, partial
        )
    evaluator.save(ev_file)
    partial.unlink(missing_ok=True)
    return evaluator
