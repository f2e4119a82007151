"""Training config validation, the report's statistics, and checkpoint bundle round trips."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch as th
from conftest import legacy_copy, malicious_copy, save_tiny_bundle, tamper

from evovla_sb3.evaluation.statistics import paired_sign_test, wilson
from evovla_sb3.training.bundle import (
    BundleError,
    CorruptBundleError,
    UnsafeBundleError,
    UnsafeBundleWarning,
    load_bundle,
    restore_rng,
    restore_shaping,
    upgrade_bundle,
)
from evovla_sb3.training.checkpoints import (
    check_compatible,
    latest_bundle,
    prune_bundles,
    recover_partial,
)
from evovla_sb3.training.config import ConfigError, TrainConfig, config_from_dict, load_config
from evovla_sb3.training.envs import make_venv, shaping_config_for, shaping_of
from evovla_sb3.training.report import (
    build_report,
    new_history,
    reward_balance_warnings,
    sample_efficiency,
)


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ({"total_step": 5}, r"unknown key\(s\) \['total_step'\]"),
        ({"image_size": 8}, r"image_size = 8 is out of range: must be in \[16, 256\]"),
        ({"ppo": {"gamma": 1.5}}, r"ppo.gamma = 1.5 is out of range"),
        ({"ppo": {"lr": 1e-3}}, r"ppo: unknown key\(s\) \['lr'\]"),
        ({"max_episode_steps": 2}, r"max_episode_steps = 2 is out of range"),
        ({"demos_dir": ""}, r"demos_dir = '' must be a folder path"),
        ({"baseline": "ppo", "ablations": ["no_memory"]}, "apply to baseline 'evovla' only"),
        ({"privileged": True}, "privileged = true needs baseline 'bc_ppo' or 'ppo'"),
        ({"privileged": 1}, "privileged = 1 must be true or false"),
        ({"policy_velocities": "no"}, "policy_velocities = 'no' must be true or false"),
        ({"executor": "mean"}, "executor = 'mean'; choose one of first, ensemble"),
        ({"dagger_executor": "mean"}, "dagger_executor = 'mean'; choose one of first, ensemble"),
        ({"dagger_beta": 1.5}, r"dagger_beta = 1.5 is out of range: must be in \[0, 1\]"),
        ({"dagger_episodes": 0}, r"dagger_episodes = 0 is out of range: must be >= 1"),
        ({"bc_lr": 0}, r"bc_lr = 0 is out of range"),
        ({"ppo": {"normalize_advantage": 1}}, "ppo.normalize_advantage = 1 must be true or"),
    ],
)
def test_config_errors_name_the_file_and_key(tmp_path, data, match):
    path = tmp_path / "train.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ConfigError, match=match) as err:
        load_config(path)
    assert str(path) in str(err.value)


def test_small_values_for_smoke_runs_are_allowed():
    cfg = config_from_dict(
        {
            "image_size": 16,
            "demos": 1,
            "total_steps": 64,
            "max_episode_steps": 16,
            "features_dim": 8,
            "near_miss_episodes": 0,
            "ppo": {"n_steps": 8, "batch_size": 8},
        }
    )
    assert cfg.image_size == 16 and cfg.ppo.n_steps == 8 and cfg.max_episode_steps == 16


def test_wilson_interval_by_hand():
    lo, hi = wilson(8, 10)
    # p = 0.8, z = 1.96: centre (0.8 + 0.19208) / 1.38416, half 1.96 sqrt(0.016 + 0.0009604)/1.38416
    assert lo == pytest.approx(0.4902, abs=1e-4) and hi == pytest.approx(0.9433, abs=1e-4)
    assert wilson(0, 5)[0] == 0.0 and wilson(5, 5)[1] == 1.0


def test_paired_sign_test_counts_discordant_episodes_only():
    before = [True] * 10 + [False] * 40
    after = [True] * 7 + [False] * 3 + [True] * 11 + [False] * 29  # lost 3, gained 11
    result = paired_sign_test(before, after)
    assert (result["gained"], result["lost"], result["episodes"]) == (11, 3, 50)
    # two-sided exact binomial: 2 * P(X <= 3), X ~ Bin(14, 1/2) = 2 * 470 / 16384
    assert result["p_value"] == pytest.approx(940 / 16384)
    assert paired_sign_test([True, False], [True, False])["p_value"] == 1.0
    with pytest.raises(ValueError, match="equal lengths"):
        paired_sign_test([True], [True, False])


def test_report_pairs_final_with_bc_only_only_on_the_same_seeds():
    def evaluation(successes, seed=1_000_000):
        return {"successes": successes, "episodes": len(successes), "seed": seed,
                "success_rate": sum(successes) / len(successes)}  # fmt: skip

    history = new_history()
    history["bc"]["bc_only"] = evaluation([False, False, True])
    config = {"task": "stack", "baseline": "evovla", "ablations": []}
    report = build_report(history, evaluation([True, True, True]), config, 64, {})
    assert report["final_vs_bc_only"] == {"episodes": 3, "gained": 2, "lost": 0, "p_value": 0.5}
    other_seeds = build_report(history, evaluation([True] * 3, seed=7), config, 64, {})
    assert other_seeds["final_vs_bc_only"] is None


def test_reward_balance_warns_only_while_one_term_dominates_tenfold():
    def rollout(step, stage, curiosity, budget=0.0, progress=0.001):
        return dict(step=step, reward_stage=stage, reward_curiosity=curiosity,
                    reward_budget=budget, reward_progress=progress)  # fmt: skip

    rows = [
        rollout(512, 0.005, 0.1),  # curiosity 20x the stage reward
        rollout(1024, 0.005, 0.06),  # 12x
        rollout(1536, 0.01, 0.09),  # 9x: balanced enough
        rollout(2048, 0.01, 0.3, budget=-0.28),  # the budget took most of it back: 2x
        rollout(2560, 0.2, 0.01),  # the stage reward 20x curiosity
    ]
    first, second = reward_balance_warnings(rows)
    assert (first["term"], first["over"], first["from_step"], first["to_step"]) == (
        "reward_curiosity", "reward_stage", 512, 1024)  # fmt: skip
    assert first["ratio"] == 12.0 and first["rollouts"] == 2  # the weakest dominance in it
    assert (second["term"], second["from_step"], second["ratio"]) == ("reward_stage", 2560, 20.0)
    assert reward_balance_warnings(rows[2:4]) == []
    assert reward_balance_warnings([{"step": 1, "reward_extrinsic": 1.0}]) == []  # baselines


def test_sample_efficiency_is_censored_when_not_reached():
    evals = [{"step": 0, "success_rate": 0.1}, {"step": 100, "success_rate": 0.5}]
    assert sample_efficiency(evals, 300) == {
        "target_sr": 0.5,
        "reached": True,
        "steps": 100,
        "text": "100 steps",
    }
    out = sample_efficiency(evals[:1], 300)
    assert out["reached"] is False and out["steps"] is None and out["text"] == "not reached by 300"


# ------------------------------------------------------------------------------ bundles
@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny DualValuePPO after one rollout on the real shaped env stack (32 px, 2 envs)."""
    threads = th.get_num_threads()
    th.set_num_threads(1)
    run = save_tiny_bundle(tmp_path_factory.mktemp("ckpt") / "step_00000032")
    yield run
    run[2].close()
    th.set_num_threads(threads)


