"""Every command of the ```bash blocks of README.md and docs/*.md runs, at a small scale.

Each documented command runs in its own temporary folder (the working directory), with its
relative paths as written: ``--out demos/stack`` writes ``./demos/stack`` there. :func:`scale`
rewrites only sizes (``--episodes 50`` to 2, ``--epochs 1``, ``--steps 40``, 32 px images, a tiny
training config for deploy's fine-tuning), drops optional ``[...]`` groups that hold a
placeholder (``[--record DIR]``) and keeps the others (``[--json]``). Inputs a command reads but
does not make (``--demos demos/stack``, ``--dictionary stack.json``, ``--checkpoint
runs/evovla/final``) are put at those relative paths first, made by the same code at the same
small scale. ``evovla`` commands run in-process through Typer's CliRunner; ``python`` scripts
of the repository run as subprocesses of this interpreter.

A documented command either runs and exits 0, or is in :data:`SKIP` with the reason; a new
command in a block is picked up by the parametrization and has to run. :data:`SLOW` names the
ones that run only with ``pytest -m slow`` (deploy: a tiny training run first; a long bench).
"""

from __future__ import annotations

import json
import re
import shlex
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
from typer.testing import CliRunner

REPO = Path(__file__).resolve().parents[1]
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
SCRIPT_TIMEOUT_S = 600

pytestmark = [
    pytest.mark.filterwarnings("ignore::UserWarning:minari.*"),
    pytest.mark.usefixtures("one_torch_thread"),
]

#: documented commands that no test can run, as :func:`extract` spells them, and why
SKIP = {
    "python3 -m venv .venv && . .venv/bin/activate && pip install -e .[dev] && evovla train": (
        "creates a virtual environment and installs from the package index, then the full "
        "main job (about 30 CPU-minutes on 2 cores); the tiny `evovla train` runs in "
        "test_cli_train.py and before the deploy commands here"
    ),
    "python3 -m venv .venv && . .venv/bin/activate && pip install -q -e .[dev] && pytest": (
        "creates a virtual environment and installs from the package index, then the whole "
        "test suite (this module included)"
    ),
    "python3 -m venv .venv && . .venv/bin/activate && pip install -e .[dev]": (
        "creates a virtual environment and installs from the package index"
    ),
    "pip install evovla-sb3": (
        "installs from the package index; docs/install.md has the measured fresh-venv installs"
    ),
    "pip install evovla-sb3[all]": "installs from the package index (docs/install.md)",
    "pip install -e .[dev]": "installs this clone with every extra (what the tests run in)",
    "pip install torch --index-url https://download.pytorch.org/whl/cpu": (
        "downloads a CPU torch from PyTorch's index, which this machine cannot reach"
    ),
    "pytest": "the whole fast test suite, this module included",
    "pytest -m slow": "the slow test suite (50-seed expert sweeps), this module included",
    "evovla train": (
        "the full main job (about 30 CPU-minutes on 2 cores); the deploy commands here run on the "
        "bundle of a tiny `evovla train --config` run at the same path, runs/evovla/final"
    ),
    "evovla stages discover --task stack --demos demos/stack --out stack.json --backend gemini": (
        "calls the Gemini API: needs GEMINI_API_KEY and a network (test_stages_gemini.py "
        "covers the backend with a fake client)"
    ),
}

