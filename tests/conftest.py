"""Shared fixtures: offscreen rendering, task names, and a rollout helper."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # see evovla_sb3/__init__.py

import numpy as np  # noqa: E402
import pytest  # noqa: E402

import evovla_sb3  # noqa: E402,F401  (registers the envs)
from evovla_sb3.envs import TASKS, make_env  # noqa: E402
from evovla_sb3.envs.expert import ScriptedExpert  # noqa: E402

ALL_TASKS = list(TASKS)

#: an `evovla train` config small enough for tests (32 px, 2 demos, 64 PPO steps, 40-step episodes)
TINY_TRAIN = {
    "task": "stack",
    "total_steps": 64,
    "n_envs": 2,
    "image_size": 32,
    "demos": 2,
    "calibrate_epochs": 1,
    "near_miss_episodes": 0,
    "bc_epochs": 2,
    "dagger_rounds": 0,  # DAgger has its own tests (test_dagger.py, test_training.py)
    "critic_warmup_epochs": 1,
    "eval_episodes": 2,
    "bc_eval_episodes": 2,
    "eval_every": 32,
    "periodic_eval_episodes": 2,
    "checkpoint_every": 32,
    "max_episode_steps": 40,
    "features_dim": 32,
    "ppo": {"n_steps": 16, "batch_size": 16, "n_epochs": 1},
}


@pytest.fixture(scope="module")
def one_torch_thread():
    """Tiny models run faster on one torch thread, and are immune to a busy 2-core machine.

    Request it per module with ``pytestmark = pytest.mark.usefixtures("one_torch_thread")``.
    """
    from evovla_sb3.rewards.threads import intra_op_threads

    with intra_op_threads(1):
        yield


@pytest.fixture(params=ALL_TASKS)
def task(request) -> str:
    return request.param


def run_expert(env, seed: int):
    """Run the scripted expert for one episode; return (actions, infos, expert state trace)."""
    env.reset(seed=seed)
    expert = ScriptedExpert(env)
    actions, infos, states = [], [], []
    while True:
        action = expert.act()
        states.append(expert.state_name)
        _, _, terminated, truncated, info = env.step(action)
        actions.append(action)
        infos.append(info)
        if terminated or truncated:
            return np.array(actions), infos, states


@pytest.fixture
def make():
    """``make(task, **kw)`` that closes every env it made at teardown."""
    made = []

    def _make(task_name, **kwargs):
        env = make_env(task_name, **kwargs)
        made.append(env)
        return env

    yield _make
    for env in made:
        env.close()


#: the start of a stand-in for `evovla train` in study tests: its imports and flags (``a``)
FAKE_TRAIN_HEAD = """import argparse, importlib.util, json, os, sys, time
from pathlib import Path

p = argparse.ArgumentParser()
for flag in ("--config", "--out", "--cache"):
    p.add_argument(flag)
