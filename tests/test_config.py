"""The typed training config: ranges checked wherever a config comes from, `--set` overrides that
reach the trainer, `--print-config`, and one default per PPO setting."""

from __future__ import annotations

import inspect
import json

import pytest
from test_policy import SMALL, FakeDictEnv
from typer.testing import CliRunner

from evovla_sb3.algos import DualValuePPO
from evovla_sb3.algos.settings import PPOSettings
from evovla_sb3.cli import app
from evovla_sb3.settings import apply_overrides, parse_override
from evovla_sb3.training.config import ConfigError, TrainConfig, config_from_dict, load_config


@pytest.mark.parametrize(
    ("build", "match"),
    [
        (lambda: TrainConfig(n_envs=-5), r"n_envs = -5 is out of range: must be in \[1, 64\]"),
        (lambda: TrainConfig(ppo={"gamma": 2.0}), r"ppo.gamma = 2.0 is out of range"),
        (lambda: PPOSettings(learning_rate=0.0), r"learning_rate = 0.0 .* in \(0, 1\)"),
        (lambda: TrainConfig(bc_lr=float("nan")), "bc_lr = nan must be a finite number"),
        (lambda: TrainConfig(task="stak"), "task = 'stak'; choose one of stack, jujube_cup"),
        (lambda: TrainConfig(ablations=["no_poe", "x"]), "ablations = 'x'; choose one of no_"),
        (lambda: TrainConfig(seed=True), "seed = True must be an integer"),
        (lambda: TrainConfig(baseline="ppo", ablations=["no_poe"]), "apply to baseline 'evovla'"),
    ],
)
def test_configs_built_in_code_are_validated(build, match):
    with pytest.raises(ConfigError, match=match):
        build()


def test_assignments_are_validated_and_leave_the_config_as_it_was():
    cfg = TrainConfig()
    with pytest.raises(ConfigError, match="n_envs = 0 is out of range"):
        cfg.n_envs = 0
    with pytest.raises(ConfigError, match="gamma = 1.5 is out of range"):
        cfg.ppo.gamma = 1.5
    assert cfg == TrainConfig()
    cfg.ppo.learning_rate = 3e-4  # a valid change is kept
    assert cfg.ppo.learning_rate == 3e-4


def test_every_problem_of_a_file_in_one_message(tmp_path):
    path = tmp_path / "train.json"
    path.write_text(json.dumps({"n_envs": 0, "seed": -1, "total_step": 5, "ppo": {"lr": 1}}))
    with pytest.raises(ConfigError) as err:
        load_config(path)
    text = str(err.value)
    assert text.startswith(f"{path}: ")
    for needle in ("unknown key(s) ['total_step']", "ppo: unknown key(s) ['lr']", "seed = -1"):
        assert needle in text
    assert "n_envs = 0 is out of range: must be in [1, 64]" in text


@pytest.mark.parametrize(
    ("text", "path", "value"),
    [
        ("ppo.learning_rate=1e-4", ["ppo", "learning_rate"], 1e-4),
        ("n_envs=8", ["n_envs"], 8),
        ("device=cuda", ["device"], "cuda"),
        ("max_episode_steps=null", ["max_episode_steps"], None),
        ('ablations=["no_poe"]', ["ablations"], ["no_poe"]),
        ("privileged=true", ["privileged"], True),
    ],
)
def test_overrides_parse_as_json_else_strings(text, path, value):
    assert parse_override(text) == (path, value)


def test_overrides_nest_and_bad_ones_name_the_fix():
    data = apply_overrides(TrainConfig().to_dict(), ["ppo.n_steps=64", "seed=3"])
    cfg = config_from_dict(data)
    assert (cfg.ppo.n_steps, cfg.seed, cfg.ppo.batch_size) == (64, 3, 256)
    with pytest.raises(ConfigError, match="write KEY=VALUE"):
        apply_overrides({}, ["n_envs"])
    with pytest.raises(ConfigError, match="seed is a value, not a table"):
        apply_overrides({"seed": 0}, ["seed.x=1"])


