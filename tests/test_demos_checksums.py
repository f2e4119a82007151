"""Demonstration folders verified on open: checksums written by both collectors, a bit flip
named by its episode, truncation refused (exit 2, no traceback), ``--skip-corrupt``, folders
written before checksums, and the HDF5 file fuzzed in child processes."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import h5py
import numpy as np
import pytest
from rich.console import Console
from typer.testing import CliRunner

from evovla_sb3.cli import app
from evovla_sb3.data.checksums import CHECKSUMS, hdf5_file, read_checksums, verify_folder
from evovla_sb3.data.collect import collect_demos
from evovla_sb3.data.demos import (
    MANIFEST,
    CorruptDemosError,
    DemosError,
    DemosWarning,
    load_demos,
    load_ground_truth,
    read_manifest,
)

TASK, EPISODES, SEED, SIZE = "stack", 3, 3, 32
REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.filterwarnings("ignore::UserWarning:minari.*")
runner = CliRunner()


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    """One tiny collection; each test works on a copy (:func:`_copy`)."""
    out = tmp_path_factory.mktemp("checksums") / "demos"
    collect_demos(TASK, EPISODES, out, seed=SEED, image_size=SIZE, console=Console(quiet=True))
    return out


def _copy(folder: Path, dest: Path) -> Path:
    shutil.copytree(folder, dest)
    return dest


def _h5(root: Path) -> Path:
    return hdf5_file(root, read_manifest(root))


def _flip(path: Path, offset: int, bit: int = 4) -> None:
    with open(path, "r+b") as handle:
        handle.seek(offset)
        byte = handle.read(1)[0]
        handle.seek(offset)
        handle.write(bytes([byte ^ (1 << bit)]))


def _data_offset(root: Path, dataset: str) -> int:
    """Where the stored values of ``dataset`` (e.g. ``episode_1/actions``) start in the file."""
    with h5py.File(_h5(root), "r") as f:
        ds = f[dataset]
        return ds.id.get_offset() if ds.chunks is None else ds.id.get_chunk_info(0).byte_offset


def _flip_episode(root: Path, index: int) -> None:
    _flip(_h5(root), _data_offset(root, f"episode_{index}/actions") + 10)


def _lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.strip()]


# -- written at collection ----------------------------------------------------------------------


def test_collection_writes_checksums_of_every_file_and_episode(folder):
    sums = read_checksums(folder)
    on_disk = sorted(
        p.relative_to(folder).as_posix()
        for p in folder.rglob("*")
        if p.is_file() and p.name != CHECKSUMS
    )
    assert sorted(sums["files"]) == on_disk  # manifest, Minari files, videos, eval_only
    for rel, entry in sums["files"].items():
        data = (folder / rel).read_bytes()
        assert entry == {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}, rel
    assert sums["episodes"]["file"] == "evovla/stack/expert-v0/data/main_data.hdf5"
    assert sorted(sums["episodes"]["sha256"], key=int) == ["0", "1", "2"]
    assert len(set(sums["episodes"]["sha256"].values())) == EPISODES
    assert read_manifest(folder).complete  # the manifest hashed is the final one


def test_env_collector_writes_checksums_and_names_a_corrupted_episode(tmp_path):
    from evovla_sb3.data.env_demos import collect_env_demos, load_env_demos
    from evovla_sb3.integrations.sparse_pusher import SPARSE_PUSHER_ID

    root = tmp_path / "pusher"
    collect_env_demos(SPARSE_PUSHER_ID, 2, root, image_size=16, console=Console(quiet=True))
    sums = read_checksums(root)
    assert sorted(sums["episodes"]["sha256"]) == ["0", "1"]
    assert MANIFEST in sums["files"] and not verify_folder(root).problems
    demos = load_env_demos(root)
    _flip(_h5(root), _data_offset(root, "episode_0/actions") + 3)
    with pytest.raises(CorruptDemosError, match=r"episode 0 of 2") as err:
        load_env_demos(root)
    assert err.value.episodes == (0,)
    with pytest.warns(DemosWarning, match="skipping corrupted episode 0"):
        intact = load_env_demos(root, skip_corrupt=True)
    assert [d.index for d in intact] == [1] and intact[0].seed == demos[1].seed
    np.testing.assert_array_equal(intact[0].frames, demos[1].frames)


# -- verify -------------------------------------------------------------------------------------


def test_verify_clean_folder_exits_0_with_a_line_per_file_and_episode(folder):
    result = runner.invoke(app, ["demos", "verify", str(folder)])
    assert result.exit_code == 0, result.output
    lines = _lines(result.stdout)
    files = len(read_checksums(folder)["files"])
    assert len(lines) == files + EPISODES
    assert all(line.startswith("ok  ") for line in lines)
    assert "ok  episode 2" in result.stdout and "clean" in result.stderr
    as_json = runner.invoke(app, ["demos", "verify", str(folder), "--json"])
    assert as_json.exit_code == 0 and len(_lines(as_json.stdout)) == 1
    data = json.loads(as_json.stdout)
    assert data["clean"] and data["corrupt_episodes"] == [] and not data["episodes_checked"]


def test_bit_flip_in_one_episode_is_named_by_its_index(folder, tmp_path):
    root = _copy(folder, tmp_path / "flipped")
    _flip_episode(root, 1)
    with pytest.raises(CorruptDemosError) as err:
        load_demos(root)
    assert err.value.episodes == (1,) and err.value.path == _h5(root)
    message = str(err.value)
    assert "episode 1 of 3" in message and "--skip-corrupt" in message
    assert "evovla demos collect --task stack" in message and "\n" not in message

    result = runner.invoke(app, ["demos", "verify", str(root), "--json"])
    assert result.exit_code == 1, result.output
    data = json.loads(_lines(result.stdout)[-1])
    assert data["corrupt_episodes"] == [1] and data["episodes_checked"]
    statuses = {e["name"]: e["status"] for e in data["episodes"]}
    assert statuses == {"0": "ok", "1": "corrupt", "2": "ok"}
    changed = [f["name"] for f in data["files"] if f["status"] != "ok"]
    assert changed == ["evovla/stack/expert-v0/data/main_data.hdf5"]
    plain = runner.invoke(app, ["demos", "verify", str(root)])
    assert plain.exit_code == 1 and "CORRUPT  episode 1" in plain.stdout


def test_skip_corrupt_loads_the_intact_episodes_with_a_warning(folder, tmp_path):
    root = _copy(folder, tmp_path / "flipped")
    _flip_episode(root, 1)
    reference = load_demos(folder)
    with pytest.warns(DemosWarning, match=r"skipping corrupted episode 1 of 3"):
        intact = load_demos(root, skip_corrupt=True)
    assert [d.index for d in intact] == [0, 2]
    for demo, ref in zip(intact, (reference[0], reference[2]), strict=True):
        assert demo.seed == ref.seed
        np.testing.assert_array_equal(demo.actions, ref.actions)
        np.testing.assert_array_equal(demo.observations["image"], ref.observations["image"])
    assert [g.index for g in load_ground_truth(root, [0, 2])] == [0, 2]

    stats = runner.invoke(app, ["demos", "stats", "--demos", str(root), "--json"])
    assert stats.exit_code == 2 and "episode 1 of 3" in stats.stderr
    assert "Traceback" not in stats.output
    skipped = runner.invoke(
        app, ["demos", "stats", "--demos", str(root), "--skip-corrupt", "--json"]
    )
    assert skipped.exit_code == 0, skipped.output
    assert json.loads(_lines(skipped.stdout)[-1])["count"] == 2
    assert "warning: " in skipped.stderr and "skipping corrupted episode 1" in skipped.stderr
    out = tmp_path / "stack.json"
    args = ["stages", "discover", "--task", TASK, "--demos", str(root), "--out", str(out)]
    refused = runner.invoke(app, args)
    assert refused.exit_code == 2 and "--skip-corrupt" in refused.output
    discovered = runner.invoke(app, [*args, "--skip-corrupt", "--json"])
    assert discovered.exit_code in (0, 1), discovered.output  # 1: QC problems, not input
    assert json.loads(_lines(discovered.stdout)[-1])["num_stages"] > 0
    assert "skipping corrupted episode 1" in discovered.stderr


def test_an_edited_value_is_named_and_other_files_are_checked(folder, tmp_path):
    root = _copy(folder, tmp_path / "edited")
    with h5py.File(_h5(root), "r+") as f:  # an edit through h5py, not a raw flip
        f["episode_2/observations/proprio"][5, 3] += 1.0
    with pytest.raises(CorruptDemosError, match="episode 2 of 3") as err:
        load_demos(root)
    assert err.value.episodes == (2,)

    meta = _copy(folder, tmp_path / "metadata")
    path = meta / "evovla/stack/expert-v0/data/metadata.json"
    path.write_text(path.read_text().replace('"total_episodes": 3', '"total_episodes": 2'))
    with pytest.raises(CorruptDemosError, match=r"metadata\.json: changed"):
        load_demos(meta, skip_corrupt=True)  # not an episode's data: nothing to skip

    manifest = _copy(folder, tmp_path / "manifest") / MANIFEST
    manifest.write_text(manifest.read_text().replace('"seed": 3', '"seed": 4'))  # still valid
    with pytest.raises(CorruptDemosError, match=r"manifest\.json: changed \(SHA-256 differs\)"):
        load_demos(manifest.parent)

    truth = _copy(folder, tmp_path / "truth")
    (truth / "eval_only" / "episode_0001.npz").write_bytes(b"not an npz")
    assert len(load_demos(truth)) == EPISODES  # training reads no ground truth
    with pytest.raises(CorruptDemosError, match=r"episode_0001\.npz: .*ground truth"):
        load_ground_truth(truth)


def test_a_damaged_checksums_file_is_refused(folder, tmp_path):
    root = _copy(folder, tmp_path / "bad-sums")
    (root / CHECKSUMS).write_text("{not json")
    with pytest.raises(CorruptDemosError, match="not a valid checksums file"):
        load_demos(root)
    result = runner.invoke(app, ["demos", "verify", str(root)])
    assert result.exit_code == 2 and "not a valid checksums file" in result.stderr
    sums = json.loads((folder / CHECKSUMS).read_text())
    sums["files"]["../outside"] = sums["files"]["manifest.json"]
    (root / CHECKSUMS).write_text(json.dumps(sums))
    with pytest.raises(CorruptDemosError, match="bad entry '../outside'"):
        load_demos(root)


# -- training reads demonstrations through its config --------------------------------------------


def test_train_refuses_a_corrupt_demos_dir_before_any_work(folder, tmp_path):
    from conftest import TINY_TRAIN

    from evovla_sb3.training.config import config_from_dict
    from evovla_sb3.training.pipeline import validate_run
    from evovla_sb3.training.preparation import _demo_key

    root = _copy(folder, tmp_path / "flipped")
    _flip_episode(root, 1)
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps({**TINY_TRAIN, "demos_dir": str(root)}))
    cache, out = tmp_path / "cache", tmp_path / "run"
    args = ["train", "--config", str(config), "--out", str(out), "--cache", str(cache)]
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output
    assert "episode 1 of 3" in result.stderr and "--skip-corrupt" in result.stderr
    assert not cache.exists() and not out.exists()
    printed = runner.invoke(app, [*args, "--skip-corrupt", "--print-config"])
    assert printed.exit_code == 0 and json.loads(printed.stdout)["skip_corrupt"] is True

    cfg = config_from_dict({**TINY_TRAIN, "demos_dir": str(root), "skip_corrupt": True})
    with pytest.warns(DemosWarning, match="skipping corrupted episode 1"):
        validate_run(cfg, out, resume=False)
    # the cache of a user's folder: keyed by its checksums, and apart for skip_corrupt
    key = _demo_key(cfg)
    assert "-sums" in key and key.endswith("-skipcorrupt")
    assert _demo_key(cfg.replace(skip_corrupt=False)) == key.removesuffix("-skipcorrupt")


def test_a_child_that_crashes_on_the_file_is_a_finding_not_a_crash(folder, tmp_path, monkeypatch):
    import evovla_sb3.data.checksums as checksums

    root = _copy(folder, tmp_path / "flipped")
    _flip_episode(root, 1)
    crashed = subprocess.CompletedProcess([], -11, "", "")  # as if h5py segfaulted in the child
    monkeypatch.setattr(checksums.subprocess, "run", lambda *a, **k: crashed)
    assert checksums.episode_digests_isolated(_h5(root))["error"] == (
        "the HDF5 reader crashed on it (SIGSEGV)"
    )
    with pytest.raises(CorruptDemosError, match=r"no episode can be used \(the HDF5 reader cr"):
        load_demos(root, skip_corrupt=True)


# -- folders written before checksums -----------------------------------------------------------


def test_old_folder_warns_and_loads_and_verify_write_records_it(folder, tmp_path):
    root = _copy(folder, tmp_path / "old")
    (root / CHECKSUMS).unlink()
    with pytest.warns(DemosWarning, match="written before demonstration folders were checksum"):
        demos = load_demos(root)
    assert len(demos) == EPISODES
    with pytest.warns(DemosWarning, match="verify .* --write"):
        assert len(load_ground_truth(root)) == EPISODES

    unverified = runner.invoke(app, ["demos", "verify", str(root)])
    assert unverified.exit_code == 2 and "--write" in unverified.stderr
    written = runner.invoke(app, ["demos", "verify", str(root), "--write"])
    assert written.exit_code == 0, written.output
    assert read_checksums(root) == read_checksums(folder)  # the same files, the same digests
    assert runner.invoke(app, ["demos", "verify", str(root)]).exit_code == 0
    again = runner.invoke(app, ["demos", "verify", str(root), "--write"])
    assert again.exit_code == 2 and "already carries" in again.stderr


def test_old_truncated_folder_is_a_typed_error(folder, tmp_path):
    root = _copy(folder, tmp_path / "old-truncated")
    (root / CHECKSUMS).unlink()
    h5 = _h5(root)
    os.truncate(h5, h5.stat().st_size // 2)
    result = runner.invoke(app, ["demos", "stats", "--demos", str(root)])
    assert result.exit_code == 2, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit)
    assert "warning: " in result.stderr and "cannot be read" in result.stderr
    written = runner.invoke(app, ["demos", "verify", str(root), "--write"])
    assert written.exit_code == 2 and "cannot be read" in written.stderr
    assert not (root / CHECKSUMS).exists()  # no checksums of a damaged folder
    with pytest.warns(DemosWarning), pytest.raises(DemosError, match="cannot be read"):
        load_demos(root)


# -- the finding: a truncated HDF5 file, through the real CLI -----------------------------------


def _cli(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    return subprocess.run(
        [sys.executable, "-m", "evovla_sb3.cli", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )


def test_truncated_hdf5_exits_2_with_one_line_and_no_traceback(folder, tmp_path):
    root = _copy(folder, tmp_path / "truncated")
    h5 = _h5(root)
    size = h5.stat().st_size
    os.truncate(h5, size // 2)
    commands = [
        ("demos", "stats", "--demos", str(root)),
        ("stages", "discover", "--task", TASK, "--demos", str(root), "--out", str(tmp_path / "d")),
    ]
    for command in commands:
        proc = _cli(*command)
        assert proc.returncode == 2, (command, proc.stderr)
        assert "Traceback" not in proc.stderr and proc.stdout == ""
        lines = _lines(proc.stderr)
        assert len(lines) == 1, lines
        line = lines[0]
        assert str(h5) in line and f"truncated ({size // 2:,} of {size:,} bytes)" in line
        assert "collect it again" in line


# -- fuzz: the HDF5 file mutated, each opened in a child process ---------------------------------

OPEN = """
import sys
from evovla_sb3.data.demos import DemosError, load_demos
try:
    demos = load_demos(sys.argv[1])