def test_bundle_round_trip_gives_identical_predictions_and_shaping_states(trained):
    cfg, model, venv, folder = trained
    bundle = load_bundle(folder)
    assert bundle.task == "stack" and bundle.step == model.num_timesteps == 32
    assert bundle.config == cfg and bundle.shaping_config == shaping_config_for(cfg)
    loaded = bundle.load_model()
    obs = venv.reset()
    a1, _ = model.predict(obs, deterministic=True)
    a2, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_array_equal(a1, a2)
    for p, q in zip(
        model.policy.optimizer.state_dict()["state"].values(),
        loaded.policy.optimizer.state_dict()["state"].values(),
        strict=True,
    ):
        assert th.equal(p["exp_avg"], q["exp_avg"])
    # a new env stack restored from the bundle holds the same tracker / POE / LHM states
    fresh = make_venv(
        "stack",
        2,
        32,
        bundle.stats,
        bundle.shaping_config,
        bundle.load_evaluator(),
        bundle.load_dictionary(),
        12,
    )
    try:
        old, new = shaping_of(venv), shaping_of(fresh)
        saved = bundle.shaping_state()
        restore_shaping(new, saved)
        for key, value in saved["tracker"].items():
            np.testing.assert_array_equal(new.stage.tracker.state_dict()[key], value)
        for name, w in old.curiosity.model.forward_model.state_dict().items():
            assert th.equal(new.curiosity.model.forward_model.state_dict()[name], w)
        assert new.curiosity.model.num_updates == saved["poe"]["num_updates"] > 0
        for name, w in saved["lhm"]["module"].items():
            assert th.equal(new.progress.memory.state_dict()["module"][name], w)
    finally:
        fresh.close()


