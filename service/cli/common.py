"""What every command group of ``hilserve`` shares: the app, the console, errors, and the
options that several commands take."""

from __future__ import annotations

import os
from pathlib import Path

import typer
from rich.console import Console

os.environ.setdefault("HF_HUB_OFFLINE", "1")
if os.environ.get("HILSERVE_DIE_WITH_PARENT"):  # a job's process: it ends with its runner
    from robot_io.liveness import die_with_parent

    die_with_parent()

app = typer.Typer(
    help="hilserve: human-in-the-loop sample-efficient RL as a service.", no_args_is_help=True
)
console = Console()

CONNECT_HELP = "Zenoh router endpoint (tcp/HOST:PORT)."
CPUS_HELP = (
    "Run this process's threads on these CPUs only (e.g. 0 or 0-2); `hilserve run` passes "
    "the cores it did not give to a robot's control loop."
)
CONFIG_HELP = (
    "A JobConfig JSON file (the body of POST /v1/jobs; see /docs). Options given on the "
    "command line set their fields over it; a misspelt key is refused by its path."
)


def fail(msg: str) -> None:
    console.print(f"[red]error:[/red] {msg}")
    raise typer.Exit(2)


def dash(value) -> str:
    """A table cell: "-" for a missing value (but 0 is a value: reached at the first eval)."""
    return "-" if value is None else str(value)


def place(cpus: str | None) -> None:
    """Restrict this process to ``--cpus`` before it opens zenoh (whose threads inherit)."""
    if cpus is None:
        return
    from robot_io import cpus as cpu_placement

    try:
        cpu_placement.restrict_process(cpu_placement.parse(cpus))
    except (ValueError, OSError) as e:
        fail(f"--cpus {cpus}: {e}")


def job_config(config: Path | None = None, **options):
    """The :class:`~learners.config.JobConfig` of ``--config`` (or the defaults), with every
    option that was given (not None) set over it; ``options`` are named by field path
    (``eval.every``). Exits with the error, naming each bad field, when it is not valid."""
    from learners.config import ConfigError, parse_config

    given = {k: v for k, v in options.items() if v is not None}
    try:
        return parse_config(config, **given)
    except ConfigError as e:
        fail(str(e))
