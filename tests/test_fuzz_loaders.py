"""Fuzz every loader of a file users hand us: a typed error or a valid result, nothing else.

Each loader gets mutated versions of one valid file (tests/fuzzing.py: bit flips, truncation
at every 10% of the length, every key deleted, written twice and given values of other types).
Every outcome is counted; an exception that is not an :class:`EvoVLAError` fails the test and
is listed with the mutation that caused it. Run with ``-s`` to see the counts per loader. The
HDF5 files of demonstration folders are fuzzed in a subprocess (tests/test_demos_checksums.py).
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest
import torch as th
from conftest import save_tiny_bundle
from fuzzing import HEADER, Counts, mutations

from evovla_sb3.data.demos import Manifest, read_manifest
from evovla_sb3.data.stats import NORMALIZATION_DIR, load_stats
from evovla_sb3.deploy.safety import SafetyLimits
from evovla_sb3.deploy.tags import CameraModel, TagConfig, TagSpec
from evovla_sb3.errors import EvoVLAError
from evovla_sb3.rewards.compact import SHIPPED_DIR, CompactEvaluator
from evovla_sb3.stages.dictionary import load_dictionary
from evovla_sb3.study.grid import expand, load_spec
from evovla_sb3.training.bundle import load_bundle
from evovla_sb3.training.config import load_config

ROOT = Path(__file__).parents[1]
SHIPPED_DICTIONARY = ROOT / "evovla_sb3" / "stages" / "dictionaries" / "stack.json"

TRAIN_TOML = """\
task = "jujube_cup"
total_steps = 4096
n_envs = 2
image_size = 64
demos = 10
policy_velocities = true

[ppo]
learning_rate = 0.0003
n_steps = 256
batch_size = 64

[sar]
alpha = 0.5
"""
SAFETY_TOML = """\
workspace_low = [0.1, -0.3, 0.0]
workspace_high = [0.5, 0.3, 0.4]
workspace_margin = 0.02
max_step_translation = 0.01
max_step_rotation = 0.05
max_joint_velocity = 2.0
max_gripper_force = 20.0
max_observation_age = 0.4
max_lost_tag_steps = 30
"""
#: ``WRONG_VALUES`` times key paths: the large files are sampled to this many paths
MAX_PATHS = 25


def _fuzz(name: str, original: Path, load: Callable[[Path], object], tmp: Path, **kw) -> Counts:
    """Feed ``load`` every mutation of ``original`` (written to ``tmp``) and count outcomes."""
    blob = original.read_bytes()
    parsed = _parsed(original)
    counts = Counts()
    for i, (mutation, data, structural) in enumerate(mutations(blob, parsed, seed=len(name), **kw)):
        suffix = ".json" if structural else original.suffix
        path = tmp / f"{i:04d}{suffix}"
        path.write_bytes(data)
        counts.inputs += 1
        try:
            load(path)
        except EvoVLAError:
            counts.typed_errors += 1
        except Exception as err:  # noqa: BLE001 -- what the test is here to find
            counts.other.append(f"{mutation}: {type(err).__name__}: {str(err)[:200]}")
        else:
            counts.valid += 1
    print(counts.row(name))
    return counts


def _parsed(path: Path):
    if path.suffix == ".json":
        return json.loads(path.read_text())
    if path.suffix == ".toml":
        import tomllib

        return tomllib.loads(path.read_text())
    return None


def _check(counts: Counts) -> None:
    assert counts.typed_errors > 0  # the mutations did break the file
    assert counts.other == [], "\n".join(counts.other)


# ------------------------------------------------------------------------------ settings files
def open_study(path: Path):
    """What `evovla compare` reads before any trial: the spec and every trial's config."""
    return expand(load_spec(path))


def _write(tmp: Path, name: str, text: str) -> Path:
    path = tmp / name
    path.write_text(text)
    return path


