"""AprilTag poses: tag images decode, configs load or fail with the fix, sim poses match truth."""

from __future__ import annotations

import json

import numpy as np
import pytest

from evovla_sb3.deploy.sim_tags import TAG_CAMERA, TagScene
from evovla_sb3.deploy.tags import (
    AprilTagPoseEstimator,
    CameraModel,
    TagConfig,
    TagConfigError,
    TagSpec,
    rotation_error_deg,
    tag_image,
)
from evovla_sb3.envs import make_env


def test_tag_images_decode_to_their_ids():
    from pupil_apriltags import Detector

    detector = Detector(families="tag36h11")
    for tag_id in (0, 7, 586):
        img = tag_image(tag_id, pixels_per_bit=8)
        assert img.shape == (80, 80) and img.dtype == np.uint8
        assert (img[:8] == 255).all() and (img[8:16, 8:16] == 0).all()  # white, then black
        canvas = np.full((200, 200), 255, np.uint8)
        canvas[60:140, 60:140] = img
        assert [d.tag_id for d in detector.detect(canvas)] == [tag_id]
    with pytest.raises(TagConfigError, match="ids 0..586"):
        tag_image(587)


@pytest.fixture(scope="module")
def tagged_stack():
    scene = TagScene(distance=0.5)
    env = make_env("stack", scene_edits=[scene])
    yield env, scene
    env.close()


def true_pose(env, name):
    base = env.unwrapped
    adr = base.physics.free_qpos[name]
    q = base.data.qpos[adr : adr + 7]
    return q[:3].copy(), q[3:].copy()


def test_sim_tag_poses_match_the_simulator(tagged_stack):
    env, scene = tagged_stack
    estimator = AprilTagPoseEstimator(scene.config())
    for seed in range(3):
        env.reset(seed=seed)
        image = env.unwrapped.render_camera(TAG_CAMERA, (scene.height, scene.width))
        poses = estimator.detect(image)
        assert set(poses) == {"cube_a", "cube_b", "cube_c"}
        for name, pose in poses.items():
            pos, quat = true_pose(env, name)
            assert np.linalg.norm(pose.position - pos) < 0.005, (seed, name)
            assert rotation_error_deg(pose.quaternion, quat) < 3.0, (seed, name)
            assert 0.4 < pose.camera_distance < 0.6


def test_config_round_trips_and_bad_configs_name_the_fix(tagged_stack, tmp_path):
    _, scene = tagged_stack
    cfg = scene.config()
    path = cfg.save(tmp_path / "tags.json")
    assert TagConfig.load(path) == cfg
    toml = tmp_path / "tags.toml"
    toml.write_text(
        "[camera]\nwidth = 640\nheight = 480\nfx = 600.0\nfy = 600.0\ncx = 320.0\ncy = 240.0\n"
        "[[tags]]\ntag_id = 3\nobject = 'cube_a'\nsize = 0.02\n"
    )
    assert TagConfig.load(toml).tags[0].object == "cube_a"
    data = cfg.to_dict()
    bad = {
        "unknown key": ({**data, "colour": 1}, "unknown key"),
        "duplicate id": ({**data, "tags": data["tags"][:1] * 2}, "appear twice"),
        "size": ({**data, "tags": [{**data["tags"][0], "size": 0}]}, "black square"),
        "focal": ({**data, "camera": {**data["camera"], "fx": -1}}, "calibrate the camera"),
    }
    for name, (content, match) in bad.items():
        f = tmp_path / f"{name}.json"
        f.write_text(json.dumps(content))
        with pytest.raises(TagConfigError, match=match) as err:
            TagConfig.load(f)
        assert str(f) in str(err.value)
    with pytest.raises(TagConfigError, match="does not exist"):
        TagConfig.load(tmp_path / "missing.toml")


