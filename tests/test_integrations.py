"""The shaping stack on robosuite's Lift and gymnasium's Pusher: keys, poses, frames, learning.

The scorer is the tiny deterministic one (real scorers need training); the world models and the
memory are small, as in test_wrappers.py. robosuite builds in ~3-7 s per env here, so the Lift
tests share two module-scoped envs.
"""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv
from tiny_scorer import TinyScorer

from evovla_sb3.integrations import (
    INTEGRATION_DICTIONARIES,
    UnknownIntegrationError,
    load_integration_dictionary,
)
from evovla_sb3.integrations.gymnasium_mujoco import (
    TIP_TO_TCP,
    GymMujocoImageProvider,
    PusherPoseProvider,
    make_pusher,
)
from evovla_sb3.integrations.robosuite_env import (
    LIFT_CAMERAS,
    SITE_TO_TCP,
    RobosuiteImageProvider,
    RobosuitePoseProvider,
    make_robosuite_lift,
    xyzw_to_wxyz,
)
from evovla_sb3.rewards.pose import GRIPPER_DOWN, quat_mul
from evovla_sb3.rewards.shaping import INTRINSIC_TERMS, TERM_KEYS, ShapingConfig
from evovla_sb3.stages.qc import check_dictionary
from evovla_sb3.wrappers import (
    MissingImageError,
    MissingPoseError,
    PoseCuriosity,
    VecEvoVLAReward,
    shape_env,
)

# one env and 100-200 steps: the world models train every step (not every 4th, the default)
# so these short runs hold enough updates for the loss to fall
SMALL_POE = {"width": 32, "batch_size": 16, "replay_size": 256, "update_every": 1}
SMALL_MEM = {"dim": 16, "length": 8, "top_k": 2, "gru_hidden": 16}
POLICY_KEYS = {"stage", "instruction", "memory", "memory_mask"}
LIFT_HORIZON = 40


def small_config(rho: float = 0.6) -> ShapingConfig:
    cfg = ShapingConfig(rho=rho)
    cfg.poe = cfg.poe.replace(**SMALL_POE)
    cfg.memory = cfg.memory.replace(**SMALL_MEM)
    return cfg


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def lift_env():
    env = make_robosuite_lift(image_size=64, seed=0, horizon=LIFT_HORIZON)
    yield env
    env.close()


@pytest.fixture(scope="module")
def short_lift_env():
    env = make_robosuite_lift(image_size=64, seed=1, horizon=4)
    yield env
    env.close()


def rotation_angle(qa: np.ndarray, qb: np.ndarray) -> float:
    """Angle (rad) of the rotation between two wxyz quaternions."""
    return 2.0 * float(np.arccos(np.clip(abs(np.dot(qa, qb)), 0.0, 1.0)))


def mat_to_quat(mat: np.ndarray) -> np.ndarray:
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.asarray(mat, np.float64).reshape(9))
    return quat


def check_step(env, obs, reward, info, rho=0.6):
    """What every shaped step must give: finite terms, eq. 1, the policy's keys, obs in space."""
    for key in TERM_KEYS:
        assert np.isfinite(info[key]), key
    intrinsic = sum(info[k] for k in INTRINSIC_TERMS)  # the budget's share included
    assert info["reward_intrinsic"] == pytest.approx(intrinsic, abs=1e-12)
    assert reward == pytest.approx(info["reward_extrinsic"] + rho * intrinsic, abs=1e-12)
    assert POLICY_KEYS <= set(obs)
    assert env.observation_space.contains(obs)


def poe_loss_ratio(losses) -> float:
    """Mean forward loss of the first 20 steps over that of the last 20 (NaN steps skipped)."""
    losses = np.asarray(losses, dtype=np.float64)
    return float(np.nanmean(losses[:20]) / np.nanmean(losses[-20:]))


# -- dictionaries ----------------------------------------------------------------------------
@pytest.mark.parametrize(("name", "target"), [("lift", "cube"), ("pusher", "object")])
def test_shipped_dictionaries_pass_qc_and_target_provider_objects(name, target):
    dictionary = load_integration_dictionary(name)
    assert check_dictionary(dictionary) == []
    assert set(dictionary.targets) == {target}
    assert name in INTEGRATION_DICTIONARIES


