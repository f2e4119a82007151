"""``evovla train --env ID``: SB3 PPO on any gymnasium env, shaped or not (the any-env path)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from evovla_sb3.cli.output import fail
from evovla_sb3.errors import EvoVLAError
from evovla_sb3.settings import apply_overrides


def build_env_config(
    env_id: str,
    config_file: Path | None,
    dictionary: Path | None,
    evaluator: Path | None,
    shaped: bool | None,
    total_steps: int | None,
    seed: int | None,
    overrides: list[str] | None,
):
    """The any-env run's config: the file's (or the defaults), the flags, then ``--set``."""
    from evovla_sb3.loading import read_mapping
    from evovla_sb3.settings import ConfigError
    from evovla_sb3.training.env_training import EnvTrainConfig

    data = read_mapping(config_file, ConfigError, "config file") if config_file else {}
    flags = {
        "env_id": env_id,
        "dictionary": None if dictionary is None else str(dictionary),
        "evaluator": None if evaluator is None else str(evaluator),
        "shaped": shaped,
        "total_steps": total_steps,
        "seed": seed,
    }
    data.update({k: v for k, v in flags.items() if v is not None})
    if "shaped" not in data and (data.get("dictionary") is None or data.get("evaluator") is None):
        data["shaped"] = False  # no shaping inputs given: the env's own reward
    sources = [str(config_file)] if config_file else []
    sources.append("command-line flags")
    if overrides:
        sources.append("--set")
    return EnvTrainConfig.from_mapping(apply_overrides(data, overrides or ()), " + ".join(sources))


def _table(report: dict) -> Table:
    final = report["final"]
    kind = "shaped" if report["shaped"] else "unshaped"
    table = Table(title=f"evovla train --env {report['env_id']} ({kind})")
    table.add_column("figure")
    table.add_column("value", justify="right")
    hr = report["hallucination_rate"]
    rows = [
        ("steps", str(final["step"])),
        ("final SR", f"{final['success_rate']:.1%} of {final['episodes']} episodes"),
        ("final mean return (env reward)", f"{final['mean_return']:.3f}"),
        ("HR", report["hallucination_rate_note"] if math.isnan(hr) else f"{hr:.1%}"),
        ("time", f"{report['seconds']:.0f} s"),
    ]
    rows += [(k, f"{v:.4f}") for k, v in final.items() if k.startswith("final_")]
    for name, value in rows:
        table.add_row(name, value)
    return table


def run_env_training(cfg, out: Path, json_out: bool, print_config: bool) -> None:
    """Run (or print) the any-env config; exit codes as ``evovla train``'s."""
    from evovla_sb3.integrations.adapter import adapter_for
    from evovla_sb3.training.env_training import train_env

    console = Console(stderr=True)
    if print_config:
        typer.echo(json.dumps(cfg.to_dict(), indent=1))
        raise typer.Exit(0)
    try:
        adapter_for(cfg.env_id)
        for name in ("dictionary", "evaluator"):
            path = getattr(cfg, name)
            if cfg.shaped and not Path(path).is_file():
                raise EvoVLAError(f"--{name} {path}: no such file")
    except EvoVLAError as err:
        raise fail(console, err) from err
    try:
        report = train_env(cfg, out, console)
    except EvoVLAError as err:
        raise fail(console, err, 1) from err
    console.print(_table(report))
    console.print(f"report: {out / 'report.json'}; model: {out / 'model.zip'}")
    if json_out:
        keys = ("env_id", "shaped", "final", "hallucination_rate", "seconds")
        typer.echo(json.dumps({k: report[k] for k in keys} | {"out": str(out)}, default=str))
