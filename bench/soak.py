"""Soak run of the three Discoverse-L tasks: instabilities, non-finite values and memory growth.

Two phases (issue 15, item 5), both under uniform random actions in [-1, 1]:

* ``state``: ``make_env(task, obs_mode="state")``, ``--state-steps`` environment steps split
  evenly over the tasks, reset at every episode end;
* ``shaped``: ``--shaped-episodes`` episodes per task in ``evovla train``'s policy venv
  (``make_venv``: both cameras at ``--image-size``, ``--envs`` envs in a DummyVecEnv, the
  default full shaping of ``TrainConfig`` with the shipped dictionary and evaluator).

Counted: episodes, steps, unstable truncations (``info["unstable"]``, by code), non-finite
floating-point observations (every key, terminal observations included), rewards and
``reward_*`` info terms that reach the caller, and exceptions. Integer arrays (the images)
cannot hold NaN and are not checked. The resident set size (VmRSS) is logged after every chunk.

The work is cut into chunks (20k steps, or ``2 x --envs`` episodes), each starting from a fresh
reset seeded by ``(--seed, phase, task, chunk)``; a finished chunk is appended to
``OUT/state.jsonl`` and skipped on a rerun, so an interrupted soak resumes where it stopped (the
episodes in progress at a chunk's end are dropped). RSS growth is per run segment (one process):
after the warm-up (the first 5% of a task's chunks that segment ran) to the segment's last chunk
of that task; a resumed process has its own start. ``OUT/summary.json`` aggregates all segments.
Exit status 1 when a non-finite value reached the caller, a chunk raised, or RSS grew > 5%.

    MUJOCO_GL=egl PYTHONPATH=. .venv/bin/python bench/soak.py [--out results/soak] \
        [--state-steps 1000000] [--shaped-episodes 200] [--envs 8] [--image-size 64]
    # smoke test (about 1-2 min):  ... bench/soak.py --state-steps 3000 --shaped-episodes 2 \
    #     --envs 2 --out /tmp/soak_smoke
    # replay one chunk (nothing recorded):  ... bench/soak.py --replay state:stack:3
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402
import zlib  # noqa: E402
from collections import Counter  # noqa: E402
from dataclasses import asdict, dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn  # noqa: E402
from rich.table import Table  # noqa: E402

from evovla_sb3.envs import DISCOVERSE_L, make_env  # noqa: E402

STATE_CHUNK = 20_000  # env steps per state-phase chunk
SHAPED_ROUNDS = 2  # shaped chunk = SHAPED_ROUNDS x envs episodes
WARMUP_FRACTION = 0.05
MAX_GROWTH_PCT = 5.0
MAX_ISSUES = 20  # non-finite / unstable / exception records kept per chunk
PLAN_KEYS = ("state_steps", "shaped_episodes", "envs", "image_size", "tasks", "seed")
#: what must stay 0 (DESIGN: nothing non-finite reaches the caller)
FAILURES = ("nonfinite_obs", "nonfinite_reward", "nonfinite_info", "exceptions")


@dataclass
class Tally:
    """Counts of one chunk (``issues``: the first few events, with where to find them)."""

    steps: int = 0
    episodes: int = 0
    unstable: dict = field(default_factory=dict)  # code -> truncations
    nonfinite_obs: int = 0
    nonfinite_reward: int = 0
    nonfinite_info: int = 0
    exceptions: int = 0
    issues: list = field(default_factory=list)

    def note(self, what: str, step: int, env: int = 0, **detail) -> None:
        if len(self.issues) < MAX_ISSUES:
            self.issues.append({"what": what, "step": step, "env": env, **detail})

    def check_obs(self, obs: dict, step: int, env: int = 0, where: str = "obs") -> None:
        bad = [k for k, v in obs.items() if _floating(v) and not np.isfinite(v).all()]
        if bad:
            self.nonfinite_obs += 1
            self.note(f"nonfinite {where}", step, env, keys=bad)

    def check_info(self, info: dict, step: int, env: int) -> None:
        code = int(info.get("unstable", 0))
        if code:
            self.unstable[str(code)] = self.unstable.get(str(code), 0) + 1
            self.note("unstable", step, env, code=code)
        bad = [k for k, v in info.items() if k.startswith("reward_") and not _finite_number(v)]
        if bad:
            self.nonfinite_info += 1
            self.note("nonfinite info", step, env, keys=bad)


def _floating(v) -> bool:
    return isinstance(v, np.ndarray) and np.issubdtype(v.dtype, np.floating)


def _finite_number(v) -> bool:
    return not isinstance(v, float | np.floating | np.ndarray) or bool(np.isfinite(v).all())


def rss_kb() -> int:
    """Resident set size of this process (VmRSS, kB)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return -1


