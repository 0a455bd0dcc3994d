"""Commands for a user's own machine: the tasks, demos, single-process training, evaluation."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from service.cli.common import CONFIG_HELP, app, console, dash, fail, job_config

demos_app = typer.Typer(help="Scripted demonstrations as LeRobot datasets.", no_args_is_help=True)
app.add_typer(demos_app, name="demos")


@app.command()
def tasks() -> None:
    """List the registered tasks and their specs."""
    from rich.table import Column

    from robot_io.tasks import TASKS

    table = Table("backend", "env", "obs dim", "actions", "horizon", "Hz")
    table.columns.insert(0, Column("task", no_wrap=True))
    table.columns[2].overflow = "fold"
    for spec in TASKS.values():
        actions = f"{spec.discrete} (index)" if spec.discrete else str(spec.action_dim)
        table.add_row(
            spec.name, spec.backend, spec.env_name, str(spec.obs_dim), actions,
            str(spec.horizon), f"{spec.control_freq:g}",
        )  # fmt: skip
    console.print(table)
    console.print("and gym:<gymnasium env id> for any other gymnasium env (`hilserve robot`)")


@demos_app.command("record")
def demos_record(
    task: Annotated[str, typer.Option(help="Registered task name.")] = "lift",
    episodes: Annotated[int, typer.Option(min=1, help="Successful episodes to keep.")] = 20,
    out: Annotated[Path, typer.Option(help="Dataset root to create.")] = Path("data/demos/lift"),
    noise: Annotated[
        float, typer.Option(min=0.0, help="Std of Gaussian noise on the arm actions.")
    ] = 0.1,
    seed: Annotated[int, typer.Option(help="First episode seed.")] = 0,
    reward: Annotated[
        str, typer.Option(help="sparse or dense (written to next.reward).")
    ] = "sparse",
    mistakes: Annotated[
        float,
        typer.Option(
            min=0.0,
            max=1.0,
            help="Share of episodes with a premature grasp the expert recovers from.",
        ),
    ] = 0.0,
    cameras: Annotated[
        list[str] | None, typer.Option("--camera", help="Also store this camera's images.")
    ] = None,
    keep_failures: Annotated[
        bool, typer.Option(help="Keep episodes where the expert failed.")
    ] = False,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing dataset.")] = False,
) -> None:
    """Record scripted-expert demonstrations as a LeRobot v3.0 dataset."""
    from tqdm import tqdm

    from demos.dataset import record_demos
    from robot_io.tasks import UnknownTaskError

    if reward not in ("sparse", "dense"):
        fail(f"--reward must be sparse or dense, got {reward!r}")
    bar = tqdm(total=episodes, desc=f"recording {task}", unit="ep")

    def progress(kept: int, attempts: int) -> None:
        bar.n = kept
        bar.set_postfix(attempts=attempts, refresh=False)
        bar.refresh()

    try:
        rep = record_demos(
            task, episodes, out, noise=noise, seed=seed, reward=reward, mistakes=mistakes,
            cameras=tuple(cameras or ()),
            keep_failures=keep_failures, overwrite=overwrite, progress=progress,
        )  # fmt: skip
    except (UnknownTaskError, FileExistsError, RuntimeError) as e:
        bar.close()
        fail(str(e).strip("'\""))
    bar.close()
    console.print(
        f"wrote [bold]{rep.episodes}[/bold] episodes ({rep.frames} frames) to {rep.path}; "
        f"expert success {rep.success_rate:.0%} over {rep.attempts} attempts"
    )


@app.command()
def train(
    task: Annotated[str | None, typer.Option(help="Registered task name (lift).")] = None,
    demos: Annotated[
        list[Path] | None, typer.Option(help="LeRobot dataset root (repeatable).")
    ] = None,
    steps: Annotated[
        int | None,
        typer.Option(min=1, help="Env steps (sac, ppo, a2c) or gradient steps (bc) (30000)."),
    ] = None,
    algo: Annotated[str | None, typer.Option(help="sac, bc, ppo or a2c (sac).")] = None,
    out: Annotated[Path, typer.Option(help="Run directory.")] = Path("runs/lift"),
    seed: Annotated[int | None, typer.Option(help="(0)")] = None,
    eval_every: Annotated[
        int | None, typer.Option(min=0, help="Steps between evaluations (2500).")
    ] = None,
    eval_episodes: Annotated[int | None, typer.Option(min=0, help="(20)")] = None,
    final_eval_episodes: Annotated[int | None, typer.Option(min=0, help="(50)")] = None,
    reward: Annotated[str | None, typer.Option(help="sparse or dense (sparse).")] = None,
    utd: Annotated[int | None, typer.Option(min=1, help="Critic updates per env step (1).")] = None,
    bc_init_steps: Annotated[
        int | None,
        typer.Option(min=0, help="ppo, a2c: behaviour cloning steps on --demos first (0)."),
    ] = None,
    config: Annotated[Path | None, typer.Option(help=CONFIG_HELP)] = None,
) -> None:
    """Train a policy in one process (env and learner together), with periodic evaluation."""
    from demos.dataset import DatasetMismatchError
    from learners.trainer import train as run_train

    for d in demos or []:
        if not d.exists():
            fail(f"--demos {d}: no such directory")
    cfg = job_config(
        config, task=task, datasets=[str(d) for d in demos] if demos else None, steps=steps,
        seed=seed, reward=reward, **{"learner.algo": algo, "eval.every": eval_every,
        "eval.episodes": eval_episodes, "eval.final_episodes": final_eval_episodes,
        "learner.utd_ratio": utd, "learner.bc_init_steps": bc_init_steps},
    )  # fmt: skip
    if cfg.learner.algo == "bc" and not cfg.datasets:
        fail("learner.algo bc needs demonstrations (--demos)")
    try:
        summary = run_train(cfg, out)
    except DatasetMismatchError as e:
        fail(str(e))
    ev = summary["final_eval"] or {}
    table = Table("run", "algo", "success", "return", "cycle time (s)", "steps to 90%", "wall (s)")
    cycle = ev.get("cycle_time_s")
    table.add_row(
        str(out), cfg.learner.algo,
        f"{ev['success_rate']:.0%} of {ev['episodes']}" if ev else "-",
        f"{ev['mean_return']:.2f}" if ev else "-", "-" if cycle is None else f"{cycle:.2f}",
        dash(summary.get("steps_to_90")), f"{summary['wall_s']:.0f}",
    )  # fmt: skip
    console.print(table)
    console.print(
        f"metrics: {out / 'metrics.jsonl'}  curve: {out / 'learning_curve.png'}  "
        f"policy: {out / 'policy'}"
    )


@app.command("eval")
def evaluate_cmd(
    policy: Annotated[Path, typer.Argument(help="Exported policy directory (run/policy).")],
    episodes: Annotated[int, typer.Option(min=1)] = 50,
    task: Annotated[str | None, typer.Option(help="Task (default: the policy's own).")] = None,
    seed_base: Annotated[
        int | None,
        typer.Option(
            min=0,
            help="First episode seed (default: the seeds training evaluates on; pick another "
            "to re-check a policy_best/ that those evaluations selected).",
        ),
    ] = None,
) -> None:
    """Evaluate an exported policy deterministically."""
    from learners.checkpoint import load_actor
    from learners.evaluation import evaluate
    from robot_io.tasks import EVAL_SEED_BASE, UnknownTaskError, get_task, make_env

    actor, meta = load_actor(policy)
    try:
        spec = get_task(task or meta["task"]["name"])
    except UnknownTaskError as e:
        fail(str(e).strip("'\""))
    if actor.obs_dim != spec.obs_dim or actor.action_dim != spec.action_dim:
        fail(
            f"policy is for obs {actor.obs_dim}/action {actor.action_dim}; "
            f"{spec.name} has {spec.obs_dim}/{spec.action_dim}"
        )
    env = make_env(spec)
    res = evaluate(actor, env, episodes, EVAL_SEED_BASE if seed_base is None else seed_base)
    console.print_json(json.dumps(res.to_dict()))
