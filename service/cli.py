"""The ``hilserve`` command line. Each command only wires library functions together."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

os.environ.setdefault("HF_HUB_OFFLINE", "1")

app = typer.Typer(
    help="hilserve: human-in-the-loop sample-efficient RL as a service.", no_args_is_help=True
)
demos_app = typer.Typer(help="Scripted demonstrations as LeRobot datasets.", no_args_is_help=True)
app.add_typer(demos_app, name="demos")
console = Console()


def _fail(msg: str) -> None:
    console.print(f"[red]error:[/red] {msg}")
    raise typer.Exit(2)


@app.command()
def tasks() -> None:
    """List the registered tasks and their specs."""
    from robot_io.tasks import TASKS

    table = Table("task", "robosuite env", "obs dim", "action dim", "horizon", "Hz")
    for spec in TASKS.values():
        table.add_row(
            spec.name,
            spec.env_name,
            str(spec.obs_dim),
            str(spec.action_dim),
            str(spec.horizon),
            f"{spec.control_freq:g}",
        )
    console.print(table)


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
        _fail(f"--reward must be sparse or dense, got {reward!r}")
    bar = tqdm(total=episodes, desc=f"recording {task}", unit="ep")

    def progress(kept: int, attempts: int) -> None:
        bar.n = kept
        bar.set_postfix(attempts=attempts, refresh=False)
        bar.refresh()

    try:
        rep = record_demos(
            task, episodes, out, noise=noise, seed=seed, reward=reward, cameras=tuple(cameras or ()),
            keep_failures=keep_failures, overwrite=overwrite, progress=progress,
        )  # fmt: skip
    except (UnknownTaskError, FileExistsError, RuntimeError) as e:
        bar.close()
        _fail(str(e).strip("'\""))
    bar.close()
    console.print(
        f"wrote [bold]{rep.episodes}[/bold] episodes ({rep.frames} frames) to {rep.path}; "
        f"expert success {rep.success_rate:.0%} over {rep.attempts} attempts"
    )


@app.command()
def train(
    task: Annotated[str, typer.Option(help="Registered task name.")] = "lift",
    demos: Annotated[
        list[Path] | None, typer.Option(help="LeRobot dataset root (repeatable).")
    ] = None,
    steps: Annotated[
        int, typer.Option(min=1, help="Env steps (sac) or gradient steps (bc).")
    ] = 30_000,
    algo: Annotated[str, typer.Option(help="sac or bc.")] = "sac",
    out: Annotated[Path, typer.Option(help="Run directory.")] = Path("runs/lift"),
    seed: Annotated[int, typer.Option()] = 0,
    eval_every: Annotated[int, typer.Option(min=0, help="Steps between evaluations.")] = 2_500,
    eval_episodes: Annotated[int, typer.Option(min=1)] = 20,
    final_eval_episodes: Annotated[int, typer.Option(min=1)] = 50,
    reward: Annotated[str, typer.Option(help="sparse or dense.")] = "sparse",
    utd: Annotated[int, typer.Option(min=1, help="Critic updates per env step.")] = 1,
    config: Annotated[
        Path | None, typer.Option(help="JSON file of SACConfig/TrainConfig overrides.")
    ] = None,
) -> None:
    """Train a policy in one process (env and learner together), with periodic evaluation."""
    from demos.dataset import DatasetMismatchError
    from learners.bc import BCConfig
    from learners.sac import SACConfig
    from learners.trainer import TrainConfig
    from learners.trainer import train as run_train
    from robot_io.tasks import UnknownTaskError, get_task

    try:
        get_task(task)
    except UnknownTaskError as e:
        _fail(str(e).strip("'\""))
    if algo not in ("sac", "bc"):
        _fail(f"--algo must be sac or bc, got {algo!r}")
    if algo == "bc" and not demos:
        _fail("--algo bc needs --demos")
    overrides = json.loads(config.read_text()) if config else {}
    sac_cfg = SACConfig.from_dict({"utd_ratio": utd, **overrides.pop("sac", {})})
    bc_cfg = BCConfig(**{"steps": steps, **overrides.pop("bc", {})})
    cfg = TrainConfig(
        task=task, algo=algo, demos=[str(d) for d in demos or []], steps=steps, seed=seed,
        reward=reward, eval_every=eval_every, eval_episodes=eval_episodes,
        final_eval_episodes=final_eval_episodes, sac=sac_cfg, bc=bc_cfg, **overrides,
    )  # fmt: skip
    try:
        summary = run_train(cfg, out)
    except DatasetMismatchError as e:
        _fail(str(e))
    ev = summary["final_eval"]
    table = Table("run", "algo", "success", "return", "cycle time (s)", "steps to 90%", "wall (s)")
    cycle = f"{ev['cycle_time_s']:.2f}" if ev["cycle_time_s"] is not None else "-"
    table.add_row(
        str(out), algo, f"{ev['success_rate']:.0%} of {ev['episodes']}", f"{ev['mean_return']:.2f}", cycle,
        str(summary.get("steps_to_90") or "-"), f"{summary['wall_s']:.0f}",
    )  # fmt: skip
    console.print(table)
    console.print(
        f"metrics: {out / 'metrics.jsonl'}  curve: {out / 'learning_curve.png'}  policy: {out / 'policy'}"
    )


@app.command("eval")
def evaluate_cmd(
    policy: Annotated[Path, typer.Argument(help="Exported policy directory (run/policy).")],
    episodes: Annotated[int, typer.Option(min=1)] = 50,
    task: Annotated[str | None, typer.Option(help="Task (default: the policy's own).")] = None,
) -> None:
    """Evaluate an exported policy deterministically."""
    from learners.checkpoint import load_actor
    from learners.trainer import evaluate
    from robot_io.tasks import get_task, make_env

    actor, meta = load_actor(policy)
    spec = get_task(task or meta["task"]["name"])
    if actor.obs_dim != spec.obs_dim or actor.action_dim != spec.action_dim:
        _fail(
            f"policy is for obs {actor.obs_dim}/action {actor.action_dim}; {spec.name} has {spec.obs_dim}/{spec.action_dim}"
        )
    env = make_env(spec)
    res = evaluate(actor, env, episodes)
    console.print_json(json.dumps(res.to_dict()))


if __name__ == "__main__":
    app()