def test_set_overrides_reach_the_trainer(monkeypatch, tmp_path):
    """`evovla train --config F --set ...`: the trainer receives the file's values with each
    override on top, nested ones included."""
    import evovla_sb3.training.pipeline as pipeline

    seen = {}

    def fake_run(cfg, out, cache, resume, console, **kwargs):
        seen["config"] = cfg
        raise SystemExit(0)

    monkeypatch.setattr(pipeline, "run_training", fake_run)
    monkeypatch.setattr(pipeline, "validate_run", lambda *a, **k: None)
    config = tmp_path / "train.json"
    config.write_text(json.dumps({"total_steps": 100, "ppo": {"n_epochs": 2}}))
    args = ["train", "--config", str(config), "--out", str(tmp_path / "run"), "--seed", "5"]
    args += ["--set", "n_envs=8", "--set", "ppo.learning_rate=3e-4", "--set", "device=cuda"]
    CliRunner().invoke(app, args)
    cfg = seen["config"]
    assert (cfg.total_steps, cfg.seed, cfg.n_envs, cfg.device) == (100, 5, 8, "cuda")
    assert (cfg.ppo.n_epochs, cfg.ppo.learning_rate) == (2, 3e-4)


def test_print_config_is_a_valid_config_file(tmp_path):
    runner = CliRunner()
    result = runner.invoke(app, ["train", "--set", "ppo.rho=0.3", "--print-config"])
    assert result.exit_code == 0, result.output
    path = tmp_path / "resolved.json"
    path.write_text(result.stdout)
    assert load_config(path) == TrainConfig(ppo={"rho": 0.3})
    bad = runner.invoke(app, ["train", "--set", "ppo.rho=2", "--print-config"])
    assert bad.exit_code == 2
    assert "--set: ppo.rho = 2 is out of range: must be in [0, 1]" in bad.output


def test_dual_value_ppo_defaults_are_the_configs():
    """One default per setting: DualValuePPO's keyword defaults are PPOSettings'."""
    signature = inspect.signature(DualValuePPO.__init__).parameters
    for name, field in PPOSettings.model_fields.items():
        assert signature[name].default == field.default, name


def test_the_trainer_receives_every_ppo_setting(tmp_path):
    """build_model hands each [ppo] value to DualValuePPO unchanged (non-defaults, so a dropped
    one shows)."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    from evovla_sb3.training.model import build_model

    ppo = dict(learning_rate=3e-4, n_steps=16, batch_size=8, n_epochs=2, gamma=0.9)
    ppo.update(gae_lambda=0.8, clip_range=0.1, ent_coef=0.02, vf_coef=0.25, max_grad_norm=0.7)
    ppo.update(rho=0.4, anchor_coef=0.5, critic_warmup_steps=32, trainable="heads")
    ppo.update(normalize_advantage=False)
    cfg = TrainConfig(ppo=ppo, features_dim=SMALL["features_dim"])
    model = build_model(cfg, DummyVecEnv([FakeDictEnv]), tmp_path)
    assert model.learning_rate == 3e-4 and model.clip_range(1.0) == pytest.approx(0.1)
    for name in ("n_steps", "batch_size", "n_epochs", "gamma", "gae_lambda", "ent_coef"):
        assert getattr(model, name) == ppo[name], name
    for name in ("vf_coef", "max_grad_norm", "rho", "anchor_coef", "critic_warmup_steps"):
        assert getattr(model, name) == ppo[name], name
    assert model.trainable == "heads" and model.normalize_advantage is False


def test_the_shaping_tables_reach_the_shaping():
    """[sar], [poe] and [memory] of a TrainConfig configure the run's shaping; the ablations
    still switch their parts off."""
    from evovla_sb3.training.envs import shaping_config_for

    cfg = TrainConfig(sar={"tau": 0.1}, poe={"eta": 2.0}, memory={"top_k": 2}, ppo={"rho": 0.3})
    shaping = shaping_config_for(cfg)
    assert (shaping.sar.tau, shaping.poe.eta, shaping.memory.top_k, shaping.rho) == (
        0.1,
        2.0,
        2,
        0.3,
    )
    ablated = shaping_config_for(cfg.replace(ablations=["no_poe", "no_smoothing"]))
    assert ablated.poe is None and ablated.sar.smoothing is False and ablated.sar.tau == 0.1
    assert shaping_config_for(cfg.replace(baseline="bc_ppo")) is None
    with pytest.raises(ConfigError, match=r"sar.alpha = 0 is out of range: must be in \(0, 1\]"):
        TrainConfig(sar={"alpha": 0})
