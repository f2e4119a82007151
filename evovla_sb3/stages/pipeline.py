"""Stage dictionaries from demonstration folders: discover, segment, measure recall, ship.

Glue between the data engine's folders (:mod:`evovla_sb3.data.demos`), the discovery backends
(:mod:`~evovla_sb3.stages.offline`, :mod:`~evovla_sb3.stages.gemini`) and the recall metric
(:mod:`~evovla_sb3.stages.recall`). Discovery reads the training view of a folder only; recall is
evaluation and reads its ``eval_only/`` part.
"""

from __future__ import annotations

from pathlib import Path

from evovla_sb3.data.demos import (
    Demo,
    DemosError,
    load_demos,
    load_ground_truth,
    read_manifest,
    video_path,
)
from evovla_sb3.envs import task_class
from evovla_sb3.stages.dictionary import StageDictionary, load_dictionary
from evovla_sb3.stages.offline import discover_offline, segment
from evovla_sb3.stages.recall import RecallResult, stage_recall

BACKENDS = ("offline", "gemini")
SHIPPED_DIR = Path(__file__).resolve().parent / "dictionaries"
DISCOVERY_DEMOS = 10  # the paper discovers each task's stages from ten demonstrations
SHIPPED_SEED = 0


def _checked_demos(task: str, demos_dir: str | Path, skip_corrupt: bool = False) -> list[Demo]:
    manifest = read_manifest(demos_dir)
    if manifest.kind != "task":
        raise DemosError(
            f"{demos_dir} holds demonstrations of the gym env {manifest.task!r}, not of the "
            f"task {task!r}: `stages discover` and `calibrate` take such a folder without "
            "--task; `stages recall` needs ground-truth stages, which an env's folder lacks"
        )
    if manifest.task != task:
        raise DemosError(
            f"{demos_dir} holds demonstrations of {manifest.task!r}, not {task!r}; pass "
            f"--task {manifest.task} or another --demos folder"
        )
    return load_demos(demos_dir, skip_corrupt)


