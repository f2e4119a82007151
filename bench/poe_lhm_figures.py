"""POE and LHM on real Stack rollouts: world-model learning, contact novelty, the progress gate.

Three figures, one run, the shaping code the wrappers run (``rewards/terms.py``):

1. POE forward loss on expert transitions: a fresh world model trained online over ``--expert``
   scripted-expert episodes (z = gripper-to-cube_b pose); mean forward loss of the first and
   last 20 updates and their ratio.
2. Contact novelty: a fresh world model first trained on ``--free`` steps of repeated free-space
   motion (the TCP sweeping back and forth above the table, no object moving), then the
   gripper pushes cube_b; mean normalized r_cur on the last 50 free-space steps vs on the steps
   where the cube moved.
3. LHM progress gate: the full stack (shipped evaluator, dictionary, POE, memory) trained online
   over interleaved episodes of the expert (steady progress), the hover policy (stalls: a
   repeated failure to descend) and random actions (oscillation); then the mean gate ``p`` per
   policy on ``--eval-episodes`` fresh episodes each.

    python bench/poe_lhm_figures.py --json out.json
"""

from __future__ import annotations

import os

# before torch loads (stable-baselines3 imports it): MUJOCO_GL for offscreen rendering, and
# passive OpenMP waiting, without which the reward models' small ops spin ~10x slower here
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import json  # noqa: E402

import numpy as np  # noqa: E402

from evovla_sb3.envs import make_env  # noqa: E402
from evovla_sb3.envs.expert import ScriptedExpert  # noqa: E402
from evovla_sb3.rewards.shaping import EvoVLAShaping, ShapingConfig  # noqa: E402
from evovla_sb3.rewards.terms import CuriosityTerm, relative_pose_batch  # noqa: E402
from evovla_sb3.stages.pipeline import load_shipped_dictionary  # noqa: E402
from evovla_sb3.wrappers.providers import DiscoversePoseProvider  # noqa: E402

TARGET = "cube_b"


def z_of(provider, obs, info, target=TARGET) -> np.ndarray:
    (p, q), (op, oq) = provider(obs, info, target)
    return relative_pose_batch([p], [q], [op], [oq], [provider.yaw_symmetry(target)])


def expert_loss(episodes: int) -> dict:
    term = CuriosityTerm(1, seed=0)
    losses = []
    env = make_env("stack", obs_mode="state")
    poses = DiscoversePoseProvider(env)
    for ep in range(episodes):
        obs, info = env.reset(seed=20_000 + ep)
        expert = ScriptedExpert(env)
        term.reset()
        term.observe(z_of(poses, obs, info))
        done = False
        while not done:
            action = expert.act()
            obs, _, terminated, truncated, info = env.step(action)
            z = z_of(poses, obs, info)
            out = term.step(np.asarray(action, np.float32)[None], z)
            term.observe(z)
            if np.isfinite(out["loss_forward"]):
                losses.append(out["loss_forward"])
            done = terminated or truncated
    env.close()
    first, last = float(np.mean(losses[:20])), float(np.mean(losses[-20:]))
    return {
        "episodes": episodes,
        "updates": len(losses),
        "first20": first,
        "last20": last,
        "ratio": first / last,
    }


