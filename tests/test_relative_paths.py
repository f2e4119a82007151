"""Relative demonstration folders (issue 12): ``--out demos/stack`` from the current directory.

minari 0.5.3 sizes a dataset by joining its folder with the results of globbing that same
folder; with a relative ``MINARI_DATASETS_PATH`` the folder was repeated
(``demos/stack/.build/evovla/stack/expert-v0/data/demos/stack/.build/...``) and `evovla demos
collect` died with a FileNotFoundError (exit 1) on every relative ``--out``. The data layer now
resolves the folder once, in :func:`~evovla_sb3.data.collect.collect_demos`, and hands Minari
absolute paths only.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from rich.console import Console
from typer.testing import CliRunner

from evovla_sb3.cli import app
from evovla_sb3.data.collect import _minari_root, collect_demos
from evovla_sb3.data.demos import (
    Manifest,
    dataset_id,
    dataset_path,
    load_demos,
    load_ground_truth,
    read_manifest,
)

TASK, SIZE = "stack", 32
pytestmark = pytest.mark.filterwarnings("ignore::UserWarning:minari.*")
runner = CliRunner()


def test_cli_collect_with_relative_out_exits_0_and_loads(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    args = ["demos", "collect", "--task", TASK, "--episodes", "2", "--image-size", str(SIZE)]
    result = runner.invoke(app, [*args, "--out", "demos/stack", "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout.splitlines()[-1])["out"] == "demos/stack"  # as given
    root = tmp_path / "demos" / "stack"
    assert read_manifest(root).complete
    assert sorted(p.name for p in root.iterdir()) == [
        "checksums.json",
        "eval_only",
        "evovla",
        "manifest.json",
        "videos",
    ]  # nothing doubled, no .build/.episodes/.staging left
    for folder in ("demos/stack", root):  # the relative and the absolute name read the same
        demos = load_demos(folder)
        assert [d.seed for d in demos] == [0, 1] and all(len(d) > 0 for d in demos)
        assert demos[0].observations["image"].shape[1:] == (SIZE, SIZE, 3)
        assert len(load_ground_truth(folder)) == 2
    # a rerun of the same relative command finds the folder complete
    again = runner.invoke(app, [*args, "--out", "demos/stack"])
    assert again.exit_code == 0 and "nothing to do" in again.stderr
    # and the other commands take the relative folder as written
    stats = runner.invoke(app, ["demos", "stats", "--demos", "demos/stack"])
    assert stats.exit_code == 0, stats.output
    assert (root / "stats.json").is_file()


def test_relative_and_absolute_out_give_the_same_demos(tmp_path, monkeypatch):
    """Chunked build (one episode per Minari write, the path that also sizes the dataset)."""
    monkeypatch.setattr("evovla_sb3.data.collect.BUILD_CHUNK", 1)
    quiet = Console(stderr=True, quiet=True)
    collect_demos(TASK, 2, tmp_path / "absolute", image_size=SIZE, console=quiet)
    monkeypatch.chdir(tmp_path)
    manifest = collect_demos(TASK, 2, Path("relative"), image_size=SIZE, console=quiet)
    assert manifest.complete
    a, b = load_demos(tmp_path / "absolute"), load_demos("relative")
    for x, y in zip(a, b, strict=True):
        assert x.seed == y.seed
        np.testing.assert_array_equal(x.actions, y.actions)
        for key in x.observations:
            np.testing.assert_array_equal(x.observations[key], y.observations[key], err_msg=key)


def test_minari_sees_absolute_paths_only(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MINARI_DATASETS_PATH", raising=False)
    with _minari_root(Path("demos/x/.build")):
        assert os.environ["MINARI_DATASETS_PATH"] == str(tmp_path / "demos" / "x" / ".build")
    assert "MINARI_DATASETS_PATH" not in os.environ  # restored
    path = dataset_path("demos/x", Manifest(TASK, 1, 0, "fixed", SIZE, dataset_id(TASK, "fixed")))
    assert path.is_absolute() and path == tmp_path / "demos/x/evovla/stack/expert-v0"
