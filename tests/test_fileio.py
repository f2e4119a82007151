"""Atomic writes and inter-process locks (evovla_sb3.fileio), and two trials sharing one cache."""

from __future__ import annotations

import json
import multiprocessing
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import TINY_TRAIN

from evovla_sb3.fileio import atomic_write, atomic_write_text, file_lock


def test_a_failed_write_leaves_the_old_file_and_no_temporary_one(tmp_path):
    path = atomic_write_text(tmp_path / "a.json", "old")

    def broken(tmp: Path) -> None:
        tmp.write_text("half")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(path, broken)
    assert path.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]


def test_a_write_removes_the_temporaries_of_killed_writers_and_keeps_live_ones(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # its PID names no process now (reused only after the PID space wraps)
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        killed = tmp_path / f".report.json.{dead.pid}-0badc0de.tmp"
        running = tmp_path / f".report.json.{live.pid}-0badc0de.tmp"
        other = tmp_path / f".stats.json.{dead.pid}-0badc0de.tmp"  # another file's: not ours
        for stale in (killed, running, other):
            stale.write_text("half")
        atomic_write_text(tmp_path / "report.json", "{}")
        left = sorted(p.name for p in tmp_path.iterdir())
        assert left == sorted(["report.json", running.name, other.name])
    finally:
        live.kill()
        live.wait()


def _add_under_lock(lock: str, counter: str, times: int) -> None:
    for _ in range(times):
        with file_lock(lock):
            value = int(Path(counter).read_text())
            time.sleep(0.002)  # a read-modify-write that interleaves without the lock
            Path(counter).write_text(str(value + 1))


def test_the_lock_serializes_processes(tmp_path):
    counter = tmp_path / "n"
    counter.write_text("0")
    ctx = multiprocessing.get_context("spawn")
    procs = [
        ctx.Process(target=_add_under_lock, args=(str(tmp_path / "n.lock"), str(counter), 25))
        for _ in range(3)
    ]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    assert counter.read_text() == "75"  # no update lost


def test_two_trials_sharing_an_empty_cache_both_finish_and_agree(tmp_path):
    """Started together on one empty cache: one prepares, the other waits and reuses it."""
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps({**TINY_TRAIN, "total_steps": 0}))
    cache = tmp_path / "cache"
    env = {**os.environ, "MUJOCO_GL": "egl"}
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "evovla_sb3.cli", "train", "--config", str(config)]
            + ["--out", str(tmp_path / f"run{i}"), "--cache", str(cache), "--json"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        for i in range(2)
    ]
    outputs = [p.communicate(timeout=600) for p in procs]
    for p, (_, err) in zip(procs, outputs, strict=True):
        assert p.returncode == 0, err[-2000:]
    reports = [json.loads((tmp_path / f"run{i}" / "report.json").read_text()) for i in range(2)]
    # the cache holds one complete demos folder, one dictionary, stage map and evaluator
    folder = cache / "stack"
    demos = [p for p in folder.iterdir() if p.is_dir()]
    assert len(demos) == 1 and json.loads((demos[0] / "manifest.json").read_text())["complete"]
    assert not any((demos[0] / sub).exists() for sub in (".staging", ".episodes", ".build"))
    for pattern in ("*.dictionary.json", "*.stage_map.json", "*.evaluator-*.pt"):
        assert len(list(folder.glob(pattern))) == 1, pattern
    assert not list(folder.rglob("*.tmp*"))
    # one of them made the inputs, the other reused them: the same BC start and figures
    made = [r["wall_time_s"]["prepare_evaluator"] for r in reports]
    assert max(made) > 1.0 and reports[0]["bc_only"] == reports[1]["bc_only"]
