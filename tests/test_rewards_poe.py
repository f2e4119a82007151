"""POE: relative pose (frames, yaw folding, shapes) and the online world models and rewards."""

from __future__ import annotations

import copy
import io

import mujoco
import numpy as np
import pytest
import torch

from evovla_sb3.envs.arm import GRIPPER_DOWN
from evovla_sb3.errors import EvoVLAError, InvalidConfigError
from evovla_sb3.rewards.poe import ForwardModel, InverseModel, POEConfig, PoseCuriosity
from evovla_sb3.rewards.pose import InvalidPoseError, relative_pose

# one torch thread for this module only (set at import it would hold for the whole session)
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def gripper_quat(yaw: float) -> np.ndarray:
    """wxyz of the env's top-down TCP turned by ``yaw`` about world z (as the expert builds it)."""
    c, s = np.cos(yaw), np.sin(yaw)
    mat = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ GRIPPER_DOWN
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, mat.ravel())
    return q


def cube_under_gripper(obj_yaw_deg: float, ee_yaw: float = 0.0, fold: int = 4) -> np.ndarray:
    return relative_pose(
        [[0.3, 0.0, 0.2]],
        [gripper_quat(ee_yaw)],
        [[0.3, 0.0, 0.15]],
        [yaw_quat(np.deg2rad(obj_yaw_deg) + ee_yaw)],
        fold_yaw_symmetry=fold,
    )[0]


# ---------------------------------------------------------------------- relative pose


def test_nominal_grasp_is_identity_and_below_is_plus_z():
    z = cube_under_gripper(0.0)
    np.testing.assert_allclose(z[:3], [0.0, 0.0, 0.05], atol=1e-12)
    np.testing.assert_allclose(z[3:], 0.0, atol=1e-9)
    # same at any gripper yaw, when the cube is turned with it
    np.testing.assert_allclose(cube_under_gripper(0.0, ee_yaw=1.1)[3:], 0.0, atol=1e-9)


def test_yaw_folding():
    np.testing.assert_allclose(cube_under_gripper(90.0)[3:], 0.0, atol=1e-9)
    np.testing.assert_allclose(cube_under_gripper(180.0, ee_yaw=0.4)[3:], 0.0, atol=1e-9)
    unfolded = cube_under_gripper(90.0, fold=1)
    assert np.linalg.norm(unfolded[3:]) == pytest.approx(np.pi / 2, abs=1e-9)
    # 30 deg stays 30 deg (TCP z points down: counter-clockwise seen from above reads negative)
    for fold in (1, 2, 4):
        np.testing.assert_allclose(cube_under_gripper(30.0, fold=fold)[3:], [0, 0, -np.pi / 6])
    # folded range [-45, 45): 44 deg stays, 46 deg becomes -44 deg; no jump across 180
    assert cube_under_gripper(44.0)[5] == pytest.approx(-np.deg2rad(44.0))
    assert cube_under_gripper(46.0)[5] == pytest.approx(np.deg2rad(44.0))
    np.testing.assert_allclose(cube_under_gripper(179.9)[3:], cube_under_gripper(-0.1)[3:])
    # a bar (2-fold): 90 deg stays 90 deg, 180 deg folds to 0
    assert abs(cube_under_gripper(90.0, fold=2)[5]) == pytest.approx(np.pi / 2)
    np.testing.assert_allclose(cube_under_gripper(180.0, fold=2)[3:], 0.0, atol=1e-9)


def test_folding_keeps_tilt_and_translation_in_tcp_frame():
    tilt = np.array([np.cos(0.1), np.sin(0.1), 0.0, 0.0])  # 0.2 rad about world x
    q = np.stack([tilt, _mul(tilt, yaw_quat(np.pi / 2))])  # second: same tilt, cube yawed 90 deg
    z = relative_pose(np.zeros((2, 3)), [gripper_quat(0.0)] * 2, [[0.1, 0.02, -0.05]] * 2, q)
    np.testing.assert_allclose(z[0], z[1], atol=1e-9)
    assert np.linalg.norm(z[0, 3:]) == pytest.approx(0.2)
    # TCP frame of GRIPPER_DOWN: x -> -x, y -> y, z -> -z
    np.testing.assert_allclose(z[0, :3], [-0.1, 0.02, 0.05], atol=1e-12)


def _mul(a, b):
    from evovla_sb3.rewards.pose import quat_mul

    return quat_mul(np.asarray(a), np.asarray(b))