#: documented commands that run only with ``pytest -m slow``, and why
SLOW = {
    "evovla deploy --checkpoint runs/evovla/final --robot sim --task stack --episodes 20 "
    "--record deploy/": "needs a trained bundle: a tiny `evovla train` first (~20 s)",
    "evovla deploy --checkpoint runs/evovla/final --task stack_reversed --finetune-steps 4096 "
    "--out runs/reversed": "a trained bundle, then demos, dictionary, evaluator, BC and PPO",
    "evovla deploy --checkpoint runs/evovla/final --robot sim --task stack --episodes 20 "
    "[--record DIR] [--seed S] [--safety FILE] [--no-tags] [--occlude-tags-at K] [--json]": (
        "needs a trained bundle: a tiny `evovla train` first (~20 s)"
    ),
    "evovla deploy --checkpoint runs/evovla/final --task stack_reversed --finetune-steps N "
    "[--config FILE] [--demos DIR] [--out DIR] [--cache DIR]": (
        "a trained bundle, then demos, dictionary, evaluator, BC and PPO"
    ),
    "evovla deploy --checkpoint runs/evovla/final --task stack --occlude-tags-at 40": (
        "needs a trained bundle: a tiny `evovla train` first (~20 s)"
    ),
    "python bench/stage_discovery.py --root demos --episodes 50 [--json out.json]": (
        "a benchmark: collects, discovers and measures three tasks in two pacings (~30 s)"
    ),
}

#: positional placeholders of synopsis lines, and what stands for them here
PLACEHOLDERS = {"FILE": "stack.json"}

#: option values per command (by the first words of the argv): each replaces the documented
#: value, or is added when the command has none (the default would be the full size)
SCALES: dict[tuple[str, ...], dict[str, str]] = {
    ("evovla", "eval"): {"--episodes": "1"},
    ("evovla", "demos", "collect"): {"--episodes": "2", "--image-size": "32"},
    ("evovla", "calibrate"): {"--epochs": "1"},
    ("evovla", "deploy"): {"--episodes": "1"},
    ("python", "examples/robosuite_lift.py"): {"--steps": "40"},  # the scripts' minimum
    ("python", "examples/gymnasium_pusher.py"): {"--steps": "40"},
    ("python", "bench/env_throughput.py"): {"--steps": "20"},
    ("python", "bench/stage_discovery.py"): {"--episodes": "1"},
    ("python", "examples/pusher_any_env.py"): {
        "--episodes": "3", "--steps": "32", "--seeds": "1", "--n-envs": "1",
        "--eval-every": "32", "--eval-episodes": "1", "--epochs": "1", "--n-steps": "32",
        "--min-steps": "0",
    },
}  # fmt: skip
#: what ``evovla train --env`` runs get on top: one env, one 32-step rollout, one episode
ENV_TRAIN = [
    "--total-steps", "32", "--set", "n_envs=1", "--set", "ppo.n_steps=32",
    "--set", "ppo.batch_size=32", "--set", "eval_episodes=1",
]  # fmt: skip
#: the gym env of the any-env commands (docs/any_env.md) and its shipped inputs' names
ENV_ID, ENV_INPUTS = "EvoVLA/SparsePusher-v0", "pusher"
#: what deploy's unseen-task protocol (``--finetune-steps``) gets on top: the tiny config
FINETUNE = {"--finetune-steps": "32", "--config": "tiny.json", "--cache": "cache"}
#: image side of the demos made as inputs; what ``demos collect`` is scaled to
DEMO_IMAGE_SIZE, DEMO_EPISODES = 32, 2


@dataclass(frozen=True)
class Command:
    """One documented command: where it is and its words (comments and ``\\`` joins removed)."""

    doc: str
    line: int
    tokens: tuple[str, ...]

    @property
    def text(self) -> str:
        return " ".join(self.tokens)


def extract(path: Path) -> list[list[Command]]:
    """The commands of each ```bash block of ``path``, one list per block."""
    blocks: list[list[Command]] = []
    lines = path.read_text().splitlines()
    i = 0
    while i < len(lines):
        if lines[i].strip() != "```bash":
            i += 1
            continue
        block: list[Command] = []
        i += 1
        while i < len(lines) and not lines[i].strip().startswith("```"):
            start, text = i + 1, lines[i]
            while text.rstrip().endswith("\\") and i + 1 < len(lines):
                i += 1
                text = text.rstrip()[:-1] + " " + lines[i]
            tokens = shlex.split(text, comments=True)
            if tokens:
                block.append(Command(path.relative_to(REPO).as_posix(), start, tuple(tokens)))
            i += 1
        blocks.append(block)
        i += 1
    return blocks


