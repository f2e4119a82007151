"""Task-aligned normalization: stats against numpy, files, the shipped per-task stats, the
Normalizer, the NormalizeProprio wrapper, and `evovla demos stats`."""

from __future__ import annotations

import doctest
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import ALL_TASKS
from rich.console import Console
from typer.testing import CliRunner

from evovla_sb3.cli import app
from evovla_sb3.data import stats as stats_mod
from evovla_sb3.data.collect import collect_demos
from evovla_sb3.data.demos import DemosError
from evovla_sb3.data.stats import (
    NormalizeProprio,
    Normalizer,
    StatsError,
    compute_folder_stats,
    compute_stats,
    load_stats,
    load_task_stats,
    save_stats,
)
from evovla_sb3.envs.base import PROPRIO_DIM
from evovla_sb3.envs.expert import ScriptedExpert
from evovla_sb3.errors import UnknownTaskError

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning:minari.*")
runner = CliRunner()


def _fake_demos(seed: int = 0, lengths=(5, 17, 40)):
    rng = np.random.default_rng(seed)
    return [
        SimpleNamespace(
            actions=rng.uniform(-1, 1, (n, 7)).astype(np.float32),
            observations={"proprio": rng.normal(2.0, 3.0, (n + 1, 14)).astype(np.float32)},
        )
        for n in lengths
    ]


@pytest.fixture(scope="module")
def demos_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("stats") / "demos"
    collect_demos("stack", 2, out, seed=0, image_size=32, console=Console(quiet=True))
    return out


def test_compute_stats_matches_numpy():
    demos = _fake_demos()
    stats = compute_stats(demos, task="stack", source="somewhere")
    assert stats["task"] == "stack" and stats["source"] == "somewhere" and stats["count"] == 3
    for key, rows in (
        ("actions", np.concatenate([d.actions for d in demos]).astype(np.float64)),
        ("proprio", np.concatenate([d.observations["proprio"] for d in demos]).astype(np.float64)),
    ):
        s = stats[key]
        assert s["steps"] == len(rows) == (62 if key == "actions" else 65)
        np.testing.assert_allclose(s["q01"], np.quantile(rows, 0.01, axis=0))
        np.testing.assert_allclose(s["q99"], np.quantile(rows, 0.99, axis=0))
        np.testing.assert_allclose(s["mean"], rows.mean(axis=0))
        np.testing.assert_allclose(s["std"], rows.std(axis=0))
        assert all(isinstance(v, float) for v in s["q01"])
    json.dumps(stats)  # plain JSON types only


def test_compute_stats_known_values():
    demo = SimpleNamespace(
        actions=np.tile(np.arange(101, dtype=np.float64)[:, None], (1, 7)),
        observations={"proprio": np.zeros((102, 14))},
    )
    stats = compute_stats([demo])
    np.testing.assert_allclose(stats["actions"]["q01"], [1.0] * 7)
    np.testing.assert_allclose(stats["actions"]["q99"], [99.0] * 7)
    np.testing.assert_allclose(stats["actions"]["mean"], [50.0] * 7)
    np.testing.assert_allclose(stats["proprio"]["std"], [0.0] * 14)


def test_compute_stats_rejects_empty():
    with pytest.raises(StatsError, match="no demonstrations"):
        compute_stats([])


def test_save_load_round_trip(tmp_path):
    stats = compute_stats(_fake_demos(), task="stack")
    path = save_stats(stats, tmp_path / "sub" / "stats.json")
    assert load_stats(path) == stats
    assert [p.name for p in path.parent.iterdir()] == ["stats.json"]  # no temporary left


