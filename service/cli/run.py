"""``hilserve run``: one whole job on this machine, without the service."""

from __future__ import annotations

import signal
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from service.cli.common import CONFIG_HELP, app, console, dash, fail, job_config


@app.command()
def run(
    task: Annotated[str | None, typer.Option(help="Registered task name (lift).")] = None,
    demos: Annotated[
        list[Path] | None, typer.Option(help="LeRobot dataset root (repeatable).")
    ] = None,
    steps: Annotated[
        int | None, typer.Option(min=1, help="Training env steps, every robot's (30000).")
    ] = None,
    robots: Annotated[
        int | None, typer.Option(min=1, max=8, help="Robots, each with its actor (1).")
    ] = None,
    local_robots: Annotated[
        int | None,
        typer.Option(min=0, help="Robots started here; the others join from elsewhere (all)."),
    ] = None,
    out: Annotated[Path, typer.Option(help="Run directory.")] = Path("runs/lift-link"),
    job: Annotated[str | None, typer.Option(help="Job id (default: generated).")] = None,
    seed: Annotated[int | None, typer.Option(help="(0)")] = None,
    eval_every: Annotated[int | None, typer.Option(min=0, help="(2500)")] = None,
    eval_episodes: Annotated[int | None, typer.Option(min=0, help="(20)")] = None,
    final_eval_episodes: Annotated[int | None, typer.Option(min=0, help="(50)")] = None,
    reward: Annotated[str | None, typer.Option(help="sparse or dense (sparse).")] = None,
    pacing: Annotated[str | None, typer.Option(help="lockstep or realtime (lockstep).")] = None,
    interventions: Annotated[
        str | None,
        typer.Option(help="none, or scripted: a simulated human supervises the robot (none)."),
    ] = None,
    port: Annotated[int | None, typer.Option(help="Router port (default: a free one).")] = None,
    host: Annotated[
        str,
        typer.Option(help="Router address; 0.0.0.0 (or this host's) lets robots elsewhere in."),
    ] = "127.0.0.1",
    max_restarts: Annotated[
        int,
        typer.Option(
            min=0,
            help="Restarts of a crashed or hung process, per robot and for "
            "the learner and recorder, as `hilserve serve` (3).",
        ),
    ] = 3,
    config: Annotated[Path | None, typer.Option(help=CONFIG_HELP)] = None,
    resume: Annotated[
        bool, typer.Option(help="Continue the job in --out from its last checkpoint.")
    ] = False,
) -> None:
    """Run a whole job on this machine: router + robot, actor, learner, recorder processes."""
    from service.runner import new_job_id

    if resume:
        if not (out / "job.json").exists():
            fail(f"--resume: {out} holds no job.json")
        job_id = (out / "job_id").read_text().strip() if (out / "job_id").exists() else out.name
        _run_job(job_id, job_config(out / "job.json"), out, port, host, max_restarts)
        return
    if (out / "checkpoints").exists() or (out / "job.json").exists():
        fail(f"{out} already holds a run; pass --resume to continue it or choose another --out")
    for d in demos or []:
        if not d.exists():
            fail(f"--demos {d}: no such directory")
    cfg = job_config(
        config, task=task, datasets=[str(d) for d in demos] if demos else None, steps=steps,
        seed=seed, reward=reward, pacing=pacing, interventions=interventions,
        num_actors=robots, local_robots=local_robots,
        **{"eval.every": eval_every, "eval.episodes": eval_episodes,
           "eval.final_episodes": final_eval_episodes},
    )  # fmt: skip
    _run_job(job or new_job_id(), cfg, out, port, host, max_restarts)


def _run_job(job_id: str, cfg, out: Path, port: int | None, host: str, max_restarts: int) -> None:
    from service.runner import JobRunner

    try:
        runner = JobRunner(job_id, cfg, out, port=port, host=host, max_restarts=max_restarts)
    except ValueError as e:
        fail(str(e))
    # SIGTERM (kill, docker stop, systemd, a harness's time bound) stops the job as Ctrl-C
    # does: processes stopped, summary written. SIGINT alone is not enough: a job started
    # in the background of a non-interactive shell inherits SIGINT ignored.
    signal.signal(signal.SIGTERM, lambda *_: runner.cancel.set())
    result = runner.run()
    ev = result.summary.get("final_eval") or {}
    table = Table("job", "result", "final success", "steps to 90%", "lost", "wall (s)")
    table.add_row(
        job_id, "ok" if result.ok else f"failed: {result.reason}",
        f"{ev['success_rate']:.0%} of {ev['episodes']}" if ev else "-",
        dash(result.summary.get("steps_to_90")), str(result.summary.get("lost_transitions")),
        f"{result.summary['wall_s']:.0f}",
    )  # fmt: skip
    console.print(table)
    if cfg.num_actors > 1:
        from service.robots import robot_line

        for row in result.summary.get("robots", []):
            console.print(robot_line(row))
    console.print(f"run dir: {out}  (metrics.jsonl, logs/*.mcap, checkpoints/, summary.json)")
    if not result.ok:
        raise typer.Exit(1)