def documented_commands() -> list[Command]:
    """Every command of every doc, first occurrence of each text only."""
    seen, out = set(), []
    for doc in DOCS:
        for block in extract(doc):
            for command in block:
                if command.text not in seen:
                    seen.add(command.text)
                    out.append(command)
    return out


def _is_placeholder(token: str) -> bool:
    return token == "..." or re.fullmatch(r"[A-Z][A-Z_]*", token) is not None


def _optional_groups(tokens: list[str]) -> list[str]:
    """Keep ``[--json]``-like groups (no placeholder), drop ``[--record DIR]``-like ones."""
    out: list[str] = []
    i = 0
    while i < len(tokens):
        if not tokens[i].startswith("["):
            out.append(tokens[i])
            i += 1
            continue
        group = []
        while True:
            group.append(tokens[i])
            i += 1
            if group[-1].endswith("]") or i == len(tokens):
                break
        words = " ".join(group)[1:-1].split()
        if not any(_is_placeholder(w) for w in words):
            out.extend(words)
    return out


def _set_option(tokens: list[str], option: str, value: str) -> None:
    if option in tokens:
        tokens[tokens.index(option) + 1] = value
    else:
        tokens.extend([option, value])


def _prefix(tokens: list[str]) -> tuple[str, ...]:
    for n in (3, 2):
        if tuple(tokens[:n]) in SCALES:
            return tuple(tokens[:n])
    return ()


def scale(tokens) -> list[str]:
    """The documented command ``tokens`` at test scale (same paths, smaller sizes).

    Raises:
        ValueError: a placeholder is left that no rule stands in for.
    """
    argv = [PLACEHOLDERS.get(t, t) for t in _optional_groups(list(tokens))]
    if argv[0] == "python3":  # the same interpreter either way: this test's
        argv[0] = "python"
    for option, value in SCALES.get(_prefix(argv), {}).items():
        _set_option(argv, option, value)
    if argv[:2] == ["evovla", "train"] and "--env" in argv:
        argv = [*argv, *ENV_TRAIN]
    if argv[:2] == ["evovla", "deploy"] and "--finetune-steps" in argv:
        for option, value in FINETUNE.items():
            _set_option(argv, option, value)
    left = [t for t in argv if _is_placeholder(t)]
    if left:
        raise ValueError(
            f"placeholder(s) {left} in {' '.join(tokens)!r}: add a rule to PLACEHOLDERS or "
            "SCALES in tests/test_docs_commands.py, or the command to SKIP with the reason"
        )
    return argv


def _option(argv: list[str], name: str) -> str | None:
    return argv[argv.index(name) + 1] if name in argv[:-1] else None


