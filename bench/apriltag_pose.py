"""AprilTag object poses against the simulator's truth: two distances, two image sizes.

Stack with :class:`~evovla_sb3.deploy.sim_tags.TagScene` (a tag36h11 tag on each cube's top face,
a fixed tag camera at 70 degrees elevation). For each (distance, image size) the same scripted-
expert episodes run (same seeds, so the same states); every ``--every`` steps the tag camera is
rendered, :class:`~evovla_sb3.deploy.tags.AprilTagPoseEstimator` recovers each cube's pose in
the base frame, and it is compared with the simulator's: median and 90th-percentile translation
error (mm) and rotation error (deg) over detections, and the detection rate (detected cubes /
cubes in frames). Tags sit on the top faces only, so a cube the arm hovers over or that carries
another cube is not seen: over a whole Stack episode about half the cube-frames have no visible
tag. The detection rate at reset (every cube on the table, the arm at home; ``--resets`` more
seeds) is the figure for unobstructed tags.

    python bench/apriltag_pose.py --episodes 5 --json out.json
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

import evovla_sb3  # noqa: F401 - sets MUJOCO_GL before mujoco loads
from evovla_sb3.deploy.sim_tags import TAG_CAMERA, TagScene
from evovla_sb3.deploy.tags import AprilTagPoseEstimator, rotation_error_deg
from evovla_sb3.envs import make_env
from evovla_sb3.envs.expert import ScriptedExpert

SEED_BASE = 30_000


def measure(distance: float, size: tuple[int, int], episodes: int, every: int, resets: int) -> dict:
    width, height = size
    scene = TagScene(distance=distance, width=width, height=height)
    env = make_env("stack", scene_edits=[scene])
    base = env.unwrapped
    estimator = AprilTagPoseEstimator(scene.config())
    trans, rot, seen, total, seconds = [], [], 0, 0, 0.0
    for ep in range(episodes):
        env.reset(seed=SEED_BASE + ep)
        expert = ScriptedExpert(env)
        t, done = 0, False
        while not done:
            if t % every == 0:
                image = base.render_camera(TAG_CAMERA, (height, width))
                t0 = time.perf_counter()
                poses = estimator.detect(image)
                seconds += time.perf_counter() - t0
                for name in base.object_names:
                    total += 1
                    if name not in poses:
                        continue
                    seen += 1
                    adr = base.physics.free_qpos[name]
                    q = base.data.qpos[adr : adr + 7]
                    trans.append(1000 * np.linalg.norm(poses[name].position - q[:3]))
                    rot.append(rotation_error_deg(poses[name].quaternion, q[3:]))
            _, _, terminated, truncated, _ = env.step(expert.act())
            done = terminated or truncated
            t += 1
    at_reset = 0
    for r in range(resets):
        env.reset(seed=SEED_BASE + 1000 + r)
        poses = estimator.detect(base.render_camera(TAG_CAMERA, (height, width)))
        at_reset += len(poses)
    env.close()
    frames = total // len(base.object_names)
    return {
        "distance_m": distance,
        "image": f"{width}x{height}",
        "frames": frames,
        "detection_rate": seen / total if total else float("nan"),
        "detection_rate_at_reset": at_reset / (resets * len(base.object_names)) if resets else None,
        "resets": resets,
        "translation_mm_median": float(np.median(trans)) if trans else float("nan"),
        "translation_mm_p90": float(np.percentile(trans, 90)) if trans else float("nan"),
        "rotation_deg_median": float(np.median(rot)) if rot else float("nan"),
        "rotation_deg_p90": float(np.percentile(rot, 90)) if rot else float("nan"),
        "detect_ms": 1000 * seconds / max(frames, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--every", type=int, default=10, help="steps between measured frames")
    parser.add_argument("--resets", type=int, default=20, help="extra reset frames (seeds)")
    parser.add_argument("--distances", default="0.5,0.8", help="camera distances, m")
    parser.add_argument("--sizes", default="640x480,1280x960")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    rows = []
    for d in (float(x) for x in args.distances.split(",")):
        for s in args.sizes.split(","):
            w, h = (int(v) for v in s.split("x"))
            row = measure(d, (w, h), args.episodes, args.every, args.resets)
            rows.append(row)
            print(
                f"{d:.2f} m, {row['image']:>9}: detected {row['detection_rate']:.3f} of "
                f"{row['frames']} frames x 3 cubes ({row['detection_rate_at_reset']:.3f} at "
                f"{row['resets']} resets); translation median {row['translation_mm_median']:.2f} "
                f"mm (p90 {row['translation_mm_p90']:.2f}), rotation median "
                f"{row['rotation_deg_median']:.2f} deg (p90 {row['rotation_deg_p90']:.2f}); "
                f"detection {row['detect_ms']:.0f} ms/frame",
                flush=True,
            )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"episodes": args.episodes, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