def _split(total: int, size: int) -> list[int]:
    return [size] * (total // size) + [total % size] * bool(total % size)


def plan(args, tasks) -> list[tuple[str, str, int, int]]:
    """Every chunk ``(phase, task, index, size)``: size in steps (state) or episodes (shaped)."""
    chunks = []
    for k, task in enumerate(tasks):
        steps = args.state_steps // len(tasks) + (k < args.state_steps % len(tasks))
        chunks += [("state", task, i, n) for i, n in enumerate(_split(steps, STATE_CHUNK))]
    for task in tasks:
        sizes = _split(args.shaped_episodes, SHAPED_ROUNDS * args.envs)
        chunks += [("shaped", task, i, n) for i, n in enumerate(sizes)]
    return chunks


def chunk_seed(seed: int, phase: str, task: str, index: int) -> int:
    """The reset and action seed of one chunk (stable across runs and Python versions)."""
    entropy = [seed, zlib.crc32(f"{phase}/{task}".encode()), index]
    return int(np.random.SeedSequence(entropy).generate_state(1)[0])


def build(phase: str, task: str, args):
    """The env of a phase: the state-mode gym env, or the shaped policy venv of ``evovla train``."""
    if phase == "state":
        return make_env(task, obs_mode="state")
    from evovla_sb3.data.stats import load_task_stats
    from evovla_sb3.rewards.compact import load_default_evaluator
    from evovla_sb3.stages.pipeline import load_shipped_dictionary
    from evovla_sb3.training.config import TrainConfig
    from evovla_sb3.training.envs import make_venv, shaping_config_for

    config = TrainConfig(task=task, seed=args.seed, n_envs=args.envs, image_size=args.image_size)
    return make_venv(
        task,
        args.envs,
        args.image_size,
        load_task_stats(task),
        shaping_config_for(config),
        load_default_evaluator(task),
        load_shipped_dictionary(task),
    )


def run_state(env, size: int, seed: int, tally: Tally, advance) -> None:
    """``size`` random steps of a gym env, reset at every episode end."""
    obs, info = env.reset(seed=seed)
    tally.check_obs(obs, -1)
    low, high = env.action_space.low, env.action_space.high
    actions = np.random.default_rng(seed).uniform(low, high, (size, low.shape[0]))
    for i, action in enumerate(actions.astype(np.float32)):
        obs, reward, terminated, truncated, info = env.step(action)
        tally.steps += 1
        tally.check_obs(obs, i)
        tally.check_info(info, i, 0)
        if not math.isfinite(reward):
            tally.nonfinite_reward += 1
            tally.note("nonfinite reward", i)
        if terminated or truncated:
            tally.episodes += 1
            obs, info = env.reset()
            tally.check_obs(obs, i, where="reset obs")
        if i % 1000 == 999:
            advance(1000)


def run_shaped(venv, size: int, seed: int, tally: Tally, advance) -> None:
    """Random steps of a VecEnv (auto-reset) until ``size`` episodes have ended."""
    n = venv.num_envs
    venv.seed(seed)
    obs = venv.reset()
    rng = np.random.default_rng(seed)
    step = 0
    while tally.episodes < size:
        obs, rewards, dones, infos = venv.step(rng.uniform(-1, 1, (n, 7)).astype(np.float32))
        tally.steps += n
        for i in range(n):
            tally.check_obs({k: v[i] for k, v in obs.items()}, step, i)
            tally.check_info(infos[i], step, i)
            if not np.isfinite(rewards[i]):
                tally.nonfinite_reward += 1
                tally.note("nonfinite reward", step, i)
            if dones[i]:
                tally.episodes += 1
                tally.check_obs(infos[i]["terminal_observation"], step, i, "terminal obs")
                advance(1)
        step += 1


def load_state(path: Path, console: Console) -> list[dict]:
    """The records of ``state.jsonl`` (a torn last line from a killed run is dropped)."""
    if not path.exists():
        return []
    records = []
    for k, line in enumerate(path.read_text().splitlines()):
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            console.print(f"[yellow]{path}:{k + 1}: unreadable line dropped[/]")
    return records


def append(path: Path, record: dict) -> None:
    with path.open("a") as f:
        f.write(json.dumps(record) + "\n")
        f.flush()
        os.fsync(f.fileno())


def memory_rows(records: list[dict], chunks: list) -> list[dict]:
    """RSS after warm-up and at the end, per (segment, phase, task)."""
    planned = Counter((p, t) for p, t, _, _ in chunks)
    starts = {r["segment"]: r["rss_kb_start"] for r in records if r["kind"] == "segment"}
    groups: dict[tuple, list[dict]] = {}
    for r in records:
        if r["kind"] == "chunk":
            groups.setdefault((r["segment"], r["phase"], r["task"]), []).append(r)
    rows = []
    for (segment, phase, task), rs in groups.items():
        warm = max(1, math.ceil(WARMUP_FRACTION * planned[(phase, task)]))
        row = {"segment": segment, "phase": phase, "task": task, "chunks": len(rs)}
        row |= {
            "rss_kb_segment_start": starts.get(segment),
            "rss_kb_first_chunk": rs[0]["rss_kb"],
            "rss_kb_end": rs[-1]["rss_kb"],
        }
        row |= {"warmup_chunks": warm, "rss_kb_after_warmup": None, "growth_pct": None}
        if len(rs) > warm:
            base = rs[warm - 1]["rss_kb"]
            row["rss_kb_after_warmup"] = base
            row["growth_pct"] = 100.0 * (rs[-1]["rss_kb"] - base) / base
        rows.append(row)
    return rows


def summarize(records: list[dict], chunks: list, config: dict) -> dict:
    """Totals per (phase, task) over every recorded chunk, the memory rows, the first issues."""
    done = [r for r in records if r["kind"] == "chunk"]
    totals = {}
    for phase, task, _, _ in chunks:
        key = f"{phase}/{task}"
        if key in totals:
            continue
        rs = [r for r in done if r["phase"] == phase and r["task"] == task]
        t = {k: sum(r[k] for r in rs) for k in ("steps", "episodes", "elapsed_s", *FAILURES)}
        t["unstable"] = dict(sum((Counter(r["unstable"]) for r in rs), Counter()))
        t["chunks_done"] = len(rs)
        t["chunks_planned"] = sum(1 for c in chunks if c[:2] == (phase, task))
        t["steps_per_s"] = t["steps"] / t["elapsed_s"] if t["elapsed_s"] else None
        totals[key] = t
    issues = [
        dict(i, phase=r["phase"], task=r["task"], chunk=r["chunk"], seed=r["seed"])
        for r in done
        for i in r["issues"]
    ][:50]
    mem = memory_rows(records, chunks)
    segments = [r for r in records if r["kind"] == "segment"]
    bad = sum(t[k] for t in totals.values() for k in FAILURES)
    grew = [m for m in mem if m["growth_pct"] is not None and m["growth_pct"] > MAX_GROWTH_PCT]
    return {
        "config": config,
        "complete": all(t["chunks_done"] == t["chunks_planned"] for t in totals.values()),
        "ok": bad == 0 and not grew,
        "totals": totals,
        "memory": mem,
        "memory_note": "RSS growth is per run segment (one process): from after its warm-up "
        f"(first {WARMUP_FRACTION:.0%} of a task's chunks in that segment) to its last chunk",
        "segments": segments,
        "issues": issues,
    }


def report(summary: dict, console: Console) -> None:
    table = Table(title="Soak: counts over all segments")
    cols = ("phase/task", "chunks", "steps", "episodes", "unstable", "NaN obs", "NaN reward")
    for c in (*cols, "NaN info", "exceptions", "steps/s"):
        table.add_column(c, justify="left" if c in ("phase/task", "unstable") else "right")
    for key, t in summary["totals"].items():
        unstable = ", ".join(f"code {c}: {n}" for c, n in sorted(t["unstable"].items())) or "0"
        rate = f"{t['steps_per_s']:.0f}" if t["steps_per_s"] else "-"
        done = f"{t['chunks_done']}/{t['chunks_planned']}"
        counts = [str(t[k]) for k in ("steps", "episodes")]
        table.add_row(key, done, *counts, unstable, *[str(t[k]) for k in FAILURES], rate)
    console.print(table)
    mem = Table(title="Resident memory per run segment (MB)", caption=summary["memory_note"])
    cols = ("segment", "phase/task", "chunks", "process start", "first chunk", "after warm-up")
    for c in (*cols, "end", "growth"):
        mem.add_column(c, justify="left" if c in ("segment", "phase/task") else "right")
    keys = ("rss_kb_segment_start", "rss_kb_first_chunk", "rss_kb_after_warmup", "rss_kb_end")
    for m in summary["memory"]:
        g = m["growth_pct"]
        growth = "-" if g is None else f"[{'red' if g > MAX_GROWTH_PCT else 'green'}]{g:+.1f}%[/]"
        mb = ["-" if m[k] is None else f"{m[k] / 1024:.0f}" for k in keys]
        mem.add_row(m["segment"], f"{m['phase']}/{m['task']}", str(m["chunks"]), *mb, growth)
    console.print(mem)
    for issue in summary["issues"][:10]:
        console.print(f"[yellow]issue[/] {issue}")


def run_chunk(chunk, env, args, advance) -> tuple[dict, object]:
    """One chunk (building the env when none is given); ``(record, env or None if it broke)``."""
    phase, task, index, size = chunk
    seed = chunk_seed(args.seed, phase, task, index)
    tally, t0 = Tally(), time.perf_counter()
    try:
        env = env if env is not None else build(phase, task, args)
        (run_state if phase == "state" else run_shaped)(env, size, seed, tally, advance)
    except Exception as exc:  # recorded, the env rebuilt for the next chunk
        tally.exceptions += 1
        tally.note(
            "exception",
            tally.steps,
            error=f"{type(exc).__name__}: {exc}",
            traceback=traceback.format_exc(limit=4),
        )
        if env is not None:
            env.close()
        env = None
    record = {"kind": "chunk", "phase": phase, "task": task, "chunk": index, "size": size}
    record |= {"seed": seed, **asdict(tally), "elapsed_s": time.perf_counter() - t0}
    return record | {"rss_kb": rss_kb()}, env


def soak(todo, chunks, done, args, segment: str, records: list, console: Console) -> None:
    """Run the chunks left to do, appending each record to ``state.jsonl`` as it finishes."""
    columns = ("{task.description}", BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    with Progress(*columns, console=console) as progress:
        bars = {}
        for phase, unit in (("state", "steps"), ("shaped", "episodes")):
            total = sum(c[3] for c in chunks if c[0] == phase)
            finished = sum(c[3] for c in chunks if c[0] == phase and c[:3] in done)
            bars[phase] = progress.add_task(f"{phase} {unit}", total=total, completed=finished)
        env = None
        for k, chunk in enumerate(todo):
            bar = bars[chunk[0]]
            before = progress.tasks[bar].completed
            record, env = run_chunk(chunk, env, args, lambda n, b=bar: progress.advance(b, n))
            progress.update(bar, completed=before + chunk[3])
            if env is not None and (k + 1 == len(todo) or todo[k + 1][:2] != chunk[:2]):
                env.close()  # the next chunk is another task or phase
                env = None
            record["segment"] = segment
            append(args.out / "state.jsonl", record)
            records.append(record)
            flags = {key: record[key] for key in (*FAILURES, "unstable") if record[key]}
            progress.console.log(
                f"{chunk[0]}/{chunk[1]} chunk {chunk[2]}: {record['steps']} steps, "
                f"{record['episodes']} episodes, {record['steps'] / record['elapsed_s']:.0f} "
                f"steps/s, RSS {record['rss_kb'] / 1024:.0f} MB {flags or ''}"
            )


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("results/soak"))
    p.add_argument("--state-steps", type=int, default=1_000_000)
    p.add_argument("--shaped-episodes", type=int, default=200, help="per task")
    p.add_argument("--envs", type=int, default=8)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--tasks", nargs="+", default=list(DISCOVERSE_L), choices=DISCOVERSE_L)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--replay", metavar="PHASE:TASK:CHUNK", help="rerun one chunk, record nothing")
    args = p.parse_args()
    console = Console(stderr=True, width=None if sys.stderr.isatty() else 130)
    chunks = plan(args, args.tasks)
    if args.replay:
        phase, task, index = args.replay.split(":")
        match = [c for c in chunks if c[:3] == (phase, task, int(index))]
        if not match:
            console.print(f"[red]no chunk {args.replay} in this plan[/]")
            return 2
        record, env = run_chunk(match[0], None, args, lambda n: None)
        if env is not None:
            env.close()
        console.print(record)
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    config = {k: getattr(args, k) for k in PLAN_KEYS}
    config_path, state_path = args.out / "config.json", args.out / "state.jsonl"
    if config_path.exists() and json.loads(config_path.read_text()) != config:
        console.print(
            f"[red]{args.out} holds a soak with another plan "
            f"({config_path.read_text().strip()}); use another --out[/]"
        )
        return 2
    config_path.write_text(json.dumps(config) + "\n")
    records = load_state(state_path, console)
    done = {(r["phase"], r["task"], r["chunk"]) for r in records if r["kind"] == "chunk"}
    segment = f"{time.strftime('%Y%m%dT%H%M%S')}-pid{os.getpid()}"
    todo = [c for c in chunks if c[:3] not in done]
    console.print(f"segment {segment}: {len(chunks) - len(todo)}/{len(chunks)} chunks already done")
    start = {"kind": "segment", "segment": segment, "rss_kb_start": rss_kb(), "time": time.time()}
    append(state_path, start)
    records.append(start)

    soak(todo, chunks, done, args, segment, records, console)
    summary = summarize(records, chunks, config)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    report(summary, console)
    console.print(
        f"state: {state_path}  summary: {args.out / 'summary.json'}  "
        f"complete: {summary['complete']}  ok: {summary['ok']}"
    )
    return 0 if summary["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