def test_fuzz_settings_loaders(tmp_path):
    """Dictionaries, training configs, study files, safety limits, tag configs and stats files."""
    tags = TagConfig(
        CameraModel.from_fovy(640, 480, 45, (0.5, 0.0, 0.6), (0.0, 1.0, 0.0, 0.0)),
        (TagSpec(0, "cube_a", 0.025), TagSpec(1, "cube_b", 0.025, (0.0, 0.0, 0.01))),
    ).save(tmp_path / "tags.json")
    cases = {
        "stage dictionary": (SHIPPED_DICTIONARY, load_dictionary),
        "train config": (_write(tmp_path, "train.toml", TRAIN_TOML), load_config),
        "study file": (ROOT / "configs" / "studies" / "core_stack.toml", open_study),
        "safety limits": (_write(tmp_path, "safety.toml", SAFETY_TOML), SafetyLimits.load),
        "tag config": (tags, TagConfig.load),
        "stats file": (NORMALIZATION_DIR / "stack.json", load_stats),
        "evaluator checkpoint": (SHIPPED_DIR / "stack.pt", CompactEvaluator.load),
    }
    print("\n" + HEADER)
    results = {}
    for name, (original, load) in cases.items():
        work = tmp_path / name.replace(" ", "_")
        work.mkdir()
        load(original)  # the original is valid
        results[name] = _fuzz(name, original, load, work, max_paths=MAX_PATHS)
    for counts in results.values():
        _check(counts)


def test_fuzz_demo_folder_manifest(tmp_path):
    """A demonstration folder's manifest.json (its HDF5 file: tests/test_demos_checksums.py)."""
    manifest = Manifest("stack", 10, 0, "fixed", 64, "evovla/stack/expert-v0", "abc", "", "task")
    original = tmp_path / "manifest.json"
    original.write_text(json.dumps({**manifest.__dict__, "complete": True}))
    folder = tmp_path / "demos"
    folder.mkdir()

    def load(path: Path):
        shutil.copy(path, folder / "manifest.json")
        return read_manifest(folder)

    load(original)
    print("\n" + HEADER)
    _check(_fuzz("demo manifest", original, load, tmp_path))


# ------------------------------------------------------------------------------ bundles
@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    threads = th.get_num_threads()
    th.set_num_threads(1)
    _, _, venv, folder = save_tiny_bundle(tmp_path_factory.mktemp("fuzz") / "step_00000032")
    venv.close()
    yield folder
    th.set_num_threads(threads)


#: what reads each bundle file after load_bundle (which reads the JSON files and checks the
#: rest): `evovla eval` and `evovla deploy` call all of them
ACCESSORS = {
    "model.zip": lambda b: b.load_model(device="cpu"),
    "evaluator.pt": lambda b: b.load_evaluator(),
    "dictionary.json": lambda b: b.load_dictionary(),
    "shaping_state.pt": lambda b: b.shaping_state(),
    "rng.pt": lambda b: b.rng_state(),
    "anchor_policy.pt": lambda b: b.anchor_state(),
}


def open_bundle(folder: Path, member: str = "bundle.json"):
    """load_bundle, then what reads ``member`` (every accessor for bundle.json)."""
    b = load_bundle(folder)
    for name, read in ACCESSORS.items():
        if member in (name, "bundle.json"):
            read(b)
    return b


def _rewrite_manifest(folder: Path, name: str) -> None:
    meta_file = folder / "bundle.json"
    meta = json.loads(meta_file.read_text())
    meta["sha256"][name] = hashlib.sha256((folder / name).read_bytes()).hexdigest()
    meta_file.write_text(json.dumps(meta))


def _fuzz_member(bundle: Path, tmp: Path, name: str, manifest: bool, **kw) -> Counts:
    """Mutations of the bundle file ``name``; ``manifest``: its SHA-256 rewritten to match, as a
    sender who edits the bundle would (else the manifest check alone refuses them)."""
    copy = tmp / "bundle"
    shutil.copytree(bundle, copy)
    pristine = (bundle / name).read_bytes()
    meta = (bundle / "bundle.json").read_bytes()

    def load(path: Path):
        if name != "bundle.json":
            (copy / "bundle.json").write_bytes(meta)
        (copy / name).write_bytes(path.read_bytes())
        if manifest and name != "bundle.json":
            _rewrite_manifest(copy, name)
        try:
            return open_bundle(copy, name)
        finally:
            (copy / name).write_bytes(pristine)

    label = f"{name}{' (new sha)' if manifest else ''}"
    return _fuzz(label, bundle / name, load, tmp, **kw)