def test_unknown_integration_dictionary_names_the_shipped_ones():
    with pytest.raises(UnknownIntegrationError, match="'lift', 'pusher'"):
        load_integration_dictionary("stack")


# -- robosuite Lift --------------------------------------------------------------------------
def test_lift_full_stack_keys_finite_and_poe_learns(lift_env):
    env = shape_env(
        lift_env,
        TinyScorer(num_views=2),
        load_integration_dictionary("lift"),
        small_config(),
        image_provider=RobosuiteImageProvider(),
        pose_provider=RobosuitePoseProvider(),
    )
    obs, info = env.reset(seed=0)
    assert POLICY_KEYS <= set(obs) and env.observation_space.contains(obs)
    assert "success" in info
    # seeded exploration: a random translation held for 5 steps, no rotation, random gripper
    rng = np.random.default_rng(0)
    losses = []
    for t in range(4 * LIFT_HORIZON):
        if t % 5 == 0:
            action = rng.uniform(-1, 1, 7).astype(np.float32)
            action[3:6] = 0.0
        obs, reward, terminated, truncated, info = env.step(action)
        check_step(env, obs, reward, info)
        losses.append(info["poe_loss"])
        if terminated or truncated:
            assert truncated and not terminated  # the horizon is a time limit
            obs, _ = env.reset()
    # measured: 5.1 with this seed (3.0 and 2.2 with seeds 1 and 2)
    assert poe_loss_ratio(losses) > 2.0


def test_lift_pose_provider_matches_the_simulator(lift_env):
    provider = RobosuitePoseProvider()
    provider.bind(lift_env)
    base = lift_env.unwrapped
    site = base.robots[0].eef_site_id["right"]
    for seed in range(3):
        obs, _ = lift_env.reset(seed=seed)
        for _ in range(2):
            (ee_pos, ee_quat), (cube_pos, cube_quat) = provider(obs, {}, "cube")
            data = base.sim.data._data
            np.testing.assert_allclose(cube_pos, data.xpos[base.cube_body_id], atol=1e-12)
            assert rotation_angle(cube_quat, data.xquat[base.cube_body_id]) < 1e-6
            np.testing.assert_allclose(ee_pos, data.site_xpos[site], atol=1e-12)
            site_quat = mat_to_quat(data.site_xmat[site])
            # the observable is float32: agree to its precision
            assert rotation_angle(ee_quat, quat_mul(site_quat, SITE_TO_TCP)) < 1e-3
            # corrected, the home pose is POE's top-down grasp (Panda's home tilt is ~10 deg);
            # uncorrected it is a quarter turn away, as the module documents
            down = mat_to_quat(GRIPPER_DOWN)
            assert rotation_angle(ee_quat, down) < 0.45
            assert rotation_angle(site_quat, down) > 1.3
            obs, *_ = lift_env.step(np.zeros(7))
    assert provider.yaw_symmetry("cube") == 4 and provider.yaw_symmetry(None) == 4
    np.testing.assert_allclose(xyzw_to_wxyz([0.1, 0.2, 0.3, 0.9]), [0.9, 0.1, 0.2, 0.3])


def _red_centroid(frame: np.ndarray) -> np.ndarray:
    img = frame.astype(int)
    red = (img[..., 0] - img[..., 1] > 80) & (img[..., 0] - img[..., 2] > 80)
    rows, cols = np.nonzero(red)
    assert rows.size > 0, "the cube is not in view"
    return np.array([rows.mean(), cols.mean()])


def _project(base, camera: str, point: np.ndarray, size: int) -> np.ndarray:
    """Pixel (row from the top, col) of a world point in a MuJoCo camera (looks along -z)."""
    model, data = base.sim.model._model, base.sim.data._data
    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    local = data.cam_xmat[cam].reshape(3, 3).T @ (point - data.cam_xpos[cam])
    focal = (size / 2) / np.tan(np.deg2rad(model.cam_fovy[cam]) / 2)
    return np.array(
        [size / 2 - focal * local[1] / -local[2], size / 2 + focal * local[0] / -local[2]]
    )