p.add_argument("--json", action="store_true")
p.add_argument("--resume", action="store_true")
p.add_argument("--trust-pickle", action="store_true")
a = p.parse_args()
"""


# ------------------------------------------------------------------------------ bundles
SMALL_POLICY = dict(backbone="cnn", chunk_size=8, features_dim=16, net_arch=dict(pi=[16], vf=[16]))


def save_tiny_bundle(folder):
    """A tiny DualValuePPO after one rollout on the real shaped env stack (32 px, 2 envs,
    12-step episodes), saved as the bundle ``folder``: ``(config, model, venv, folder)``; the
    caller closes ``venv``. A few seconds: what bundle tests need without a training run."""
    from evovla_sb3.algos import DualValuePPO
    from evovla_sb3.data.stats import load_task_stats
    from evovla_sb3.policies import EvoVLAPolicy
    from evovla_sb3.rewards.compact import load_default_evaluator
    from evovla_sb3.stages.pipeline import load_shipped_dictionary
    from evovla_sb3.training.bundle import save_bundle
    from evovla_sb3.training.config import config_from_dict
    from evovla_sb3.training.envs import make_venv, shaping_config_for, shaping_of
    from evovla_sb3.training.report import new_history

    cfg = config_from_dict(
        {
            "image_size": 32,
            "n_envs": 2,
            "max_episode_steps": 12,
            "features_dim": 16,
            "ppo": {"n_steps": 16, "batch_size": 16, "n_epochs": 1},
        }
    )
    stats = load_task_stats("stack")
    evaluator, dictionary = load_default_evaluator("stack"), load_shipped_dictionary("stack")
    shaping_config = shaping_config_for(cfg)
    venv = make_venv("stack", 2, 32, stats, shaping_config, evaluator, dictionary, 12)
    model = DualValuePPO(
        EvoVLAPolicy, venv, n_steps=16, batch_size=16, n_epochs=1, seed=0,
        policy_kwargs=SMALL_POLICY,
    )  # fmt: skip
    model.learn(32)
    save_bundle(
        folder,
        model=model,
        config=cfg,
        shaping_config=shaping_config,
        dictionary=dictionary,
        evaluator=evaluator,
        stats=stats,
        shaping=shaping_of(venv),
        history=new_history(),
        extra={"hr_stage_map": None},
    )
    return cfg, model, venv, folder


class WritesFile:
    """A pickle that creates ``path`` when it is loaded (stands for any code a pickle runs)."""

    def __init__(self, path) -> None:
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def tamper(bundle, name: str, blob: bytes, manifest: bool = True) -> None:
    """Replace ``bundle/name`` with ``blob``; ``manifest``: also rewrite its SHA-256 in
    bundle.json, as a sender who rewrites the manifest would."""
    import hashlib
    import json
    from pathlib import Path

    bundle = Path(bundle)
    (bundle / name).write_bytes(blob)
    if manifest:
        meta = json.loads((bundle / "bundle.json").read_text())
        meta["sha256"][name] = hashlib.sha256(blob).hexdigest()
        (bundle / "bundle.json").write_text(json.dumps(meta))


def malicious_copy(bundle, dest, target: str, marker):
    """A copy of ``bundle`` at ``dest`` whose ``target`` (``rng.pt``, ``shaping_state.pt`` or
    ``model.zip``: its data) holds a pickle that creates ``marker`` when loaded; the manifest
    is rewritten to match. Returns ``dest``."""
    import base64
    import io
    import json
    import shutil
    import zipfile

    import cloudpickle
    import torch

    shutil.copytree(bundle, dest)
    if target == "model.zip":
        with zipfile.ZipFile(dest / target) as archive:
            entries = {n: archive.read(n) for n in archive.namelist()}
        data = json.loads(entries["data"])
        data["observation_space"] = {
            ":type:": "<class 'gymnasium.spaces.dict.Dict'>",
            ":serialized:": base64.b64encode(cloudpickle.dumps(WritesFile(marker))).decode(),
        }
        entries["data"] = json.dumps(data).encode()
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as archive:
            for n, b in entries.items():
                archive.writestr(n, b)
        blob = buf.getvalue()
    else:
        buf = io.BytesIO()
        state = torch.load(dest / target, weights_only=True)
        torch.save({**state, "extra": WritesFile(marker)}, buf)
        blob = buf.getvalue()
    tamper(dest, target, blob)
    return dest


def legacy_copy(bundle, dest):
    """``bundle`` rewritten at ``dest`` as bundles were before safe bundles
    (evovla-bundle-v1): a pickling SB3 zip, numpy RNG and tracker states, no manifest."""
    import json
    import shutil

    import torch

    from evovla_sb3.training.bundle import load_bundle

    shutil.copytree(bundle, dest)
    safe = load_bundle(dest)
    safe.load_model().save(dest / "model.zip")  # SB3's own format: pickled attributes
    torch.save(safe.shaping_state(), dest / "shaping_state.pt")  # the tracker's numpy arrays
    rng = safe.rng_state()
    name, key, pos, has_gauss, gauss = rng["numpy"]
    version, internal, gauss_next = rng["python"]
    legacy_rng = {
        "torch": rng["torch"],
        "numpy": (name, np.asarray(key, np.uint32), pos, has_gauss, gauss),
        "python": (version, tuple(internal), gauss_next),
    }
    torch.save(legacy_rng, dest / "rng.pt")
    meta = json.loads((dest / "bundle.json").read_text())
    meta = {k: v for k, v in meta.items() if k not in ("sha256", "model_objects")}
    (dest / "bundle.json").write_text(json.dumps({**meta, "format": "evovla-bundle-v1"}))
    return dest