except DemosError as err:
    print(f"error: {err}", file=sys.stderr)
    sys.exit(2)
print(len(demos))
"""


def _mutations(size: int) -> list[tuple[str, int]]:
    """Bit flips at several offsets (the superblock, the root group's header, the data, the
    end) and truncations at every 10% of the length."""
    flips = [0, 9, 48, 200, 1000, 4000, size // 4, size // 2, 3 * size // 4, size - 1]
    return [("flip", o) for o in flips] + [("truncate", size * k // 10) for k in range(10)]


def _open_in_child(root: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    return subprocess.run(
        [sys.executable, "-c", OPEN, str(root)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )


def _fuzz(folder: Path, tmp_path: Path, checksums: bool) -> dict[str, int]:
    size = _h5(folder).stat().st_size
    roots = []
    for k, (kind, offset) in enumerate(_mutations(size)):
        root = _copy(folder, tmp_path / f"{kind}-{k}")
        if not checksums:
            (root / CHECKSUMS).unlink()
        if kind == "flip":
            _flip(_h5(root), offset)
        else:
            os.truncate(_h5(root), offset)
        roots.append(root)
    with ThreadPoolExecutor(2) as pool:  # the children are separate processes: 2 cores
        results = list(pool.map(_open_in_child, roots))
    counts = {"inputs": len(roots), "typed": 0, "valid": 0, "other": 0}
    others = []
    for root, proc in zip(roots, results, strict=True):
        clean = "Traceback" not in proc.stderr
        if proc.returncode == 2 and clean and _lines(proc.stderr)[-1].startswith("error: "):
            counts["typed"] += 1
        elif proc.returncode == 0 and clean and _lines(proc.stdout)[-1].isdigit():
            counts["valid"] += 1
            if checksums:  # only data that matches its checksums loads
                assert int(_lines(proc.stdout)[-1]) == EPISODES, root.name
        else:
            counts["other"] += 1
            others.append((root.name, proc.returncode, proc.stderr[-800:]))
    print(f"fuzz ({'with' if checksums else 'without'} checksums): {counts}")
    assert counts["other"] == 0, others
    assert counts["typed"] + counts["valid"] == counts["inputs"]
    return counts


def test_fuzzed_hdf5_gives_a_typed_error_or_a_valid_result(folder, tmp_path):
    counts = _fuzz(folder, tmp_path, checksums=True)
    assert counts["inputs"] == 20 and counts["typed"] >= 10  # every truncation at least


@pytest.mark.slow
def test_fuzzed_hdf5_without_checksums(folder, tmp_path):
    """A folder written before checksums: h5py opens the damaged file in the loading process;
    read errors still become one typed error."""
    _fuzz(folder, tmp_path, checksums=False)