def contact_novelty(free_steps: int) -> dict:
    env = make_env("stack", obs_mode="state")
    obs, info = env.reset(seed=3)
    poses = DiscoversePoseProvider(env)
    physics = env.unwrapped.physics
    term = CuriosityTerm(1, seed=0)
    term.observe(z_of(poses, obs, info))
    rng = np.random.default_rng(0)

    def step(action):
        nonlocal obs, info
        obs, _, _, _, info = env.step(action)
        z = z_of(poses, obs, info)
        out = term.step(action[None].astype(np.float32), z)
        term.observe(z)
        return out

    # free space: sweep +-y at the home height, a little noise, gripper open (no object moves)
    free = []
    for t in range(free_steps):
        a = np.zeros(7, np.float32)
        a[1] = 0.6 if (t // 10) % 2 == 0 else -0.6
        a[:3] += rng.normal(0, 0.05, 3)
        a[6] = 1.0
        free.append(step(a)["r_cur"][0])
    # push: go beside cube_b at its height, then sweep through it
    contact = []
    cube = physics.pos(TARGET).copy()
    for _ in range(60):
        goal = cube + np.array([0.0, -0.06, 0.0])
        delta = np.clip((goal - physics.tcp) / 0.02, -1, 1)
        a = np.zeros(7, np.float32)
        a[:3], a[6] = delta, -1.0
        step(a)
    start = physics.pos(TARGET).copy()
    for _ in range(30):
        before = physics.pos(TARGET).copy()
        a = np.zeros(7, np.float32)
        a[1], a[6] = 0.5, -1.0
        r = step(a)["r_cur"][0]
        if np.linalg.norm(physics.pos(TARGET) - before) > 1e-3:
            contact.append(r)
    env.close()
    moved = float(np.linalg.norm(physics.pos(TARGET) - start))
    free_mean = float(np.mean(free[-50:]))
    contact_mean = float(np.mean(contact)) if contact else float("nan")
    return {
        "free_last50_r_cur": free_mean,
        "contact_r_cur": contact_mean,
        "contact_steps": len(contact),
        "cube_moved_m": moved,
        "ratio": contact_mean / free_mean,
    }


def gate_on_rollouts(rounds: int, image_size: int, eval_episodes: int = 3) -> dict:
    from evovla_sb3.envs.perturbations import HoverPolicy
    from evovla_sb3.evaluation.policies import ExpertPolicy, RandomPolicy
    from evovla_sb3.rewards.compact import load_default_evaluator

    dictionary = load_shipped_dictionary("stack")
    shaping = EvoVLAShaping(load_default_evaluator("stack"), dictionary, 1, ShapingConfig())
    policies = {"expert": ExpertPolicy, "hover": HoverPolicy, "random": RandomPolicy}
    env = make_env("stack", obs_mode="both", image_size=image_size)
    poses = DiscoversePoseProvider(env)

    def episode(name, seed):
        obs, info = env.reset(seed=seed)
        policy = policies[name]()
        policy.reset(env, seed)

        def read(i, target):
            return (*poses(obs, info, target), poses.yaw_symmetry(target))

        shaping.observe_reset(np.ones(1, bool), read)
        gates, done = [], False
        while not done:
            action = np.asarray(policy.act(obs), np.float32)
            obs, reward, terminated, truncated, info = env.step(action)
            frames = np.stack([obs["image"], obs["wrist_image"]])[None]
            out = shaping.step(frames, action[None], [reward], read)
            gates.append(out["progress_gate"][0])
            done = terminated or truncated
        return float(np.mean(gates))

    for r in range(rounds):  # online training over interleaved episodes
        for j, name in enumerate(policies):
            episode(name, 30_000 + 10 * r + j)
    result = {}
    for j, name in enumerate(policies):
        gates = [episode(name, 40_000 + 10 * e + j) for e in range(eval_episodes)]
        result[name] = float(np.mean(gates))
        result[f"{name}_episodes"] = [round(g, 3) for g in gates]
    env.close()
    result["training_episodes"] = rounds * len(policies)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--expert", type=int, default=40, help="expert episodes for figure 1")
    parser.add_argument("--free", type=int, default=300, help="free-space steps for figure 2")
    parser.add_argument("--rounds", type=int, default=4, help="training rounds for figure 3")
    parser.add_argument("--eval-episodes", type=int, default=3, help="fresh episodes per policy")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    report = {"poe_expert_loss": expert_loss(args.expert)}
    print(json.dumps(report, indent=1), flush=True)
    report["poe_contact_novelty"] = contact_novelty(args.free)
    print(json.dumps(report["poe_contact_novelty"], indent=1), flush=True)
    report["lhm_gate"] = gate_on_rollouts(args.rounds, args.image_size, args.eval_episodes)
    print(json.dumps(report["lhm_gate"], indent=1), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)


if __name__ == "__main__":
    main()
