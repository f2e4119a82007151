"""Optional features without their extra: a one-line error naming the pip install that fixes it."""

from __future__ import annotations

import importlib
import re
import sys
from pathlib import Path

import numpy as np
import pytest
import tomllib

from evovla_sb3.extras import EXTRAS, MissingExtraError, install_hint, require

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"


def _block(monkeypatch, *modules: str, reimport: tuple[str, ...] = ()) -> None:
    """Make ``import m`` fail for each module, as when its distribution is not installed, and
    forget the modules in ``reimport`` so that their next import runs again."""
    for name in list(sys.modules):
        if any(name == m or name.startswith(m + ".") for m in modules + reimport):
            monkeypatch.delitem(sys.modules, name)
    for m in modules:
        monkeypatch.setitem(sys.modules, m, None)


def _hint(extra: str) -> str:
    return re.escape(install_hint(extra))


def test_the_extras_table_is_pyprojects():
    """Every extra the code names exists in pyproject.toml with the same distributions."""
    optional = tomllib.loads(PYPROJECT.read_text())["project"]["optional-dependencies"]
    for extra, dists in EXTRAS.items():
        declared = {re.split(r"[<>=!~; ]", d, maxsplit=1)[0] for d in optional[extra]}
        assert set(dists) <= declared, extra
    (everything,) = optional["all"]
    assert set(re.fullmatch(r"evovla-sb3\[(.*)\]", everything)[1].split(",")) == set(EXTRAS)
    assert "evovla-sb3[all]" in optional["dev"]  # the README's install brings every feature


def test_apriltag_detection_without_the_deploy_extra(monkeypatch):
    from evovla_sb3.deploy.tags import AprilTagPoseEstimator, CameraModel, TagConfig, TagSpec

    _block(monkeypatch, "pupil_apriltags")
    cfg = TagConfig(
        CameraModel.from_fovy(640, 480, 45, (0, 0, 0), (1, 0, 0, 0)), (TagSpec(0, "a", 0.02),)
    )
    with pytest.raises(MissingExtraError, match=_hint("deploy")):
        AprilTagPoseEstimator(cfg)


def test_gemini_backend_without_the_gemini_extra(monkeypatch):
    from evovla_sb3.stages.gemini import make_client

    monkeypatch.setenv("GEMINI_API_KEY", "not-a-key")
    _block(monkeypatch, "google.genai")
    with pytest.raises(MissingExtraError, match=_hint("gemini")):
        make_client()


def test_openclip_scorer_without_the_openclip_extra(monkeypatch):
    from evovla_sb3.rewards.openclip_scorer import OpenCLIPScorer

    _block(monkeypatch, "open_clip")
    with pytest.raises(MissingExtraError, match=_hint("openclip")):
        OpenCLIPScorer(pretrained=None)


def test_robosuite_integration_without_the_robosuite_extra(monkeypatch):
    _block(monkeypatch, "robosuite", reimport=("evovla_sb3.integrations.robosuite_env",))
    with pytest.raises(MissingExtraError, match=_hint("robosuite")):
        importlib.import_module("evovla_sb3.integrations.robosuite_env")
    # the rest of the integrations (Pusher) needs no robosuite
    from evovla_sb3.integrations import load_integration_dictionary

    assert load_integration_dictionary("pusher").num_stages == 3


def test_study_aggregate_without_rliable_still_writes_everything_else(monkeypatch):
    from evovla_sb3.study import aggregate as agg

    _block(monkeypatch, "rliable")
    out = agg._iqm(np.full((agg.MIN_IQM_SEEDS, 1), 0.5))
    assert out["iqm"] is None and install_hint("study") in out["note"]


def test_a_broken_installed_package_is_not_reported_as_a_missing_extra(tmp_path, monkeypatch):
    """An ImportError from inside an installed package propagates: reinstalling would not help."""
    (tmp_path / "half_installed.py").write_text("import a_dependency_it_lacks\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ModuleNotFoundError, match="a_dependency_it_lacks") as info:
        require("half_installed", extra="gemini", feature="a test")
    assert not isinstance(info.value, MissingExtraError)


def test_an_unknown_extra_is_a_programming_error():
    with pytest.raises(ValueError, match="unknown extra 'gpu'"):
        install_hint("gpu")


def test_cli_names_the_extra_in_one_line(monkeypatch, tmp_path):
    """`evovla compare --backend ray` without Ray: exit 2, the pip install, no traceback."""
    import json

    from typer.testing import CliRunner

    from evovla_sb3.cli import app

    _block(monkeypatch, "ray")
    spec = tmp_path / "s.json"
    methods = {"bc_ppo": {"baseline": "bc_ppo"}}
    spec.write_text(json.dumps({"name": "t", "tasks": ["stack"], "seeds": [0], "methods": methods}))
    study = tmp_path / "study"
    result = CliRunner().invoke(
        app, ["compare", str(spec), "--backend", "ray", "--study-dir", str(study)]
    )
    assert result.exit_code == 2, result.output
    assert install_hint("ray") in result.output and "Traceback" not in result.output
    assert not study.exists()


def test_resnet18_backbone_without_the_vision_extra(monkeypatch):
    from evovla_sb3.policies.extractor import resnet18, small_cnn

    _block(monkeypatch, "torchvision")
    with pytest.raises(MissingExtraError, match=_hint("vision")):
        resnet18(3, (64, 64), 32)
    assert small_cnn(3, (64, 64), 32) is not None  # the default backbone needs no torchvision