def test_load_stats_errors_name_file_and_key(tmp_path):
    with pytest.raises(StatsError, match="does not exist.*evovla demos stats"):
        load_stats(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(StatsError, match="bad.json: <json>: invalid JSON"):
        load_stats(bad)
    stats = compute_stats(_fake_demos(), task="stack")
    for drop, name in (("proprio", "'proprio'"), ("task", "'task'")):
        broken = {k: v for k, v in stats.items() if k != drop}
        save_stats(broken, bad)
        with pytest.raises(StatsError, match=f"bad.json.*missing key {name}"):
            load_stats(bad)
    broken = json.loads(json.dumps(stats))
    del broken["actions"]["q99"]
    save_stats(broken, bad)
    with pytest.raises(StatsError, match=r"bad.json.*missing key actions\.q99"):
        load_stats(bad)
    broken = json.loads(json.dumps(stats))
    broken["proprio"]["std"] = broken["proprio"]["std"][:3]
    save_stats(broken, bad)
    with pytest.raises(StatsError, match=r"bad.json: proprio\.std has 3 values"):
        load_stats(bad)


def test_normalizer_maps_quantiles_and_round_trips():
    stats = compute_stats(_fake_demos(), task="stack")
    norm = Normalizer(stats)
    for key, fwd, inv, dim in (
        ("actions", norm.normalize_action, norm.unnormalize_action, 7),
        ("proprio", norm.normalize_proprio, norm.unnormalize_proprio, 14),
    ):
        q01, q99 = np.array(stats[key]["q01"]), np.array(stats[key]["q99"])
        np.testing.assert_allclose(fwd(q01), -np.ones(dim), atol=1e-12)
        np.testing.assert_allclose(fwd(q99), np.ones(dim), atol=1e-12)
        x = np.random.default_rng(1).normal(0, 5, (10, dim))
        np.testing.assert_allclose(inv(fwd(x)), x, atol=1e-9)
        assert np.all(np.abs(fwd(x, clip=True)) <= 1.0)
    y = np.random.default_rng(2).uniform(-1, 1, (4, 7))
    np.testing.assert_allclose(norm.normalize_action(norm.unnormalize_action(y)), y, atol=1e-12)


def test_normalizer_guards_zero_ranges():
    stats = compute_stats(_fake_demos(), task="stack")
    stats["actions"]["q01"][3] = stats["actions"]["q99"][3] = 0.25  # a constant dimension
    norm = Normalizer(stats)
    x = np.full(7, 0.25)
    out = norm.normalize_action(x)
    assert np.all(np.isfinite(out)) and out[3] == 0.0
    np.testing.assert_allclose(norm.unnormalize_action(out), x)
    assert norm.normalize_action(np.full(7, 0.75))[3] == pytest.approx(0.5)


@pytest.mark.parametrize("task", ALL_TASKS)
def test_load_task_stats_by_name(task):
    stats = load_task_stats(task)
    assert stats["task"] == task and stats["count"] == 50 and stats["pacing"] == "fixed"
    assert len(stats["actions"]["q01"]) == 7 and len(stats["proprio"]["q01"]) == PROPRIO_DIM
    for key in ("actions", "proprio"):
        assert np.all(np.array(stats[key]["q01"]) <= np.array(stats[key]["q99"]))
    assert all(-1.0 <= v <= 1.0 for v in stats["actions"]["q01"] + stats["actions"]["q99"])
    assert Normalizer.for_task(task).task == task


def test_shipped_stats_are_package_data():
    import tomllib

    pyproject = Path(__file__).parents[1] / "pyproject.toml"
    data = tomllib.loads(pyproject.read_text())["tool"]["setuptools"]["package-data"]
    assert "data/normalization/*.json" in data["evovla_sb3"]
    assert sorted(p.stem for p in stats_mod.NORMALIZATION_DIR.glob("*.json")) == sorted(ALL_TASKS)


def test_load_task_stats_errors(tmp_path, monkeypatch):
    with pytest.raises(UnknownTaskError, match="unknown task 'nope'.*stack"):
        load_task_stats("nope")
    with pytest.raises(StatsError, match="holds stats of task 'stack'"):
        load_task_stats("jujube_cup", path=stats_mod.NORMALIZATION_DIR / "stack.json")
    monkeypatch.setattr(stats_mod, "NORMALIZATION_DIR", tmp_path)
    with pytest.raises(StatsError, match="evovla demos stats --demos DIR"):
        load_task_stats("stack")


def test_normalize_proprio_on_rollout(make):
    env = NormalizeProprio(make("stack", obs_mode="state"))
    assert env._saved_kwargs == {"stats": None, "clip": False}
    raw_space = env.env.observation_space
    assert env.observation_space["state"] == raw_space["state"]
    assert env.observation_space["proprio"].shape == (PROPRIO_DIM,)
    stats = load_task_stats("stack")
    norm = Normalizer(stats)
    obs, _ = env.reset(seed=1000)  # not a demo seed
    expert = ScriptedExpert(env)
    rows = [obs["proprio"]]
    while True:
        obs, _, terminated, truncated, _ = env.step(expert.act())
        assert env.observation_space.contains(obs)
        rows.append(obs["proprio"])
        if terminated or truncated:
            break
    rows = np.array(rows)
    assert rows.dtype == np.float32
    assert np.mean(np.abs(rows) <= 1.0) > 0.9 and np.abs(rows).max() < 5.0
    # the wrapper applies exactly the normalizer of the active task's stats
    raw = env.unwrapped._observe()["proprio"]
    np.testing.assert_allclose(rows[-1], norm.normalize_proprio(raw), rtol=1e-5, atol=1e-5)


def test_normalize_proprio_explicit_stats_and_clip(make):
    stats = load_task_stats("jujube_cup")
    env = NormalizeProprio(make("jujube_cup", obs_mode="state"), stats=stats, clip=True)
    obs, _ = env.reset(seed=0)
    assert np.all(np.abs(obs["proprio"]) <= 1.0) and env.observation_space.contains(obs)
    with pytest.raises(StatsError, match=f"proprio has shape \\({PROPRIO_DIM},\\)"):
        bad = json.loads(json.dumps(stats))
        for field in ("q01", "q99", "mean", "std", "min_span"):
            bad["proprio"][field] = bad["proprio"][field][:5]
        NormalizeProprio(make("stack", obs_mode="state"), stats=bad)


def test_stats_module_doctests():
    result = doctest.testmod(stats_mod, optionflags=doctest.ELLIPSIS)
    assert result.attempted >= 2 and result.failed == 0


def test_compute_folder_stats(demos_dir):
    from evovla_sb3.data.demos import load_demos

    stats = compute_folder_stats(demos_dir)
    assert load_stats(demos_dir / "stats.json") == stats
    assert stats["task"] == "stack" and stats["count"] == 2
    assert stats["source"] == str(demos_dir.resolve())
    expected = compute_stats(load_demos(demos_dir))
    for key in ("actions", "proprio"):
        assert stats[key] == expected[key]


# -- CLI ------------------------------------------------------------------------------------------


def test_cli_stats_json(demos_dir):
    (demos_dir / "stats.json").unlink(missing_ok=True)
    result = runner.invoke(app, ["demos", "stats", "--demos", str(demos_dir), "--json"])
    assert result.exit_code == 0, result.output
    lines = [line for line in result.stdout.splitlines() if line.strip()]
    assert len(lines) == 1
    data = json.loads(lines[0])
    assert data == load_stats(demos_dir / "stats.json")
    assert data["task"] == "stack" and data["count"] == 2
    assert "q01" in result.stderr and "proprio" in result.stderr  # the table goes to stderr


def test_cli_stats_without_json_prints_nothing_on_stdout(demos_dir):
    result = runner.invoke(app, ["demos", "stats", "--demos", str(demos_dir)])
    assert result.exit_code == 0, result.output
    assert result.stdout.strip() == ""


def test_cli_stats_bad_folders_exit_2(tmp_path):
    result = runner.invoke(app, ["demos", "stats", "--demos", str(tmp_path / "none"), "--json"])
    assert result.exit_code == 2 and "does not exist" in result.stderr
    assert result.stdout.strip() == ""
    unfinished = tmp_path / "unfinished"
    unfinished.mkdir()
    (unfinished / "manifest.json").write_text(
        json.dumps(
            {
                "task": "stack",
                "episodes": 3,
                "seed": 0,
                "pacing": "fixed",
                "image_size": 32,
                "dataset_id": "evovla/stack/expert-v0",
                "complete": False,
            }
        )
    )
    result = runner.invoke(app, ["demos", "stats", "--demos", str(unfinished)])
    assert result.exit_code == 2 and "unfinished collection" in result.stderr
    with pytest.raises(DemosError):
        compute_folder_stats(unfinished)


def test_min_span_keeps_a_quantity_the_demos_hold_still_from_blowing_up():
    stats = {
        "task": "t",
        "count": 1,
        "actions": {"q01": [0.0], "q99": [1.0], "mean": [0.5], "std": [0.1]},
        "proprio": {
            "q01": [-0.001, 0.0],
            "q99": [0.001, 2.0],
            "mean": [0.0, 1.0],
            "std": [0.001, 0.5],
            "min_span": [0.2, 0.2],
        },
    }
    norm = Normalizer(stats)
    # 0.01 off a 2 mm demo range: 0.1 with the 0.2 floor, not 10 (the raw q01..q99 map)
    np.testing.assert_allclose(norm.normalize_proprio([0.01, 1.0]), [0.1, 0.0], atol=1e-12)
    np.testing.assert_allclose(norm.unnormalize_proprio([0.1, 0.0]), [0.01, 1.0], atol=1e-12)
    bad = json.loads(json.dumps(stats))
    bad["proprio"]["min_span"] = [0.2]
    with pytest.raises(StatsError, match="min_span must hold 2"):
        Normalizer(bad)


def test_shipped_stats_carry_the_physical_span_floors():
    from evovla_sb3.envs.base import PROPRIO_MIN_SPAN

    for task in ALL_TASKS:
        span = load_task_stats(task)["proprio"]["min_span"]
        np.testing.assert_allclose(span, PROPRIO_MIN_SPAN)