def test_bundle_of_another_shape_or_task_is_refused(trained, tmp_path):
    cfg, _, _, folder = trained
    bundle = load_bundle(folder)
    check_compatible(bundle, cfg)  # the same settings fit
    for change in ({"task": "jujube_cup"}, {"image_size": 64}, {"baseline": "bc_ppo"}):
        other = config_from_dict({**cfg.to_dict(), **change})
        with pytest.raises(BundleError, match=next(iter(change))):
            check_compatible(bundle, other)
    with pytest.raises(BundleError, match="not a checkpoint bundle"):
        load_bundle(tmp_path)


def test_latest_bundle_skips_incomplete_folders_and_prune_keeps_the_newest(trained, tmp_path):
    _, _, _, folder = trained
    import shutil

    for step in (0, 16, 48, 64):
        shutil.copytree(folder, tmp_path / f"step_{step:08d}")
    (tmp_path / "step_00000096").mkdir()  # a bundle killed before bundle.json: not complete
    (tmp_path / "step_00000064" / "bundle.json").unlink()
    assert latest_bundle(tmp_path).name == "step_00000048"
    prune_bundles(tmp_path, keep=1)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "step_00000000",  # the clone PPO started from stays
        "step_00000048",
        "step_00000064",
        "step_00000096",
    ]


def test_recover_partial_settles_what_a_killed_bundle_commit_left(tmp_path):
    import os

    def bundle(name: str, complete: bool = True) -> None:
        (tmp_path / name).mkdir()
        if complete:
            (tmp_path / name / "bundle.json").write_text("{}")

    dead = 2**22 + 1  # above Linux's default pid_max: no such process
    bundle(f".tmp-step_00000032-{dead}")  # killed between the renames: the new one goes in
    bundle(f".old-step_00000032-{dead}")
    bundle(f".old-step_00000016-{dead}")  # its replacement never became complete: back in
    bundle(f".tmp-step_00000016-{dead}", complete=False)
    bundle("step_00000008")  # replaced completely: the old copy goes
    bundle(f".old-step_00000008-{dead}")
    bundle(f".del-step_00000004-{dead}")  # pruning killed mid-deletion
    bundle(f".tmp-step_00000064-{os.getppid()}")  # a live writer's: left alone
    recover_partial(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        f".tmp-step_00000064-{os.getppid()}",
        "step_00000008",
        "step_00000016",
        "step_00000032",
    ]
    assert latest_bundle(tmp_path).name == "step_00000032"


@pytest.fixture
def no_unpickling(monkeypatch):
    """Every way to unpickle an object raises; torch.load only with weights_only=True."""
    import pickle

    import cloudpickle

    def refuse(*args, **kwargs):
        raise AssertionError("unpickled an object")

    for module, name in ((pickle, "loads"), (pickle, "load"), (pickle, "Unpickler"),
                         (cloudpickle, "loads"), (cloudpickle, "load")):  # fmt: skip
        monkeypatch.setattr(module, name, refuse)
    real_load = th.load

    def weights_only_load(*args, weights_only=None, **kwargs):
        if weights_only is not True:
            raise AssertionError("torch.load without weights_only=True")
        return real_load(*args, weights_only=True, **kwargs)

    monkeypatch.setattr(th, "load", weights_only_load)