class Inputs:
    """The inputs documented commands read, made once per module at the small scale."""

    def __init__(self, root: Path):
        self.root = root

    def demos(self, task: str) -> Path:
        from rich.console import Console

        from evovla_sb3.data.collect import collect_demos

        folder = self.root / "demos" / task
        if not folder.exists():
            collect_demos(
                task,
                DEMO_EPISODES,
                folder,
                image_size=DEMO_IMAGE_SIZE,
                console=Console(stderr=True, quiet=True),
            )
        return folder

    def dictionary(self, task: str) -> Path:
        from evovla_sb3.stages.pipeline import discover_folder

        path = self.root / "dictionaries" / f"{task}.json"
        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            discover_folder(task, self.demos(task)).save(path)
        return path

    def env_demos(self) -> Path:
        from rich.console import Console

        from evovla_sb3.data.env_demos import collect_env_demos

        folder = self.root / "env_demos"
        if not folder.exists():
            console = Console(stderr=True, quiet=True)
            collect_env_demos(ENV_ID, 3, folder, image_size=DEMO_IMAGE_SIZE, console=console)
        return folder

    def env_dictionary(self) -> Path:
        from evovla_sb3.stages.pipeline import discover_env_folder

        path = self.root / "env_dictionary.json"
        if not path.exists():
            discover_env_folder(self.env_demos()).save(path)
        return path

    def env_evaluator(self) -> Path:
        from evovla_sb3.data.env_demos import load_env_demos
        from evovla_sb3.rewards.calibration import CalibrationConfig
        from evovla_sb3.rewards.env_calibration import calibrate_env
        from evovla_sb3.stages.dictionary import load_dictionary

        path = self.root / "env_evaluator.pt"
        if not path.exists():
            demos, dictionary = (
                load_env_demos(self.env_demos()),
                load_dictionary(self.env_dictionary()),
            )
            calibrate_env(demos, dictionary, CalibrationConfig(epochs=1), min_steps=0)[0].save(path)
        return path

    def tiny_config(self) -> Path:
        from conftest import TINY_TRAIN

        path = self.root / "tiny.json"
        path.write_text(json.dumps(TINY_TRAIN))
        return path

    def bundle(self) -> Path:
        from evovla_sb3.cli import app

        run = self.root / "run"
        if not (run / "final").exists():
            args = ["train", "--config", str(self.tiny_config()), "--out", str(run)]
            result = CliRunner().invoke(app, [*args, "--cache", str(self.root / "cache")])
            assert result.exit_code == 0, result.output
        return run / "final"

    def provide(self, argv: list[str], cwd: Path) -> None:
        """Put what ``argv`` reads (and does not make) at its relative paths under ``cwd``."""
        if argv[0] != "evovla":
            return
        task = _option(argv, "--task") or "stack"
        wanted = {"--demos": self.demos, "--dictionary": self.dictionary}
        if "--env" in argv or ENV_INPUTS in (_option(argv, "--demos") or ""):
            wanted = {
                "--demos": lambda _: self.env_demos(),
                "--dictionary": lambda _: self.env_dictionary(),
                "--evaluator": lambda _: self.env_evaluator(),
            }
        if argv[1:3] == ["stages", "check"]:
            name = Path(argv[3]).stem
            self._copy(self.dictionary(name if name in _tasks() else "stack"), cwd / argv[3])
        if argv[1:3] == ["demos", "verify"] and not (cwd / argv[3]).exists():
            self._copy(self.demos(task), cwd / argv[3])  # its folder is positional
        for option, make in wanted.items():
            value = _option(argv, option)
            if value is not None and not (cwd / value).exists():
                self._copy(make(task), cwd / value)
        checkpoint = _option(argv, "--checkpoint")
        if checkpoint is not None and not (cwd / checkpoint).exists():
            self._copy(self.bundle(), cwd / checkpoint)
        config = _option(argv, "--config")
        if config == FINETUNE["--config"]:
            self._copy(self.tiny_config(), cwd / config)

    @staticmethod
    def _copy(src: Path, dst: Path) -> None:
        dst.parent.mkdir(parents=True, exist_ok=True)
        if src.is_dir():
            shutil.copytree(src, dst)
        else:
            shutil.copyfile(src, dst)


def _tasks() -> tuple[str, ...]:
    from evovla_sb3.envs import TASKS

    return tuple(TASKS)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> Inputs:
    return Inputs(tmp_path_factory.mktemp("doc-inputs"))


def run(argv: list[str], cwd: Path) -> tuple[int, str]:
    """Run ``argv`` in ``cwd`` (already the working directory); (exit code, output)."""
    if argv[0] == "evovla":
        from evovla_sb3.cli import app

        result = CliRunner().invoke(app, argv[1:])
        output = result.output
        if result.exc_info is not None and not isinstance(result.exception, SystemExit):
            import traceback

            output += "".join(traceback.format_exception(*result.exc_info))
        return result.exit_code, output
    if argv[0] == "python":
        script = REPO / argv[1]
        argv = [sys.executable, str(script) if script.is_file() else argv[1], *argv[2:]]
    proc = subprocess.run(
        argv, cwd=cwd, capture_output=True, text=True, timeout=SCRIPT_TIMEOUT_S, check=False
    )
    return proc.returncode, proc.stdout + proc.stderr