def test_lift_frames_are_served_upright_in_the_scorer_view_order(lift_env):
    obs, _ = lift_env.reset(seed=0)
    base = lift_env.unwrapped
    # move the cube off-centre so that an upside-down frame would put it elsewhere
    qpos = np.concatenate([obs["cube_pos"] + [0.1, 0.1, 0.0], [1.0, 0.0, 0.0, 0.0]])
    base.sim.data.set_joint_qpos(base.cube.joints[0], qpos)
    base.sim.forward()
    obs = lift_env._filter_obs(base._get_observations(force_update=True))
    frames = RobosuiteImageProvider()(obs, {})
    assert frames.shape == (2, 64, 64, 3) and frames.dtype == np.uint8
    for view, camera in enumerate(LIFT_CAMERAS):
        np.testing.assert_array_equal(frames[view], obs[f"{camera}_image"][::-1])
        found = _red_centroid(frames[view])
        expected = _project(base, camera, obs["cube_pos"], 64)
        assert np.abs(found - expected).max() < 3.5, (camera, found, expected)
        assert abs((63 - found[0]) - expected[0]) > 6  # the raw frame is upside down
    assert not RobosuiteImageProvider(flip=False).flip


def test_lift_vec_wrapper_scores_terminal_observations_too(lift_env, short_lift_env):
    venv = VecEvoVLAReward(
        DummyVecEnv([lambda: lift_env, lambda: short_lift_env]),
        TinyScorer(num_views=2),
        load_integration_dictionary("lift"),
        small_config(),
        image_provider=RobosuiteImageProvider(),
        pose_provider=RobosuitePoseProvider(),
    )
    venv.seed(0)
    obs = venv.reset()
    assert POLICY_KEYS <= set(obs)
    rng = np.random.default_rng(1)
    for step in range(6):
        obs, rewards, dones, infos = venv.step(rng.uniform(-1, 1, (2, 7)).astype(np.float32))
        assert POLICY_KEYS <= set(obs) and np.isfinite(rewards).all()
        for info in infos:
            assert all(np.isfinite(info[k]) for k in TERM_KEYS)
        if step == 3:  # the 4-step env ends: its terminal frame and pose are still scored,
            assert dones.tolist() == [False, True]  # since both providers read observations
            assert POLICY_KEYS <= set(infos[1]["terminal_observation"])
            assert infos[1]["reward_curiosity"] > 0.0
    assert not dones.any()


def test_lift_pose_provider_refuses_an_observation_without_poses(lift_env):
    flat = gym.wrappers.FlattenObservation(lift_env)
    with pytest.raises(MissingPoseError, match="make_robosuite_lift"):
        PoseCuriosity(flat, RobosuitePoseProvider())
    with pytest.raises(MissingPoseError, match="knows \\['cube'\\]"):
        RobosuitePoseProvider()(lift_env.reset(seed=0)[0], {}, "lid")


# -- gymnasium Pusher ------------------------------------------------------------------------
PUSHER_WAYPOINTS = np.array(  # joint targets the scripted policy cycles through (within range)
    [
        [-0.5, 0.3, 0.0, -0.8, 0.0, -0.4, 0.0],
        [0.3, 0.6, 0.3, -1.2, 0.3, -0.2, 0.3],
        [-0.2, 0.0, -0.3, -0.4, -0.3, -0.6, -0.3],
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    ]
)