def test_new_bundles_hold_no_pickle_and_load_and_evaluate_without_unpickling(
    trained, no_unpickling
):
    import zipfile

    from evovla_sb3.evaluation.checkpoint import evaluate_bundle

    cfg, model, venv, folder = trained
    with zipfile.ZipFile(folder / "model.zip") as archive:
        data = json.loads(archive.read("data"))
    assert not [k for k, v in data.items() if isinstance(v, dict) and ":serialized:" in v]
    bundle = load_bundle(folder)
    loaded = bundle.load_model(env=venv)
    assert loaded.observation_space == model.observation_space
    assert loaded.action_space == model.action_space
    assert loaded.lr_schedule(0.3) == model.lr_schedule(0.3)
    assert loaded.clip_range(0.3) == model.clip_range(0.3)
    assert type(loaded.policy) is type(model.policy)
    assert type(loaded.rollout_buffer) is type(model.rollout_buffer)
    obs = venv.reset()
    np.testing.assert_array_equal(
        model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0]
    )
    state = bundle.rng_state()
    torch_before = th.get_rng_state()
    restore_rng(state)
    assert th.equal(th.get_rng_state(), state["torch"])
    th.set_rng_state(torch_before)
    assert bundle.shaping_state()["tracker"]["kappa"].dtype.kind == "i"
    out, _ = evaluate_bundle(folder, "stack", 1, 7)
    assert out["episodes"] == 1 and out["step"] == 32


@pytest.mark.parametrize("target", ["rng.pt", "shaping_state.pt", "model.zip"])
def test_a_file_that_needs_unpickling_is_refused_and_runs_nothing(trained, tmp_path, target):
    marker = tmp_path / "written_by_the_pickle"
    bad = malicious_copy(trained[3], tmp_path / "bad", target, marker)
    with pytest.raises(UnsafeBundleError) as err:
        load_bundle(bad)
    message = str(err.value)
    assert str(bad / target) in message and "\n" not in message
    assert "--trust-pickle" in message and "evovla bundle upgrade" in message
    assert not marker.exists()