def test_batch_matches_rows_and_unnormalized_quaternions():
    rng = np.random.default_rng(0)
    n = 16
    ee_p, obj_p = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    ee_q, obj_q = rng.normal(size=(n, 4)), rng.normal(size=(n, 4))
    z = relative_pose(ee_p, ee_q, obj_p, obj_q)
    assert z.shape == (n, 6)
    assert np.all(np.linalg.norm(z[:, 3:], axis=1) <= np.pi + 1e-9)
    for i in (0, 7, 15):
        zi = relative_pose(ee_p[i : i + 1], 3.0 * ee_q[i : i + 1], obj_p[i : i + 1], -obj_q[[i]])
        np.testing.assert_allclose(zi[0], z[i], atol=1e-9)


@pytest.mark.parametrize(
    "args",
    [
        (np.zeros(3), np.ones(4), np.zeros(3), np.ones(4)),  # unbatched
        (np.zeros((2, 3)), np.ones((2, 4)), np.zeros((3, 3)), np.ones((3, 4))),  # n mismatch
        (np.zeros((2, 3)), np.ones((2, 3)), np.zeros((2, 3)), np.ones((2, 4))),  # quat width
        (np.zeros((1, 3)), np.zeros((1, 4)), np.zeros((1, 3)), np.ones((1, 4))),  # zero quat
        (np.full((1, 3), np.nan), np.ones((1, 4)), np.zeros((1, 3)), np.ones((1, 4))),
    ],
)
def test_bad_pose_inputs_raise_typed_error(args):
    with pytest.raises(InvalidPoseError) as info:
        relative_pose(*args)
    assert isinstance(info.value, EvoVLAError) and isinstance(info.value, ValueError)


def test_bad_fold_raises():
    for fold in (0, 2.0, True):
        with pytest.raises(InvalidPoseError):
            relative_pose(
                np.zeros((1, 3)), np.ones((1, 4)), np.zeros((1, 3)), np.ones((1, 4)), fold
            )


# ---------------------------------------------------------------------- world models

B = 0.01 * np.random.default_rng(42).standard_normal((7, 6))


class Stream:
    """Synthetic expert transitions: ``z' = z + a B + tiny noise``; ``off`` shifts the region."""

    def __init__(self, seed: int = 0):
        self.rng = np.random.default_rng(seed)

    def __call__(self, n=8, lo=-1.0, hi=1.0, off=0.0, gain=1.0):
        z = self.rng.uniform(-0.1, 0.1, (n, 6)) + off
        a = self.rng.uniform(lo, hi, (n, 7))
        zn = z + gain * (a @ B) + 1e-4 * self.rng.standard_normal((n, 6))
        return z, a, zn


def test_model_shapes_and_config_widths():
    f, g = ForwardModel(), InverseModel(width=32)
    z, a = torch.zeros(5, 6), torch.zeros(5, 7)
    assert f(z, a).shape == (5, 6) and g(z, z).shape == (5, 7)
    assert f.net[0].in_features == 13 and f.net[0].out_features == 256
    assert g.net[0].in_features == 12 and g.net[-1].out_features == 7
    assert [type(m).__name__ for m in f.net[:3]] == ["Linear", "LayerNorm", "ReLU"]
    torch.testing.assert_close(f(z + 1.0, a), z + 1.0)  # untrained: predicts no change


@pytest.mark.parametrize(
    "kw",
    [
        {"lr": 0},
        {"eta": -1},
        {"replay_size": 0},
        {"batch_size": 2.5},
        {"updates_per_step": -1},
        {"update_every": 0},
        {"loss_ema": 0},
        {"loss_ema": 1.5},
        {"delta_scale": float("inf")},
        {"normalize_reward": 1},
    ],
)
def test_config_validation(kw):
    with pytest.raises(InvalidConfigError):
        POEConfig(**kw)


def test_step_rejects_bad_shapes():
    pc = PoseCuriosity(POEConfig(width=16, batch_size=8))
    with pytest.raises(InvalidPoseError):
        pc.step(np.zeros((2, 6)), np.zeros((3, 7)), np.zeros((2, 6)))
    with pytest.raises(InvalidPoseError):
        pc.step(np.zeros(6), np.zeros(7), np.zeros(6))