def pusher_policy(obs, t: int, rng) -> np.ndarray:
    """A joint PD controller towards the waypoints (10 steps each), with seeded noise."""
    q, qd = obs["observation"][:7], obs["observation"][7:14]
    target = PUSHER_WAYPOINTS[(t // 10) % len(PUSHER_WAYPOINTS)]
    action = 2.0 * (target - q) - 0.5 * qd + 0.1 * rng.standard_normal(7)
    return np.clip(action, -2.0, 2.0).astype(np.float32)


def test_pusher_full_stack_keys_finite_and_poe_learns():
    env = shape_env(
        make_pusher(image_size=64),
        TinyScorer(num_views=1),
        load_integration_dictionary("pusher"),
        small_config(),
        image_provider=GymMujocoImageProvider(),
        pose_provider=PusherPoseProvider(),
    )
    obs, _ = env.reset(seed=0)
    assert POLICY_KEYS <= set(obs) and env.observation_space.contains(obs)
    rng = np.random.default_rng(0)
    losses = []
    for t in range(200):  # two 100-step episodes
        obs, reward, terminated, truncated, info = env.step(pusher_policy(obs, t, rng))
        check_step(env, obs, reward, info)
        losses.append(info["poe_loss"])
        if terminated or truncated:
            obs, _ = env.reset()
    # measured: 4.7 with this seed (4.6-5.0 over seeds 0-3)
    assert poe_loss_ratio(losses) > 3.0
    env.close()


def test_pusher_pose_provider_matches_the_simulator():
    env = make_pusher(image_size=32)
    raw, corrected = PusherPoseProvider(env, correction=(1, 0, 0, 0)), PusherPoseProvider(env)
    data = env.unwrapped.data
    tip, cylinder, goal = (data.body(n).id for n in ("tips_arm", "object", "goal"))
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(3)
    for t in range(5):
        (ee_pos, ee_quat), (obj_pos, obj_quat) = raw(obs, {}, None)  # default target: object
        np.testing.assert_array_equal(ee_pos, data.xpos[tip])
        np.testing.assert_array_equal(ee_quat, data.xquat[tip])
        np.testing.assert_array_equal(obj_pos, data.xpos[cylinder])
        np.testing.assert_array_equal(obj_quat, data.xquat[cylinder])
        np.testing.assert_allclose(obs[14:17], ee_pos)  # Pusher's own "fingertip" observation
        (_, tcp_quat), (goal_pos, _) = corrected(obs, {}, "goal")
        np.testing.assert_allclose(tcp_quat, quat_mul(data.xquat[tip], TIP_TO_TCP), atol=1e-15)
        np.testing.assert_array_equal(goal_pos, data.xpos[goal])
        if t == 0:  # the reset pose: the tip frame is the world's; corrected, POE's top-down
            assert rotation_angle(tcp_quat, mat_to_quat(GRIPPER_DOWN)) < 1e-6
        obs, *_ = env.step(pusher_policy({"observation": obs}, t, rng))
    with pytest.raises(MissingPoseError, match="no body 'fingertip'"):
        PusherPoseProvider(env, ee_body="fingertip")
    env.close()


def test_pusher_vec_wrapper_with_one_provider_per_env():
    def short_pusher():
        return make_pusher(image_size=32, max_episode_steps=4)

    venv = VecEvoVLAReward(
        DummyVecEnv([short_pusher, short_pusher]),
        TinyScorer(num_views=1),
        load_integration_dictionary("pusher"),
        small_config(),
        image_provider=[GymMujocoImageProvider(), GymMujocoImageProvider()],
        pose_provider=[PusherPoseProvider(), PusherPoseProvider()],
    )
    venv.seed(0)
    obs = venv.reset()
    assert POLICY_KEYS <= set(obs)
    for step in range(6):
        obs, rewards, dones, infos = venv.step(np.full((2, 7), 0.5, dtype=np.float32))
        assert POLICY_KEYS <= set(obs) and np.isfinite(rewards).all()
        for info in infos:
            assert all(np.isfinite(info[k]) for k in TERM_KEYS)
        if step == 3:  # both end; a simulator-reading provider cannot see the terminal state
            assert dones.all()
            assert all(info["reward_curiosity"] == 0.0 for info in infos)
        else:
            assert all(info["reward_curiosity"] > 0.0 for info in infos)
    venv.close()


def test_pusher_without_rgb_array_rendering_is_refused_with_the_fix():
    env = gym.make("Pusher-v5")
    with pytest.raises(MissingImageError, match="render_mode='rgb_array'"):
        shape_env(
            env,
            TinyScorer(num_views=1),
            load_integration_dictionary("pusher"),
            small_config(),
            image_provider=GymMujocoImageProvider(),
            pose_provider=PusherPoseProvider(),
        )
    env.close()