def _params():
    for command in documented_commands():
        marks = []
        if command.text in SKIP:
            marks.append(pytest.mark.skip(reason=SKIP[command.text]))
        elif command.text in SLOW:
            marks.append(pytest.mark.slow)
        yield pytest.param(command, id=f"{command.doc}:{command.line}", marks=marks)


@pytest.mark.parametrize("command", list(_params()))
def test_documented_command_runs(command, inputs, tmp_path, monkeypatch):
    argv = scale(command.tokens)
    inputs.provide(argv, tmp_path)
    monkeypatch.chdir(tmp_path)
    code, output = run(argv, tmp_path)
    where = f"{command.doc}:{command.line}: {' '.join(argv)}"
    assert code == 0, f"{where} exited {code}\n{output[-6000:]}"
    if argv[0] == "evovla":  # what it writes is where the relative path says
        for option in ("--out", "--video", "--record"):
            value = _option(argv, option)
            if value is not None:
                assert (tmp_path / value).exists(), f"{where}: nothing at {option} {value}"


# -- the lists and the helper -----------------------------------------------------------------


def test_every_bash_block_holds_commands():
    for doc in DOCS:
        for k, block in enumerate(extract(doc)):
            assert block, f"{doc.name}: ```bash block {k} holds no command"
    texts = {c.text for c in documented_commands()}
    assert "evovla demos collect --task stack --episodes 50 --out demos/stack" in texts


def test_skip_and_slow_lists_name_documented_commands():
    """A stale entry (the doc changed) fails here, and the changed command then runs."""
    texts = {c.text for c in documented_commands()}
    assert not set(SKIP) & set(SLOW)
    for name, listed in (("SKIP", SKIP), ("SLOW", SLOW)):
        stale = sorted(set(listed) - texts)
        assert not stale, f"{name} names commands no doc holds: {stale}"


def test_every_runnable_command_scales():
    """No placeholder left; the default run keeps the data chain and the evals."""
    default = []
    for command in documented_commands():
        if command.text not in SKIP:
            scale(command.tokens)
            if command.text not in SLOW:
                default.append(command.tokens[:3])
    for head in (
        ("evovla", "demos", "collect"),
        ("evovla", "demos", "stats"),
        ("evovla", "demos", "verify"),
        ("evovla", "stages", "discover"),
        ("evovla", "stages", "check"),
        ("evovla", "stages", "recall"),
        ("evovla", "eval", "--task"),
        ("evovla", "calibrate", "--task"),
    ):
        assert head in default, head


def test_scale_rewrites_sizes_only():
    collect = "evovla demos collect --task stack --episodes 50 --out demos/stack".split()
    assert scale(collect) == [
        *"evovla demos collect --task stack --episodes 2 --out demos/stack".split(),
        *["--image-size", "32"],
    ]
    assert scale("evovla stages check FILE [--json]".split()) == [
        *"evovla stages check stack.json --json".split()
    ]
    synopsis = "python bench/env_throughput.py --steps 2000 [--json out.json] [--tasks stack ...]"
    assert (
        scale(synopsis.split())
        == "python bench/env_throughput.py --steps 20 --json out.json".split()
    )
    finetune = "evovla deploy --checkpoint c --task stack_reversed --finetune-steps N [--out DIR]"
    assert scale(finetune.split()) == [
        *"evovla deploy --checkpoint c --task stack_reversed --finetune-steps 32".split(),
        *"--episodes 1 --config tiny.json --cache cache".split(),
    ]
    with pytest.raises(ValueError, match="placeholder"):
        scale("evovla stages recall --dictionary DICT".split())
