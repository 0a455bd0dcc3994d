"""MCAP logs: replay onto the link, export to LeRobot, verify by re-simulation."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from robot_io import cpus
from service.cli.common import CONNECT_HELP, app, console, fail

logs_app = typer.Typer(help="MCAP logs: export to LeRobot, verify by re-simulation.")
app.add_typer(logs_app, name="logs")


def _progress(bar):
    """A ``progress(done, total)`` callback that moves the tqdm ``bar``."""

    def progress(done: int, total: int) -> None:
        bar.total = total
        bar.n = done
        bar.refresh()

    return progress


def _files(files: list[Path]) -> None:
    for f in files:
        if not f.is_file():
            fail(f"{f}: no such file")


@app.command()
def replay(
    files: Annotated[list[Path], typer.Argument(help="MCAP files (a job's logs).")],
    speed: Annotated[float, typer.Option(help="Playback speed (inf: as fast as possible).")] = 1.0,
    topics: Annotated[
        list[str] | None,
        typer.Option(help="Only topics matching this glob (relative to hil/<job>/; repeatable)."),
    ] = None,
    loop: Annotated[bool, typer.Option(help="Start again at the end, until Ctrl-C.")] = False,
    job: Annotated[
        str | None, typer.Option(help="Publish under hil/<job>/ instead of the recorded job.")
    ] = None,
    connect: Annotated[str, typer.Option(help=CONNECT_HELP)] = "tcp/127.0.0.1:7447",
) -> None:
    """Re-publish recorded messages on zenoh at their recorded timing (like `rosbag play`);
    a truncated log replays every complete chunk. Replaying into a running job's namespace
    sends it commands: use --job or --topics there."""
    from robot_io.replay import main

    _files(files)
    try:
        main(files, connect=connect, speed=speed, topics=topics or None, loop=loop, job=job)
    except ValueError as e:
        fail(str(e))


@logs_app.command("export")
def logs_export(
    files: Annotated[list[Path], typer.Argument(help="MCAP files of one job.")],
    to: Annotated[Path, typer.Option(help="Directory of the new LeRobot dataset.")],
    only: Annotated[
        str | None, typer.Option(help="interventions (each human run) or successes.")
    ] = None,
    task: Annotated[str | None, typer.Option(help="Default: the job spec in the log.")] = None,
    overwrite: Annotated[bool, typer.Option()] = False,
) -> None:
    """Write the recorded transitions as a LeRobot v3.0 dataset."""
    from tqdm import tqdm

    from demos.export import export_logs

    if only not in (None, "interventions", "successes"):
        fail(f"--only must be interventions or successes, not {only!r}")
    _files(files)
    bar = tqdm(unit="episode", desc="export")
    progress = _progress(bar)
    try:
        rep = export_logs(files, to, only=only, task=task, overwrite=overwrite, progress=progress)
    except (ValueError, FileExistsError) as e:
        fail(str(e))
    finally:
        bar.close()
    console.print(
        f"wrote {rep.path}: {rep.episodes} episodes, {rep.frames} frames "
        f"(of {rep.source_transitions} recorded transitions)"
        + (" [yellow](the log was truncated)[/yellow]" if rep.truncated_log else "")
    )


@logs_app.command("verify")
def logs_verify(
    files: Annotated[list[Path], typer.Argument(help="MCAP files of one job.")],
    task: Annotated[str | None, typer.Option(help="Default: the job spec in the log.")] = None,
    tolerance: Annotated[float, typer.Option(help="Deviation that counts as faithful.")] = 1e-4,
    workers: Annotated[
        int, typer.Option(min=0, help="Processes checking episodes side by side (0: one per core).")
    ] = 0,
) -> None:
    """Re-simulate every recorded episode from its seed and actions; report the largest
    deviation of the observations from the recording, per episode."""
    from tqdm import tqdm

    from robot_io.verify import verify_logs

    _files(files)
    bar = tqdm(unit="step", desc="verify", unit_scale=True)
    progress = _progress(bar)
    try:
        rep = verify_logs(
            files, task=task, workers=workers or len(cpus.available()), progress=progress
        )
    except ValueError as e:
        fail(str(e))
    finally:
        bar.close()
    t = Table("robot", "episode", "seed", "steps", "max |obs dev|", "at step", "flag diffs", "note")
    for e in rep.episodes:
        dev = "-" if e.max_obs_dev is None else f"{e.max_obs_dev:.2e}"
        t.add_row(str(e.robot), str(e.episode), str(e.seed), str(e.steps), dev,
                  str(e.worst_step), str(e.flag_mismatches), e.problem or "")  # fmt: skip
    console.print(t)
    worst = rep.max_dev
    bad = [e for e in rep.episodes if (e.max_obs_dev or 0) > tolerance or e.flag_mismatches]
    console.print(
        f"{len(rep.episodes)} episodes, largest deviation "
        f"{'-' if worst is None else f'{worst:.2e}'}"
        + (" [yellow](truncated log)[/yellow]" if rep.truncated else "")
    )
    if bad:
        console.print(f"[red]{len(bad)} episodes deviate by more than {tolerance:g}[/red]")
        raise typer.Exit(1)