def discover_folder(
    task: str,
    demos_dir: str | Path,
    backend: str = "offline",
    num_videos: int = DISCOVERY_DEMOS,
    client=None,
    skip_corrupt: bool = False,
) -> StageDictionary:
    """Discover a stage dictionary for ``task`` from the demonstrations in ``demos_dir``.

    Args:
        task: CLI task name; must match the folder's manifest.
        demos_dir: a demonstration folder.
        backend: ``offline`` (physical events; deterministic, no network) or ``gemini`` (the
            paper's Gemini 2.5 Pro workflow on the first ``num_videos`` third-person videos).
        num_videos: videos sent to Gemini.
        client: a ``google.genai`` client (tests pass a fake one).
        skip_corrupt: discover from the intact episodes of a folder whose files differ from
            their checksums (a warning names the others) instead of raising
            :class:`~evovla_sb3.data.demos.CorruptDemosError`.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend={backend!r} is not valid; choose one of {', '.join(BACKENDS)}")
    cls = task_class(task)
    if backend == "offline":
        return discover_offline(
            _checked_demos(task, demos_dir, skip_corrupt), task, cls.instruction, cls.object_names
        )
    from evovla_sb3.data.checksums import check_files
    from evovla_sb3.stages.gemini import discover_with_gemini

    manifest = read_manifest(demos_dir)
    videos = [video_path(demos_dir, i) for i in range(min(num_videos, manifest.episodes))]
    check_files(demos_dir, videos)  # what is uploaded is what was collected
    return discover_with_gemini(task, cls.instruction, videos, client=client)


def discover_env_folder(
    demos_dir: str | Path, backend: str = "offline", skip_corrupt: bool = False
) -> StageDictionary:
    """Discover the stage dictionary of a gym env's demonstration folder from its poses.

    Raises :class:`DemosError` for a built-in task's folder (those need ``--task``) or a
    backend other than ``offline`` (Gemini reads the tasks' videos); ``skip_corrupt`` as in
    :func:`discover_folder`.
    """
    from evovla_sb3.data.env_demos import KIND, load_env_demos
    from evovla_sb3.integrations.adapter import adapter_for
    from evovla_sb3.stages.pose_events import discover_env

    manifest = read_manifest(demos_dir)
    if manifest.kind != KIND:
        raise DemosError(
            f"{demos_dir} holds demonstrations of the task {manifest.task!r}: pass "
            f"--task {manifest.task}"
        )
    if backend != "offline":
        raise DemosError(f"--backend {backend}: a gym env's folder is discovered offline only")
    adapter = adapter_for(manifest.task)
    demos = load_env_demos(demos_dir, skip_corrupt=skip_corrupt)
    return discover_env(demos, manifest.task, adapter.instruction, adapter.objects)


def discovered_ends(dictionary: StageDictionary, demos: list[Demo], object_names) -> list:
    """Per demo, the last step of each of the dictionary's stages (None if unsegmentable).

    Dictionaries from the offline backend carry their event labels and segment any
    demonstration; others must carry boundaries for exactly these demonstrations.
    """
    if dictionary.events is not None:
        return [segment(demo, dictionary.events, object_names) for demo in demos]
    keys = [f"episode_{demo.index:04d}" for demo in demos]
    missing = [k for k in keys if k not in dictionary.boundaries]
    if missing:
        raise DemosError(
            f"{dictionary.source or 'the dictionary'} has no event labels and no boundaries for "
            f"{len(missing)} of these demonstrations (e.g. {missing[0]}); rediscover it from "
            "this folder with `evovla stages discover`"
        )
    return [dictionary.boundaries[k] for k in keys]


def recall_folder(
    task: str,
    dictionary: StageDictionary | str | Path,
    demos_dir: str | Path,
    skip_corrupt: bool = False,
) -> RecallResult:
    """Recall and precision of a dictionary's segmentation against a folder's ground truth
    (``skip_corrupt``: of the intact episodes, as in :func:`discover_folder`)."""
    if not isinstance(dictionary, StageDictionary):
        dictionary = load_dictionary(dictionary)
    demos = _checked_demos(task, demos_dir, skip_corrupt)
    # evaluation: the one reader of eval_only/, for the demos that loaded
    truth = load_ground_truth(demos_dir, [demo.index for demo in demos])
    ends = discovered_ends(dictionary, demos, task_class(task).object_names)
    return stage_recall(
        [g.stage_ends() for g in truth], ends, truth[0].stage_names, dictionary.num_stages
    )


def shipped_dictionary_path(task: str) -> Path:
    task_class(task)  # validates the name
    return SHIPPED_DIR / f"{task}.json"


def load_shipped_dictionary(task: str) -> StageDictionary:
    """The discovered dictionary that ships with the package for ``task``."""
    return load_dictionary(shipped_dictionary_path(task))


def regenerate_shipped(
    work_dir: str | Path, tasks=None, episodes: int = DISCOVERY_DEMOS, console=None
) -> dict[str, Path]:
    """Collect ``episodes`` demos per task into ``work_dir``, discover offline, QC, and write the
    package's shipped dictionaries. Raises if a dictionary is not QC-clean."""
    from evovla_sb3.data.collect import collect_demos
    from evovla_sb3.envs import DISCOVERSE_L
    from evovla_sb3.stages.qc import check_dictionary

    written = {}
    for task in tasks or DISCOVERSE_L:
        folder = Path(work_dir) / task
        collect_demos(task, episodes, folder, seed=SHIPPED_SEED, console=console)
        dictionary = discover_folder(task, folder)
        problems = check_dictionary(dictionary)
        if problems:
            raise ValueError(f"{task}: discovered dictionary fails QC: {problems[0]}")
        written[task] = dictionary.save(shipped_dictionary_path(task))
    return written