def test_forward_loss_falls_online_and_r_base():
    pc = PoseCuriosity(POEConfig(), seed=0)  # trains on every 4th step
    stream = Stream(0)
    steps = 1200
    outs = [pc.step(*stream()) for _ in range(steps)]
    trained = np.array([not np.isnan(o["loss_forward"]) for o in outs])
    np.testing.assert_array_equal(np.flatnonzero(trained), np.arange(0, steps, 4))
    assert pc.num_updates == steps // 4
    losses = np.array([o["loss_forward"] for o in outs])[trained]
    bar = np.array([o["loss_forward_bar"] for o in outs])
    factor = losses[0] / np.mean(losses[-20:])
    print(f"forward loss {losses[0]:.3g} -> {np.mean(losses[-20:]):.3g}: dropped {factor:.0f}x")
    assert factor >= 5.0 and bar[0] / bar[-1] >= 5.0
    r_base = np.stack([o["r_base"] for o in outs])
    assert r_base.shape == (steps, 8) and np.all(r_base >= 0.0)
    assert np.all(r_base == r_base[:, :1])  # one value broadcast per env
    # L_F_bar moves on update steps only; r_base is its drop there and 0 elsewhere
    np.testing.assert_array_equal(bar[1:][~trained[1:]], bar[:-1][~trained[1:]])
    np.testing.assert_allclose(r_base[1:, 0], np.maximum(bar[:-1] - bar[1:], 0.0), atol=1e-15)
    assert r_base[0, 0] == 0.0 and np.all(r_base[~trained] == 0.0)
    assert np.mean(r_base[trained][1:15, 0] > 0) > 0.9  # positive while the loss is falling
    # novelty: an unseen pose and action region scores above a repeated, learned transition
    z, a, zn = stream(n=1)
    for _ in range(30):
        familiar = pc.step(z, a, zn)
    novel = pc.step(*stream(n=8, lo=1.0, hi=3.0, off=0.4))
    assert novel["r_cur_raw"].min() > 20 * familiar["r_cur_raw"].max()
    assert novel["r_cur"].min() > 20 * familiar["r_cur"].max()


def test_reward_normalization_scale():
    """Raw r_cur is ~1e-4 (m^2); normalized it is O(0.01-0.1) whatever the units' scale."""
    for gain in (1.0, 10.0):
        pc = PoseCuriosity(POEConfig(width=64, batch_size=32), seed=1)
        stream = Stream(1)
        outs = [pc.step(*stream(gain=gain)) for _ in range(10)]
        raw = np.concatenate([o["r_cur_raw"] for o in outs])
        r = np.concatenate([o["r_cur"] for o in outs])
        assert 1e-5 * gain**2 < raw.mean() < 1e-2 * gain**2
        assert 0.01 < r.mean() < 0.1, (gain, r.mean())
    one = PoseCuriosity(POEConfig(width=16, batch_size=4)).step(*Stream(2)(n=1))
    assert one["r_cur"][0] == pytest.approx(0.1)  # first 1-env step: eta * target_scale
    raw = PoseCuriosity(POEConfig(width=16, normalize_reward=False, eta=2.0))
    o = raw.step(*Stream(2)(n=3))
    np.testing.assert_allclose(o["r_cur"], o["r_cur_raw"])


def _run(pc, seed, steps):
    stream = Stream(seed)
    return [pc.step(*stream()) for _ in range(steps)]


def _same(outs_a, outs_b):
    for x, y in zip(outs_a, outs_b, strict=True):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])


def test_determinism_and_state_dict_round_trip():
    cfg = POEConfig(width=32, batch_size=16, replay_size=64)
    a, b = PoseCuriosity(cfg, seed=3), PoseCuriosity(cfg, seed=3)
    _same(_run(a, 0, 12), _run(b, 0, 12))
    # a different seed differs once training has started (step 1 predicts "no change" for all)
    diff = _run(PoseCuriosity(cfg, seed=4), 0, 3)[-1]["r_cur"]
    assert not np.array_equal(diff, _run(PoseCuriosity(cfg, seed=3), 0, 3)[-1]["r_cur"])

    state = a.state_dict()
    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    loaded = torch.load(buf, weights_only=True)
    expected = _run(a, 5, 6)  # replay wrapped (12 * 8 > 64)
    for st in (state, loaded):
        c = PoseCuriosity(cfg, seed=99)
        c.load_state_dict(copy.deepcopy(st))
        _same(_run(c, 5, 6), expected)
    with pytest.raises(InvalidConfigError):
        PoseCuriosity(POEConfig(width=16)).load_state_dict(state)
    a.reset(np.array([True, False]))  # no per-env state: accepted, no effect
