"""The any-env path: adapter, demonstrations into Minari, pose-event discovery, calibration
and SB3 PPO with and without the shaping, on gymnasium's Pusher (``EvoVLA/SparsePusher-v0``)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from evovla_sb3.cli.app import app
from evovla_sb3.data.demos import DemosError, read_manifest
from evovla_sb3.data.env_demos import collect_env_demos, load_env_demos, uniform_random
from evovla_sb3.errors import EvoVLAError
from evovla_sb3.integrations.adapter import (
    EnvAdapter,
    UnknownEnvError,
    adapter_for,
    make_adapted_env,
)
from evovla_sb3.integrations.sparse_pusher import SPARSE_PUSHER_ID
from evovla_sb3.rewards.calibration import CalibrationConfig
from evovla_sb3.rewards.env_calibration import calibrate_env
from evovla_sb3.settings import ConfigError
from evovla_sb3.stages.pose_events import detect_pose_events, discover_env, segment_env
from evovla_sb3.stages.qc import check_dictionary
from evovla_sb3.training.env_training import EnvTrainConfig, train_env

runner = CliRunner()


def _poses(points: np.ndarray) -> np.ndarray:
    return np.concatenate([points, np.tile([1.0, 0, 0, 0], (len(points), 1))], axis=1)


def _scripted_push(T: int = 80):
    """End effector: 10 cm approach in 20 steps, a pause, then pushes the puck 10 cm; rest."""
    ee = np.zeros((T + 1, 3))
    puck = np.tile([0.15, 0.0, 0.0], (T + 1, 1))
    goal = np.tile([0.30, 0.0, 0.0], (T + 1, 1))
    ee[:21, 0] = np.linspace(0.0, 0.10, 21)
    ee[21:30, 0] = 0.10
    ee[30:51, 0] = np.linspace(0.10, 0.22, 21)
    ee[51:, 0] = 0.22
    puck[38:51, 0] = np.linspace(0.15, 0.27, 13)
    puck[51:, 0] = 0.27
    return _poses(ee), {"puck": _poses(puck), "goal": _poses(goal)}


def test_pose_events_find_the_approach_the_contact_and_the_rest():
    ee, objects = _scripted_push()
    events = detect_pose_events(ee, objects)
    assert [e.kind for e in events] == ["arrive", "touch", "rest", "end"]
    arrive, touch, rest, end = events
    assert arrive.obj == touch.obj == rest.obj == "puck"
    assert 18 <= arrive.step <= 21 and touch.step == 38  # puck[38] -> puck[39]
    assert rest.support == "goal" and 48 <= rest.step <= 51
    assert end.step == len(ee) - 2


def test_pose_events_with_a_gripper_add_closing_and_opening():
    ee, objects = _scripted_push()
    opening = np.full(len(ee), 0.08)
    opening[25:30] = np.linspace(0.08, 0.02, 5)
    opening[30:60] = 0.02
    opening[60:65] = np.linspace(0.02, 0.08, 5)
    kinds = [e.kind for e in detect_pose_events(ee, objects, opening)]
    assert "closed" in kinds and "opened" in kinds
    assert kinds.index("closed") < kinds.index("opened")


def test_adapter_declarations_are_checked():
    with pytest.raises(EvoVLAError, match="name at least one object"):
        EnvAdapter(objects=())
    with pytest.raises(EvoVLAError, match="'ee'"):
        EnvAdapter(objects=("ee",))
    with pytest.raises(UnknownEnvError, match="no EnvAdapter is registered for 'Nope-v0'"):
        adapter_for("Nope-v0")
    with pytest.raises(UnknownEnvError, match="cannot import"):
        adapter_for("no_such_module_xyz:Nope-v0")


def test_the_adapted_env_writes_every_declared_pose_into_info():
    env = make_adapted_env(SPARSE_PUSHER_ID)
    _, info = env.reset(seed=0)
    assert set(info["poses"]) == {"ee", "object", "goal"}
    assert all(np.shape(v) == (7,) for v in info["poses"].values())
    _, reward, _, _, info = env.step(env.action_space.sample())
    assert reward in (0.0, 1.0) and "is_success" in info
    env.close()


@pytest.fixture(scope="module")
def pusher_demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("pusher") / "demos"
    collect_env_demos(SPARSE_PUSHER_ID, episodes=8, out=root, seed=0, image_size=64)
    return root


def test_env_demonstrations_are_a_minari_dataset_with_frames_and_poses(pusher_demos, tmp_path):
    manifest = read_manifest(pusher_demos)
    assert manifest.kind == "env" and manifest.task == SPARSE_PUSHER_ID and manifest.complete
    demos = load_env_demos(pusher_demos)
    assert len(demos) == 8
    demo = demos[0]
    assert demo.frames.shape == (len(demo) + 1, 1, 64, 64, 3) and demo.frames.dtype == np.uint8
    assert set(demo.poses) == {"ee", "object", "goal"}
    assert demo.poses["object"].shape == (len(demo) + 1, 7)
    assert np.mean([d.success.any() for d in demos]) >= 0.75  # the scripted expert succeeds
    # the same request gives the same demonstrations
    again = tmp_path / "again"
    collect_env_demos(SPARSE_PUSHER_ID, episodes=2, out=again, seed=0, image_size=64)
    for a, b in zip(load_env_demos(again), demos[:2], strict=False):
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.frames, b.frames)
    with pytest.raises(DemosError, match="different collection"):
        collect_env_demos(SPARSE_PUSHER_ID, episodes=3, out=again, seed=0, image_size=64)


def test_discovery_calibration_and_shaped_ppo_run_without_a_task_name(pusher_demos, tmp_path):
    demos = load_env_demos(pusher_demos)
    dictionary = discover_env(demos, SPARSE_PUSHER_ID, "push the cylinder onto the goal")
    assert dictionary.num_stages >= 2
    assert not check_dictionary(dictionary)
    assert sum(segment_env(d, dictionary.events) is not None for d in demos) >= 6
    config = CalibrationConfig(epochs=1, seed=0)
    evaluator, report = calibrate_env(demos, dictionary, config, min_steps=0)
    assert evaluator.num_views == 1 and report["train_frames"] > 0
    assert report["config"]["epochs"] == 1
    steps_per_epoch = math.ceil(report["train_frames"] / config.batch_size)
    raised = calibrate_env(demos, dictionary, config, min_steps=3 * steps_per_epoch)[1]
    assert raised["config"]["epochs"] >= 3  # small folders get enough optimizer steps
    assert report["heldout"]["frames"] > 0
    negatives_dir = tmp_path / "negatives"
    collect_env_demos(
        SPARSE_PUSHER_ID, 2, negatives_dir, seed=500, policy=uniform_random,
        policy_name="uniform_random", image_size=64,
    )  # fmt: skip
    negatives = load_env_demos(negatives_dir)
    assert not any(d.success.any() for d in negatives)
    with_negatives = calibrate_env(demos, dictionary, config, min_steps=0, negatives=negatives)[1]
    extra = sum(len(d.frames) for d in negatives)
    assert with_negatives["negative_episodes"] == 2
    assert (
        with_negatives["train_frames"] + with_negatives["heldout"]["frames"]
        == report["train_frames"] + report["heldout"]["frames"] + extra
    )
    dict_path, eval_path = tmp_path / "pusher.json", tmp_path / "pusher.pt"
    dictionary.save(dict_path)
    evaluator.save(eval_path)
    small = {"n_steps": 32, "batch_size": 32, "n_epochs": 1, "net_arch": [16]}
    for shaped in (True, False):
        config = EnvTrainConfig(
            env_id=SPARSE_PUSHER_ID,
            shaped=shaped,
            dictionary=str(dict_path),
            evaluator=str(eval_path),
            total_steps=64,
            n_envs=1,
            eval_every=32,
            eval_episodes=1,
            ppo=small,
        )
        out = tmp_path / ("shaped" if shaped else "unshaped")
        report = train_env(config, out)
        assert [e["step"] for e in report["evaluations"]] == [0, 32, 64]
        assert math.isnan(report["hallucination_rate"])  # Pusher declares no ground truth
        assert "final_object_goal_distance" in report["final"]
        with np.load(out / "evaluations.npz") as npz:
            assert npz["results"].shape == (3, 1) and list(npz["timesteps"]) == [0, 32, 64]
        assert (out / "model.zip").is_file() and (out / "learning_curve.png").is_file()


def test_env_train_config_validates_in_code():
    with pytest.raises(ConfigError, match="n_envs"):
        EnvTrainConfig(env_id=SPARSE_PUSHER_ID, shaped=False, n_envs=-5)
    with pytest.raises(ConfigError, match="dictionary and evaluator"):
        EnvTrainConfig(env_id=SPARSE_PUSHER_ID, shaped=True)


def test_cli_train_env_prints_its_config_and_refuses_bad_input(tmp_path):
    result = runner.invoke(
        app,
        ["train", "--env", SPARSE_PUSHER_ID, "--set", "ppo.n_steps=64", "--print-config"],
    )
    assert result.exit_code == 0, result.output
    config = json.loads(result.stdout)
    assert config["env_id"] == SPARSE_PUSHER_ID and config["ppo"]["n_steps"] == 64
    assert config["shaped"] is False  # no dictionary and evaluator given
    result = runner.invoke(app, ["train", "--env", "Nope-v0", "--out", str(tmp_path)])
    assert result.exit_code == 2 and "no EnvAdapter" in result.output
    result = runner.invoke(
        app, ["train", "--env", SPARSE_PUSHER_ID, "--shaped", "--out", str(tmp_path)]
    )
    assert result.exit_code == 2 and "dictionary and evaluator" in result.output
    result = runner.invoke(app, ["train", "--env", SPARSE_PUSHER_ID, "--task", "stack"])
    assert result.exit_code == 2


def test_cli_discovers_and_calibrates_an_env_folder_without_task(pusher_demos, tmp_path):
    out = tmp_path / "pusher.json"
    result = runner.invoke(
        app, ["stages", "discover", "--demos", str(pusher_demos), "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    result = runner.invoke(
        app,
        ["calibrate", "--demos", str(pusher_demos), "--dictionary", str(out),
         "--out", str(tmp_path / "e.pt"), "--epochs", "1"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert (tmp_path / "e.pt").is_file()
    result = runner.invoke(
        app,
        ["stages", "discover", "--task", "stack", "--demos", str(pusher_demos), "--out", str(out)],
    )
    assert result.exit_code == 2 and "SparsePusher" in result.output


def test_task_commands_refuse_an_env_folder_with_the_fix(pusher_demos):
    result = runner.invoke(app, ["demos", "stats", "--demos", str(pusher_demos)])
    assert result.exit_code == 2 and "load_env_demos" in result.output
    from evovla_sb3.stages.pipeline import shipped_dictionary_path

    stack = str(shipped_dictionary_path("stack"))
    result = runner.invoke(
        app,
        ["stages", "recall", "--task", "stack", "--dictionary", stack,
         "--demos", str(pusher_demos)],
    )  # fmt: skip
    assert result.exit_code == 2 and "without --task" in result.output