def test_estimator_refuses_an_image_of_another_size():
    cfg = TagConfig(
        CameraModel.from_fovy(640, 480, 45, (0, 0, 0), (1, 0, 0, 0)), (TagSpec(0, "a", 0.02),)
    )
    with pytest.raises(TagConfigError, match="640x480"):
        AprilTagPoseEstimator(cfg).detect(np.zeros((128, 128, 3), np.uint8))


def test_tag_scene_needs_box_objects():
    with pytest.raises(TagConfigError, match="box-shaped"):
        make_env("jujube_cup", scene_edits=[TagScene()])


def test_poe_runs_on_tag_poses_and_skips_steps_whose_tag_is_hidden():
    from tiny_scorer import TinyScorer

    from evovla_sb3.deploy.provider import AprilTagPoseProvider
    from evovla_sb3.deploy.sim_tags import TagCameraObservation
    from evovla_sb3.envs.expert import ScriptedExpert
    from evovla_sb3.rewards.shaping import ShapingConfig
    from evovla_sb3.stages.pipeline import load_shipped_dictionary
    from evovla_sb3.wrappers import shape_env
    from evovla_sb3.wrappers.providers import DiscoversePoseProvider, MissingPoseError

    scene = TagScene(distance=0.5)
    raw = make_env("stack", obs_mode="pixels", image_size=32, scene_edits=[scene])
    tagged = TagCameraObservation(raw, scene)
    hidden = {"now": False}

    def frame(obs, info):  # a cloth over the tags on some steps
        return np.zeros_like(obs["tag_image"]) if hidden["now"] else obs["tag_image"]

    tags = AprilTagPoseProvider(AprilTagPoseEstimator(scene.config()), image=frame)
    truth = DiscoversePoseProvider(raw)
    env = shape_env(
        tagged,
        TinyScorer(),
        load_shipped_dictionary("stack"),
        ShapingConfig(memory=None),
        pose_provider=tags,
    )
    obs, info = env.reset(seed=4)
    expert = ScriptedExpert(raw)
    rewards, compared = [], 0
    for t in range(12):
        hidden["now"] = t in (5, 6)
        obs, _, _, _, info = env.step(expert.act())
        rewards.append(info["reward_curiosity"])
        seen = tags(obs, info, "cube_b")
        if hidden["now"]:
            assert seen is None
        elif seen is not None:  # the gripper above cube_b can hide its tag
            compared += 1
            _, (pos, quat) = seen
            _, (pos_true, quat_true) = truth(obs, info, "cube_b")
            assert np.linalg.norm(pos - pos_true) < 0.005
            assert rotation_error_deg(quat, quat_true) < 3.0
    assert compared >= 5
    # hidden on steps 5 and 6: no transition there, nor on the step after (no previous pose)
    assert rewards[5] == rewards[6] == rewards[7] == 0.0
    assert sum(r > 0 for r in rewards) >= 4 and np.isfinite(rewards).all()
    with pytest.raises(MissingPoseError, match="no tag is configured"):
        tags(obs, info, "table")
    env.close()


@pytest.mark.parametrize("module", ["tags", "sim_tags"])
def test_module_doctests(module):
    import doctest
    import importlib

    result = doctest.testmod(importlib.import_module(f"evovla_sb3.deploy.{module}"))
    assert result.attempted >= 1 and result.failed == 0


def test_the_apriltag_librarys_printf_noise_is_muted(capfd):
    """Its C-level prints (pose ambiguity notes) must not flood the deployment's output."""
    import ctypes

    from evovla_sb3.deploy.tags import _c_output_muted

    libc = ctypes.CDLL(None)
    with _c_output_muted():
        libc.printf(b"Error, more than one new minima found.\n")
        libc.dprintf(2, b"Error, more than one new minima found.\n")
    libc.printf(b"after\n")
    libc.dprintf(2, b"after on stderr\n")
    libc.fflush(None)
    captured = capfd.readouterr()
    assert "minima" not in captured.out + captured.err
    assert "after" in captured.out and "after on stderr" in captured.err