#: mutations per bundle file: the fast suite samples (each open loads a model, ~0.1-0.3 s), the
#: slow one goes wide; truncation at every 10% and "not a table" are in both
BUDGETS = {
    "fast": {"bundle.json": {"flips": 10, "max_paths": 4}, "member": {"flips": 3, "max_paths": 2}},
    "full": {
        "bundle.json": {"flips": 30, "max_paths": 60},
        "member": {"flips": 10, "max_paths": 25},
    },
}
budgets = pytest.mark.parametrize("budget", ["fast", pytest.param("full", marks=pytest.mark.slow)])


@budgets
def test_fuzz_bundle_json(bundle, tmp_path, budget):
    """bundle.json itself: format, file list, SHA-256 manifest, policy spec, model objects."""
    open_bundle(bundle)
    print("\n" + HEADER)
    kw = BUDGETS[budget]["bundle.json"]
    _check(_fuzz_member(bundle, tmp_path, "bundle.json", manifest=False, **kw))


@budgets
@pytest.mark.parametrize("manifest", [False, True], ids=["sha kept", "sha rewritten"])
def test_fuzz_bundle_members(bundle, tmp_path, manifest, budget):
    """Every other file of a bundle; with the manifest kept, each mutation is refused by its
    SHA-256; with it rewritten, by the loader of the file."""
    print("\n" + HEADER)
    results = []
    for name in sorted(p.name for p in bundle.iterdir() if p.name != "bundle.json"):
        work = tmp_path / name
        work.mkdir()
        kw = BUDGETS[budget]["member"] if manifest else {"flips": 5, "max_paths": 0}
        results.append(_fuzz_member(bundle, work, name, manifest, **kw))
    for counts in results:
        _check(counts)
        if not manifest:
            assert counts.valid == 0  # the SHA-256 catches every change


# ------------------------------------------------------------------------------ the CLI
def _broken(original: Path) -> dict[str, bytes]:
    """Three certainly broken JSON versions of ``original`` (its content as JSON)."""
    parsed = _parsed(original)
    text = json.dumps(parsed).encode()
    first = next(iter(parsed))
    duplicated = json.dumps(parsed)[1:]
    return {
        "not UTF-8": b"\xff\xfe" + text,
        "truncated": text[: len(text) // 2],
        "duplicate key": f'{{"{first}": {json.dumps(parsed[first])}, {duplicated}'.encode(),
    }


def test_broken_files_exit_2_with_one_line_and_no_traceback(bundle, tmp_path):
    """Every command that reads a user file: exit 2 and one message naming the file."""
    from typer.testing import CliRunner

    from evovla_sb3.cli import app

    runner = CliRunner()
    demos = tmp_path / "demos"
    demos.mkdir()
    manifest = Manifest("stack", 2, 0, "fixed", 32, "evovla/stack/expert-v0", "", "", "task", True)
    manifest.write(demos)
    train = _write(tmp_path, "train.toml", TRAIN_TOML)
    safety = _write(tmp_path, "safety.toml", SAFETY_TOML)
    cases = {
        "stages check": (SHIPPED_DICTIONARY, lambda f: ["stages", "check", f]),
        "train --config": (train, lambda f: ["train", "--config", f, "--print-config"]),
        "deploy --safety": (
            safety,
            lambda f: ["deploy", "--checkpoint", str(bundle), "--task", "stack", "--safety", f],
        ),
        "demos stats": (
            demos / "manifest.json",
            lambda f: ["demos", "stats", "--demos", str(demos)],
        ),
        "eval --policy": (
            bundle / "bundle.json",
            lambda f: ["eval", "--policy", str(bundle), "--task", "stack", "--episodes", "1"],
        ),
    }
    for command, (original, args) in cases.items():
        in_place = original.parent in (demos, bundle)  # a folder's own file, edited in place
        pristine = original.read_bytes()
        for mutation, blob in _broken(original).items():
            path = original if in_place else tmp_path / f"{original.stem}.json"
            path.write_bytes(blob)
            try:
                result = runner.invoke(app, args(str(path)))
            finally:
                if in_place:
                    original.write_bytes(pristine)
            where = f"{command} with a file {mutation}"
            assert result.exit_code == 2, f"{where}: {result.output}"
            assert "Traceback" not in result.output, where
            assert str(path) in result.output.replace("\n", ""), f"{where}: {result.output}"
