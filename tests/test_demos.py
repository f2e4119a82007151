"""`evovla demos collect`: Minari layout, ground truth kept apart, videos, determinism, and the
CLI contract (JSON line on stdout, exit codes). Resuming after a SIGKILL: test_kill_safety.py."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import h5py
import imageio.v2 as imageio
import numpy as np
import pytest
from rich.console import Console
from typer.testing import CliRunner

from evovla_sb3.cli import app
from evovla_sb3.data.collect import collect_demos
from evovla_sb3.data.demos import (
    CAMERAS,
    DemosError,
    Manifest,
    dataset_id,
    load_demos,
    load_ground_truth,
    read_manifest,
    video_path,
)
from evovla_sb3.envs.base import PROPRIO_DIM

TASK, EPISODES, SEED, SIZE = "stack", 3, 3, 32
pytestmark = pytest.mark.filterwarnings("ignore::UserWarning:minari.*")
runner = CliRunner()


def _collect(out: Path, episodes: int = EPISODES, **kwargs) -> Manifest:
    kwargs = {"seed": SEED, "image_size": SIZE, **kwargs}
    return collect_demos(TASK, episodes, out, console=Console(stderr=True, quiet=True), **kwargs)


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """One uninterrupted collection that the tests compare against."""
    out = tmp_path_factory.mktemp("demos") / "reference"
    _collect(out)
    return out


def _assert_same_demos(a: Path, b: Path) -> None:
    da, db = load_demos(a), load_demos(b)
    assert len(da) == len(db)
    for x, y in zip(da, db, strict=True):
        assert (x.index, x.seed) == (y.index, y.seed)
        assert sorted(x.observations) == sorted(y.observations)
        for key in x.observations:
            np.testing.assert_array_equal(x.observations[key], y.observations[key], err_msg=key)
        for field in ("actions", "rewards", "terminations", "truncations"):
            np.testing.assert_array_equal(getattr(x, field), getattr(y, field), err_msg=field)


def _snapshot(root: Path) -> dict[str, tuple[int, int]]:
    return {
        str(p.relative_to(root)): (p.stat().st_mtime_ns, p.stat().st_size)
        for p in sorted(root.rglob("*"))
    }


def test_collect_layout_seeds_and_shapes(reference):
    manifest = read_manifest(reference)
    assert manifest.complete and manifest.episodes == EPISODES
    assert manifest.dataset_id == dataset_id(TASK, "fixed") == "evovla/stack/expert-v0"
    demos = load_demos(reference)
    assert len(demos) == EPISODES
    assert [d.seed for d in demos] == [SEED + i for i in range(EPISODES)]
    assert [d.index for d in demos] == list(range(EPISODES))
    for demo in demos:
        steps = len(demo)
        assert steps > 0
        obs = demo.observations
        assert sorted(obs) == ["image", "proprio", "state", "wrist_image"]
        for key in ("image", "wrist_image"):
            assert obs[key].shape == (steps + 1, SIZE, SIZE, 3) and obs[key].dtype == np.uint8
        assert obs["proprio"].shape == (steps + 1, PROPRIO_DIM)
        assert obs["state"].shape == (steps + 1, 21)  # three cubes: position + quaternion
        assert demo.actions.shape == (steps, 7) and demo.actions.dtype == np.float32
        assert np.all(np.abs(demo.actions) <= 1.0)
        assert demo.rewards.shape == demo.terminations.shape == demo.truncations.shape == (steps,)
        assert demo.terminations[-1] or demo.truncations[-1]
        assert not (demo.terminations[:-1].any() or demo.truncations[:-1].any())
    # no staging leftovers once complete
    assert not any(p.name.startswith(".") for p in reference.iterdir())


def test_ground_truth_only_in_eval_only(reference):
    truths = load_ground_truth(reference)
    demos = load_demos(reference)
    assert len(truths) == EPISODES
    assert len(truths[0].stage_names) == 18
    for truth, demo in zip(truths, demos, strict=True):
        assert truth.stage_gt.shape == (len(demo) + 1,)
        assert truth.stage_gt[0] == -1 and truth.stage_gt[-1] == 17  # the expert succeeds
    names: list[str] = []
    attrs: list[str] = []
    files = list((reference / dataset_id(TASK, "fixed")).rglob("*.hdf5"))
    assert files
    for file in files:
        with h5py.File(file, "r") as f:
            attrs.extend(f.attrs)

            def visit(name, obj):
                names.append(name)
                attrs.extend(obj.attrs)

            f.visititems(visit)
    assert any(n.endswith("observations/proprio") for n in names)
    for word in ("stage_gt", "stage_complete", "stage"):
        assert not [n for n in names + attrs if word in n], word
    for meta in (reference / dataset_id(TASK, "fixed")).rglob("*.json"):
        assert "stage_gt" not in meta.read_text() and "stage_complete" not in meta.read_text()


def test_videos_per_episode_and_camera(reference):
    demos = load_demos(reference)
    assert sorted(CAMERAS) == ["third_person", "wrist"]
    for demo in demos:
        for camera in CAMERAS:
            path = video_path(reference, demo.index, camera)
            assert path.is_file() and path.stat().st_size > 0
            with imageio.get_reader(path) as reader:
                frames = sum(1 for _ in reader)
            assert frames == len(demo) + 1, (path, frames)


def test_same_request_same_demos(reference, tmp_path):
    _collect(tmp_path / "again")
    _assert_same_demos(reference, tmp_path / "again")


def test_chunked_build_equals_single_chunk(reference, tmp_path, monkeypatch):
    monkeypatch.setattr("evovla_sb3.data.collect.BUILD_CHUNK", 1)  # one episode per write
    _collect(tmp_path / "chunked")
    _assert_same_demos(reference, tmp_path / "chunked")


@pytest.mark.parametrize("pacing", ["fixed", "random"])
def test_episode_is_a_function_of_its_seed(tmp_path, pacing):
    """Episode i of (seed s) equals episode 0 of (seed s + i): what makes resuming exact."""
    _collect(tmp_path / "two", episodes=2, pacing=pacing)
    _collect(tmp_path / "second", episodes=1, seed=SEED + 1, pacing=pacing)
    a, b = load_demos(tmp_path / "two")[1], load_demos(tmp_path / "second")[0]
    assert a.seed == b.seed == SEED + 1
    for key in a.observations:
        np.testing.assert_array_equal(a.observations[key], b.observations[key], err_msg=key)
    np.testing.assert_array_equal(a.actions, b.actions)
    assert read_manifest(tmp_path / "two").dataset_id == dataset_id(TASK, pacing)


def test_rerun_of_complete_folder_does_nothing(reference):
    before = _snapshot(reference)
    console = Console(stderr=True, record=True, width=200)
    start = time.perf_counter()
    manifest = collect_demos(TASK, EPISODES, reference, seed=SEED, image_size=SIZE, console=console)
    assert time.perf_counter() - start < 5.0
    assert manifest.complete
    assert "nothing to do" in console.export_text()
    assert _snapshot(reference) == before


@pytest.mark.parametrize(
    "change", [{"episodes": 2}, {"seed": 9}, {"image_size": 48}, {"pacing": "random"}]
)
def test_different_request_on_same_folder_raises(reference, change):
    before = _snapshot(reference)
    kwargs = {"episodes": EPISODES, "seed": SEED, "image_size": SIZE, **change}
    episodes = kwargs.pop("episodes")
    with pytest.raises(DemosError, match="different collection"):
        collect_demos(TASK, episodes, reference, console=Console(quiet=True), **kwargs)
    assert _snapshot(reference) == before


def test_folder_from_another_envs_version_is_not_reused(reference, tmp_path):
    stale = tmp_path / "stale"
    shutil.copytree(reference, stale)
    manifest = json.loads((stale / "manifest.json").read_text())
    manifest["envs_version"] = "0123456789ab"  # as if collected by other simulator code
    (stale / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DemosError, match="another version of the simulator"):
        collect_demos(
            TASK, EPISODES, stale, seed=SEED, image_size=SIZE, console=Console(quiet=True)
        )


def test_missing_and_foreign_folders_raise(tmp_path):
    with pytest.raises(DemosError, match="does not exist"):
        load_demos(tmp_path / "nowhere")
    with pytest.raises(DemosError, match="not a demonstration folder"):
        load_demos(tmp_path)


# -- CLI ------------------------------------------------------------------------------------------


def _json_line(result) -> dict:
    lines = [line for line in result.stdout.splitlines() if line.strip()]
    return json.loads(lines[-1])


def test_cli_collect_json_contract(tmp_path):
    out = tmp_path / "cli"
    args = ["demos", "collect", "--task", TASK, "--episodes", "1", "--seed", "11"]
    args += ["--image-size", str(SIZE), "--out", str(out), "--json"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    data = _json_line(result)
    assert sorted(data) == sorted(
        ["out", "task", "episodes", "total_steps", "seconds", "size_mb", "dataset_id", "pacing"]
    )
    demos = load_demos(out)
    assert data["out"] == str(out) and data["task"] == TASK and data["episodes"] == 1
    assert data["total_steps"] == len(demos[0]) and demos[0].seed == 11
    assert data["dataset_id"] == "evovla/stack/expert-v0" and data["pacing"] == "fixed"
    assert data["seconds"] > 0 and data["size_mb"] > 0
    assert len([line for line in result.stdout.splitlines() if line.strip()]) == 1
    assert "dataset id" in result.stderr  # the summary table goes to stderr

    # a different request on the same folder is bad input: exit 2, message on stderr
    bad = runner.invoke(app, [*args[:-1], "--pacing", "random", "--json"])
    assert bad.exit_code == 2
    assert "different collection" in bad.stderr and bad.stdout.strip() == ""


@pytest.mark.parametrize(
    "extra",
    [["--episodes", "0"], ["--task", "nope"], ["--pacing", "slow"], ["--image-size", "8"]],
)
def test_cli_collect_bad_input_exits_2(tmp_path, extra):
    args = ["demos", "collect", "--task", TASK, "--out", str(tmp_path / "x"), *extra]
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output
    assert not (tmp_path / "x").exists()


def test_cli_collect_requires_out():
    result = runner.invoke(app, ["demos", "collect", "--task", TASK])
    assert result.exit_code == 2