@pytest.mark.parametrize(
    ("target", "damage"),
    [("model.zip", "truncate"), ("evaluator.pt", "flip"), ("shaping_state.pt", "flip")],
)
def test_a_truncated_or_corrupted_file_is_refused_before_anything_loads(
    trained, tmp_path, monkeypatch, target, damage
):
    import shutil

    folder = shutil.copytree(trained[3], tmp_path / "copy")
    blob = bytearray((folder / target).read_bytes())
    if damage == "truncate":
        blob = blob[: len(blob) // 2]
    else:
        blob[len(blob) // 2] ^= 0x01
    tamper(folder, target, bytes(blob), manifest=False)

    def no_load(*args, **kwargs):
        raise AssertionError("loaded a file before checking the manifest")

    monkeypatch.setattr(th, "load", no_load)
    with pytest.raises(CorruptBundleError, match="SHA-256") as err:
        load_bundle(folder)
    assert str(folder / target) in str(err.value)


def test_old_bundles_need_trust_and_upgrade_to_safe_ones(trained, tmp_path):
    cfg, model, venv, folder = trained
    old = legacy_copy(folder, tmp_path / "old")
    with pytest.raises(UnsafeBundleError, match="written before safe bundles") as err:
        load_bundle(old)
    assert f"evovla bundle upgrade {old}" in str(err.value)
    obs = venv.reset()
    expected = model.predict(obs, deterministic=True)[0]
    with pytest.warns(UnsafeBundleWarning, match="unpickling"):
        trusted = load_bundle(old, trust_pickle=True)
    np.testing.assert_array_equal(
        trusted.load_model().predict(obs, deterministic=True)[0], expected
    )
    new = upgrade_bundle(old, tmp_path / "new")
    upgraded = load_bundle(new)  # no trust needed, nothing unpickled
    assert upgraded.meta["upgraded_from"] == "evovla-bundle-v1" and not upgraded.unpickled
    np.testing.assert_array_equal(
        upgraded.load_model().predict(obs, deterministic=True)[0], expected
    )
    assert th.equal(upgraded.rng_state()["torch"], trusted.rng_state()["torch"])
    assert upgraded.rng_state()["numpy"][1] == [int(k) for k in trusted.rng_state()["numpy"][1]]
    for key, value in trusted.shaping_state()["tracker"].items():
        np.testing.assert_array_equal(upgraded.shaping_state()["tracker"][key], value)
    assert upgraded.step == trusted.step and upgraded.config == trusted.config


def test_trainconfig_defaults_are_the_documented_main_job():
    cfg = TrainConfig()
    assert cfg.task == "stack" and cfg.baseline == "evovla" and cfg.image_size == 64
    assert config_from_dict(cfg.to_dict()) == cfg


def test_demo_cache_key_carries_the_simulator_fingerprint():
    from evovla_sb3.data.demos import envs_fingerprint
    from evovla_sb3.training.preparation import _demo_key

    key = _demo_key(TrainConfig())
    assert key.endswith(f"-env{envs_fingerprint()}")  # changed envs never reuse stale demos


def test_privileged_dagger_run_end_to_end(tmp_path, monkeypatch):
    """The privileged-state policy through the same `evovla train` path, with a DAgger round
    rolled out by the temporal ensemble: rollouts recorded (labels apart from executed actions),
    a bundle that evaluates with either executor."""
    from conftest import TINY_TRAIN

    from evovla_sb3.data import dagger
    from evovla_sb3.evaluation.checkpoint import EVAL_SEED_OFFSET, evaluate_bundle
    from evovla_sb3.training.pipeline import run_training
    from evovla_sb3.wrappers import VecTemporalEnsemble

    # DAgger executes its actions (the expert's among them) on the plain training envs: PPO's
    # ensemble wrapper, put on afterwards, would average them with the policy's chunks
    collect, stepped_on = dagger.collect_dagger, []

    def recording(venv, *args, **kwargs):
        stepped_on.append(venv)
        return collect(venv, *args, **kwargs)

    monkeypatch.setattr(dagger, "collect_dagger", recording)

    cfg = config_from_dict(
        {
            **TINY_TRAIN,
            "baseline": "bc_ppo",
            "privileged": True,
            "dagger_rounds": 1,
            "dagger_episodes": 2,
            "dagger_epochs": 1,
            "executor": "ensemble",
            "dagger_executor": "ensemble",
            "total_steps": 16,
        }
    )
    report = run_training(cfg, tmp_path / "run", cache=tmp_path / "cache")
    assert report["final"]["executor"] == "ensemble"
    assert stepped_on and not any(isinstance(v, VecTemporalEnsemble) for v in stepped_on)
    (summary,) = report["bc"]["dagger"]
    assert summary["round"] == 1 and summary["episodes"] == 2
    assert report["bc"]["samples"] == report["bc"]["demo_samples"] + summary["rows"]
    saved = np.load(tmp_path / "run" / "dagger" / "round_1.npz")
    assert saved["actions"].shape == saved["expert_actions"].shape == (summary["rows"], 7)
    assert report["final"]["hr"] is None  # no camera: HR is undefined, not 0
    seed = cfg.seed + EVAL_SEED_OFFSET
    for executor in ("first", "ensemble"):
        out, _ = evaluate_bundle(tmp_path / "run" / "final", "stack", 2, seed, executor=executor)
        assert out["executor"] == executor and out["episodes"] == 2


def test_relative_poses_give_offsets_and_their_millimetre_fovea():
    from evovla_sb3.training.envs import RelativePoses

    state = np.array([[0.33, 0.0, 0.02, 1, 0, 0, 0, 0.40, 0.1, 0.02, 1, 0, 0, 0]], np.float32)
    proprio = np.zeros((1, 28), np.float32)
    proprio[0, 7:10] = (0.332, 0.0, 0.05)  # TCP 2 mm beside and 3 cm above the first object
    out = RelativePoses.transform(state, proprio)
    assert out.shape == (1, 2 * 13)
    rel, fovea = out[0, 14:20], out[0, 20:26]
    np.testing.assert_allclose(rel[:3], [-0.02, 0.0, -0.3], atol=1e-6)  # decimetres
    np.testing.assert_allclose(fovea[:3], np.tanh([-0.2, 0.0, -3.0]), atol=1e-5)
    np.testing.assert_allclose(fovea[3:], [1, 1, -1], atol=0.01)  # 7 cm away: saturated


def test_policies_read_the_velocities_with_cameras_only_by_default():
    from evovla_sb3.policies.extractor import PROPRIO_POLICY_INDICES
    from evovla_sb3.training.model import policy_kwargs_for

    assert PROPRIO_POLICY_INDICES == tuple(range(14))
    privileged = {"baseline": "bc_ppo", "privileged": True}
    for data, pose_only in [
        ({}, False),  # with cameras the velocities help (docs/training.md)
        (privileged, True),
        ({"policy_velocities": False}, True),
        ({**privileged, "policy_velocities": True}, False),
    ]:
        extractor = policy_kwargs_for(config_from_dict(data)).get("features_extractor_kwargs", {})
        assert (extractor.get("proprio_indices") == PROPRIO_POLICY_INDICES) is pose_only, data


def test_velocity_setting_compares_by_its_effect_in_bundle_shapes():
    from types import SimpleNamespace

    from evovla_sb3.training.checkpoints import shape_diff

    privileged = {"baseline": "bc_ppo", "privileged": True}
    unset = SimpleNamespace(config=config_from_dict(privileged))
    assert shape_diff(unset, config_from_dict({**privileged, "policy_velocities": False})) == {}
    diff = shape_diff(unset, config_from_dict({**privileged, "policy_velocities": True}))
    assert diff == {"policy_velocities": (False, True)}
    assert config_from_dict({}).reads_velocities is True  # cameras: unset means read them


@pytest.mark.parametrize("path", sorted((Path(__file__).parents[1] / "configs").glob("*.toml")))
def test_shipped_configs_are_valid_train_configs(path):
    """The recipes in configs/ load as TrainConfigs (an unknown key or bad value fails here)."""
    from evovla_sb3.loading import read_mapping

    data = read_mapping(path, ValueError, "config file")
    config = config_from_dict(data)
    assert {k: getattr(config, k) for k in data} == data


def test_dagger_on_envs_from_a_source_is_refused_before_any_work(tmp_path):
    """A robot has no scripted expert to label with: the default DAgger rounds name the fix."""
    from conftest import TINY_TRAIN

    from evovla_sb3.training.pipeline import TrainInputError, run_training

    cfg = config_from_dict({**TINY_TRAIN, "dagger_rounds": 3})
    with pytest.raises(TrainInputError, match="set dagger_rounds = 0"):
        run_training(cfg, tmp_path / "run", cache=tmp_path / "cache", source=object())
    assert not (tmp_path / "run").exists()
    assert TrainConfig().dagger_rounds > 0  # the default `evovla train` runs DAgger


def test_hr_evaluator_shipped_scores_with_the_tasks_evaluator():
    from conftest import TINY_TRAIN

    from evovla_sb3.rewards.compact import CompactEvaluator
    from evovla_sb3.training.pipeline import _Run

    def scorer(**changes):
        config = config_from_dict({**TINY_TRAIN, **changes})
        return _Run(config, None, None, {}, None, {}, None, None)._shipped_evaluator()

    assert scorer() is None  # the default: the run's own evaluator scores HR
    assert isinstance(scorer(hr_evaluator="shipped"), CompactEvaluator)
    # no camera, no HR
    assert scorer(hr_evaluator="shipped", privileged=True, baseline="bc_ppo") is None
    with pytest.raises(ConfigError, match="choose one of shipped, run"):
        config_from_dict({"hr_evaluator": "mine"})
