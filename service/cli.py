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


def _check_task(task: str) -> None:
    from robot_io.tasks import UnknownTaskError, get_task

    try:
        get_task(task)
    except UnknownTaskError as e:
        _fail(str(e).strip("'\""))


def _check_pacing(pacing: str) -> None:
    if pacing not in ("lockstep", "realtime"):
        _fail(f"--pacing must be lockstep or realtime, got {pacing!r}")


def _dash(value) -> str:
    """A table cell: "-" for a missing value (but 0 is a value: reached at the first eval)."""
    return "-" if value is None else str(value)


def _fail(msg: str) -> None:
    console.print(f"[red]error:[/red] {msg}")
    raise typer.Exit(2)


CPUS_HELP = (
    "Run this process's threads on these CPUs only (e.g. 0 or 0-2); `hilserve run` passes "
    "the cores it did not give to a robot's control loop."
)


def _place(cpus: str | None) -> None:
    """Restrict this process to ``--cpus`` before it opens zenoh (whose threads inherit)."""
    if cpus is None:
        return
    from robot_io import cpus as cpu_placement

    try:
        cpu_placement.restrict_process(cpu_placement.parse(cpus))
    except (ValueError, OSError) as e:
        _fail(f"--cpus {cpus}: {e}")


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
        _fail(f"--reward must be sparse or dense, got {reward!r}")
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
    from service.runner import known_keys

    _check_task(task)
    if algo not in ("sac", "bc"):
        _fail(f"--algo must be sac or bc, got {algo!r}")
    if algo == "bc" and not demos:
        _fail("--algo bc needs --demos")
    overrides = _read_config(config) if config else {}
    try:
        sac = known_keys(SACConfig, {"utd_ratio": utd, **overrides.pop("sac", {})}, "sac.")
        bc = known_keys(BCConfig, {"steps": steps, **overrides.pop("bc", {})}, "bc.")
        cfg = TrainConfig.from_dict(known_keys(TrainConfig, {
            "task": task, "algo": algo, "demos": [str(d) for d in demos or []], "steps": steps,
            "seed": seed, "reward": reward, "eval_every": eval_every, "eval_episodes": eval_episodes,
            "final_eval_episodes": final_eval_episodes, **overrides, "sac": sac, "bc": bc,
        }))  # fmt: skip
    except (TypeError, ValueError) as e:
        _fail(f"--config: {e}")
    try:
        summary = run_train(cfg, out)
    except DatasetMismatchError as e:
        _fail(str(e))
    ev = summary["final_eval"]
    table = Table("run", "algo", "success", "return", "cycle time (s)", "steps to 90%", "wall (s)")
    cycle = f"{ev['cycle_time_s']:.2f}" if ev["cycle_time_s"] is not None else "-"
    table.add_row(
        str(out), algo, f"{ev['success_rate']:.0%} of {ev['episodes']}", f"{ev['mean_return']:.2f}", cycle,
        _dash(summary.get("steps_to_90")), f"{summary['wall_s']:.0f}",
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
    from learners.trainer import evaluate
    from robot_io.tasks import EVAL_SEED_BASE, get_task, make_env

    actor, meta = load_actor(policy)
    spec = get_task(task or meta["task"]["name"])
    if actor.obs_dim != spec.obs_dim or actor.action_dim != spec.action_dim:
        _fail(
            f"policy is for obs {actor.obs_dim}/action {actor.action_dim}; {spec.name} has {spec.obs_dim}/{spec.action_dim}"
        )
    env = make_env(spec)
    res = evaluate(actor, env, episodes, EVAL_SEED_BASE if seed_base is None else seed_base)
    console.print_json(json.dumps(res.to_dict()))


CONNECT_HELP = "Zenoh router endpoint (tcp/HOST:PORT)."
PEER_HELP = (
    "Open a zenoh peer session (router on this machine): robot and actor talk directly, "
    "one hop instead of two."
)


@app.command()
def robot(
    job: Annotated[str, typer.Option(help="Job id (the key namespace hil/<job>).")],
    connect: Annotated[str, typer.Option(help=CONNECT_HELP)] = "tcp/127.0.0.1:7447",
    task: Annotated[str, typer.Option(help="Registered task name.")] = "lift",
    index: Annotated[int, typer.Option(min=0, help="Robot index i in robot/<i>/...")] = 0,
    pacing: Annotated[str, typer.Option(help="lockstep or realtime.")] = "lockstep",
    reward: Annotated[str, typer.Option(help="sparse or dense.")] = "sparse",
    camera_hz: Annotated[
        float, typer.Option(min=0, help="Publish camera frames this often (0: off).")
    ] = 0.0,
    peer: Annotated[bool, typer.Option(help=PEER_HELP)] = False,
    cpu_latency_us: Annotated[
        int,
        typer.Option(
            min=-1,
            help="CPU wake-up latency to ask the kernel for while serving (Linux PM QoS; "
            "0: idle CPUs poll; -1: no request).",
        ),
    ] = 0,
    cpus: Annotated[str | None, typer.Option(help=CPUS_HELP)] = None,
    control_cpu: Annotated[
        int | None,
        typer.Option(
            min=0,
            help="Run the control loop alone on this CPU (its other threads keep --cpus).",
        ),
    ] = None,
) -> None:
    """Serve a simulated robot on the link (observations, commands, reset queries)."""
    from robot_io.robot import main

    _check_task(task)
    _check_pacing(pacing)
    if control_cpu is not None and control_cpu >= (os.cpu_count() or 1):
        _fail(f"--control-cpu {control_cpu}: this machine has CPUs 0-{(os.cpu_count() or 1) - 1}")
    _place(cpus)
    main(
        task, job, connect, index=index, pacing=pacing, reward=reward, camera_hz=camera_hz,
        peer=peer, cpu_latency_us=None if cpu_latency_us < 0 else cpu_latency_us,
        control_cpu=control_cpu,
    )  # fmt: skip


@app.command()
def actor(
    job: Annotated[str, typer.Option(help="Job id.")],
    spec: Annotated[Path, typer.Option(help="job.json written by `hilserve run`.")],
    connect: Annotated[str, typer.Option(help=CONNECT_HELP)] = "tcp/127.0.0.1:7447",
    index: Annotated[int, typer.Option(min=0, help="Actor (and robot) index.")] = 0,
    peer: Annotated[bool, typer.Option(help=PEER_HELP)] = False,
    cpus: Annotated[str | None, typer.Option(help=CPUS_HELP)] = None,
) -> None:
    """Drive robot <index> with the newest policy; ship transitions to the learner."""
    from robot_io.actor import main
    from service.runner import JobSpec

    _place(cpus)
    js = JobSpec.load(spec)
    out = main(
        job, connect, js.actor, index=index, realtime=js.pacing == "realtime", peer=peer,
        cpu_latency_us=js.cpu_latency_us,
    )  # fmt: skip
    console.print_json(json.dumps(out, default=str))


@app.command()
def human(
    job: Annotated[str, typer.Option(help="Job id.")],
    spec: Annotated[Path | None, typer.Option(help="job.json (its task and `human`).")] = None,
    connect: Annotated[str, typer.Option(help=CONNECT_HELP)] = "tcp/127.0.0.1:7447",
    task: Annotated[str, typer.Option(help="Task, when no --spec is given.")] = "lift",
    robot: Annotated[int, typer.Option(min=0, help="Robot index to supervise.")] = 0,
    cpus: Annotated[str | None, typer.Option(help=CPUS_HELP)] = None,
) -> None:
    """A simulated human: takes over robot <robot> with the scripted expert when the policy
    makes no progress or nears the workspace limits (the teleop protocol)."""
    from robot_io.human import HumanConfig, main
    from service.runner import JobSpec

    _place(cpus)
    if spec is not None:
        js = JobSpec.load(spec)
        task, cfg = js.train.task, js.human
    else:
        _check_task(task)
        cfg = HumanConfig()
    main(job, connect, task, cfg, robot=robot)


@app.command()
def learner(
    job: Annotated[str, typer.Option(help="Job id.")],
    spec: Annotated[Path, typer.Option(help="job.json written by `hilserve run`.")],
    out: Annotated[Path, typer.Option(help="Run directory (checkpoints/, policy/).")],
    connect: Annotated[str, typer.Option(help=CONNECT_HELP)] = "tcp/127.0.0.1:7447",
    cpus: Annotated[str | None, typer.Option(help=CPUS_HELP)] = None,
) -> None:
    """Train SAC from transitions on the link; publish weights; checkpoint (resumes)."""
    from learners.process import main
    from service.runner import JobSpec

    _place(cpus)
    js = JobSpec.load(spec)
    main(job, connect, js.train, str(out), publish_every=js.publish_every)


@app.command()
def record(
    job: Annotated[str, typer.Option(help="Job id.")],
    out: Annotated[Path, typer.Option(help="Directory for the MCAP files.")],
    connect: Annotated[str, typer.Option(help=CONNECT_HELP)] = "tcp/127.0.0.1:7447",
    spec: Annotated[Path | None, typer.Option(help="job.json to store as metadata.")] = None,
    rotate_mb: Annotated[float, typer.Option(help="Start a new file after this size.")] = 512,
    rotate_s: Annotated[float, typer.Option(help="... or after this long (0: never).")] = 0,
    flush_every_s: Annotated[float, typer.Option(help="Close the open chunk this often.")] = 2.0,
    peer: Annotated[
        bool,
        typer.Option(
            help="Open a zenoh peer session (router on this machine): the job's peers send "
            "to the recorder directly, not through the router."
        ),
    ] = False,
    cpus: Annotated[str | None, typer.Option(help=CPUS_HELP)] = None,
    toggle_s: Annotated[
        float, typer.Option(hidden=True, help="Benchmarks: record in alternate windows.")
    ] = 0,
) -> None:
    """Record every message of a job to chunked, zstd-compressed MCAP."""
    from robot_io.recorder import main

    _place(cpus)
    meta = {}
    if spec is not None:
        d = json.loads(spec.read_text())
        meta = {"job_spec": json.dumps(d), "task": d["train"]["task"]}
    main(
        job, connect, str(out), meta, rotate_bytes=int(rotate_mb * 1024 * 1024),
        rotate_s=rotate_s or None, flush_every_s=flush_every_s, peer=peer,
        toggle_s=toggle_s or None,
    )  # fmt: skip


@app.command()
def run(
    task: Annotated[str, typer.Option(help="Registered task name.")] = "lift",
    demos: Annotated[
        list[Path] | None, typer.Option(help="LeRobot dataset root (repeatable).")
    ] = None,
    steps: Annotated[int, typer.Option(min=1, help="Training env steps per actor.")] = 30_000,
    out: Annotated[Path, typer.Option(help="Run directory.")] = Path("runs/lift-link"),
    job: Annotated[str | None, typer.Option(help="Job id (default: generated).")] = None,
    seed: Annotated[int, typer.Option()] = 0,
    eval_every: Annotated[int, typer.Option(min=0)] = 2_500,
    eval_episodes: Annotated[int, typer.Option(min=0)] = 20,
    final_eval_episodes: Annotated[int, typer.Option(min=0)] = 50,
    reward: Annotated[str, typer.Option(help="sparse or dense.")] = "sparse",
    pacing: Annotated[str, typer.Option(help="lockstep or realtime.")] = "lockstep",
    interventions: Annotated[
        str, typer.Option(help="none, or scripted: a simulated human supervises the robot.")
    ] = "none",
    port: Annotated[int | None, typer.Option(help="Router port (default: a free one).")] = None,
    config: Annotated[
        Path | None,
        typer.Option(
            help='JSON overrides, which win over the options: TrainConfig keys, "sac": {...}, '
            '"actor": {...} (with "safety": {...}), "human": {...}, and JobSpec keys such as '
            '"publish_every", "link" (client or peer), "cpu_latency_us" (int or null) and '
            '"cpu_placement" (auto, isolate or none). An unknown key is refused by name.'
        ),
    ] = None,
    resume: Annotated[
        bool, typer.Option(help="Continue the job in --out from its last checkpoint.")
    ] = False,
) -> None:
    """Run a whole job on this machine: router + robot, actor, learner, recorder processes."""
    from service.runner import JobSpec, build_spec, new_job_id

    _check_task(task)
    _check_pacing(pacing)
    if interventions not in ("none", "scripted"):
        _fail(f"--interventions must be none or scripted, not {interventions!r}")
    for d in demos or []:
        if not d.exists():
            _fail(f"--demos {d}: no such directory")
    if resume:
        if not (out / "job.json").exists():
            _fail(f"--resume: {out} holds no job.json")
        spec = JobSpec.load(out / "job.json")
        _run_job(spec, out, port)
        return
    if (out / "checkpoints").exists() or (out / "job.json").exists():
        _fail(f"{out} already holds a run; pass --resume to continue it or choose another --out")
    overrides = _read_config(config) if config else {}
    try:
        spec = build_spec(
            job or new_job_id(), task=task, steps=steps, seed=seed, eval_every=eval_every,
            eval_episodes=eval_episodes, final_eval_episodes=final_eval_episodes,
            demos=[str(d) for d in demos or []], overrides={"reward": reward, **overrides},
            pacing=pacing, interventions=interventions,
        )  # fmt: skip
    except (ValueError, TypeError) as e:
        _fail(f"--config: {e}")
    _run_job(spec, out, port)


def _read_config(path: Path) -> dict:
    try:
        d = json.loads(path.read_text())
    except OSError as e:
        _fail(f"--config {path}: {e.strerror}")
    except json.JSONDecodeError as e:
        _fail(f"--config {path}: not JSON ({e})")
    if not isinstance(d, dict):
        _fail(f"--config {path}: a JSON object of overrides is expected, not {type(d).__name__}")
    return d


def _run_job(spec, out: Path, port: int | None) -> None:
    from service.runner import JobRunner

    result = JobRunner(spec, out, port=port).run()
    ev = result.summary.get("final_eval") or {}
    table = Table("job", "result", "final success", "steps to 90%", "lost", "wall (s)")
    table.add_row(
        spec.job, "ok" if result.ok else f"failed: {result.reason}",
        f"{ev['success_rate']:.0%} of {ev['episodes']}" if ev else "-",
        _dash(result.summary.get("steps_to_90")), str(result.summary.get("lost_transitions")),
        f"{result.summary['wall_s']:.0f}",
    )  # fmt: skip
    console.print(table)
    console.print(f"run dir: {out}  (metrics.jsonl, logs/*.mcap, checkpoints/, summary.json)")
    if not result.ok:
        raise typer.Exit(1)


@app.command()
def teleop(
    job: Annotated[str, typer.Option(help="Job id.")],
    connect: Annotated[str, typer.Option(help=CONNECT_HELP)] = "tcp/127.0.0.1:7447",
    robot: Annotated[int, typer.Option(min=0, help="Robot index.")] = 0,
    gamepad: Annotated[str, typer.Option(help="auto, off, or a /dev/input/js* path.")] = "auto",
) -> None:
    """Take over a robot from a terminal (keyboard; a gamepad when present)."""
    from robot_io.teleop_client import main

    main(job, connect, robot=robot, gamepad=gamepad)


# -- the service and its HTTP client ---------------------------------------------------

jobs_app = typer.Typer(help="Talk to a running service: submit, list, show, watch, cancel.")
datasets_app = typer.Typer(help="Register and list demo datasets on a running service.")
app.add_typer(jobs_app, name="jobs")
app.add_typer(datasets_app, name="datasets")
URL_HELP = "Service URL (HILSERVE_URL)."


@app.command()
def serve(
    host: Annotated[str | None, typer.Option(help="Bind address (HILSERVE_HOST).")] = None,
    port: Annotated[int | None, typer.Option(help="Port (HILSERVE_PORT).")] = None,
    data_dir: Annotated[
        Path | None, typer.Option(help="Data directory (HILSERVE_DATA_DIR).")
    ] = None,
) -> None:
    """Run the REST service (uvicorn) with its zenoh router and job supervisor."""
    import uvicorn

    from service.app import create_app
    from service.settings import Settings

    over = {
        k: v for k, v in {"host": host, "port": port, "data_dir": data_dir}.items() if v is not None
    }
    settings = Settings(**over)
    console.print(
        f"hilserve service on http://{settings.host}:{settings.port}  data: {settings.data_dir}"
    )
    uvicorn.run(create_app(settings), host=settings.host, port=settings.port, log_level="warning")


def _client(url: str | None):
    import os

    import httpx

    token = os.environ.get("HILSERVE_API_TOKEN")
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    base = url or os.environ.get("HILSERVE_URL", "http://127.0.0.1:8000")
    return httpx.Client(base_url=base, headers=headers, timeout=30)


def _check(resp):
    if resp.status_code >= 400:
        try:
            detail = resp.json().get("detail")
        except ValueError:
            detail = resp.text
        if isinstance(detail, list):  # pydantic errors: name each field
            detail = "; ".join(
                f"{'.'.join(str(p) for p in d['loc'][1:])}: {d['msg']}" for d in detail
            )
        elif isinstance(detail, dict) and "problems" in detail:  # a refused dataset
            detail = detail["error"] + "".join(f"\n  - {p}" for p in detail["problems"])
        _fail(f"HTTP {resp.status_code}: {detail}")
    return resp.json() if resp.content else None


def _job_table(jobs: list[dict]) -> Table:
    t = Table("id", "state", "task", "env steps", "final success", "reason")
    for j in jobs:
        ev = (j.get("result") or {}).get("final_eval") or {}
        succ = f"{ev['success_rate']:.0%} of {ev['episodes']}" if ev else "-"
        t.add_row(
            j["id"],
            j["state"],
            j["spec"]["task"],
            f"{j['env_steps']}/{j['spec']['steps']}",
            succ,
            j.get("reason") or "",
        )
    return t


@jobs_app.command("submit")
def jobs_submit(
    spec: Annotated[Path, typer.Argument(help="Job spec JSON (see POST /v1/jobs in /docs).")],
    url: Annotated[str | None, typer.Option(help=URL_HELP)] = None,
    watch: Annotated[bool, typer.Option(help="Follow the job to its end.")] = False,
) -> None:
    """Submit a job."""
    with _client(url) as c:
        job = _check(c.post("/v1/jobs", json=json.loads(spec.read_text())))
    console.print(_job_table([job]))
    if watch:
        jobs_watch(job["id"], url)


@jobs_app.command("list")
def jobs_list(
    state: Annotated[str | None, typer.Option(help="Only jobs in this state.")] = None,
    url: Annotated[str | None, typer.Option(help=URL_HELP)] = None,
) -> None:
    """List jobs, newest first."""
    with _client(url) as c:
        page = _check(c.get("/v1/jobs", params={"state": state} if state else {}))
    console.print(_job_table(page["items"]))


@jobs_app.command("show")
def jobs_show(job_id: str, url: Annotated[str | None, typer.Option(help=URL_HELP)] = None) -> None:
    """Show one job in full."""
    with _client(url) as c:
        console.print_json(json.dumps(_check(c.get(f"/v1/jobs/{job_id}"))))


@jobs_app.command("cancel")
def jobs_cancel(
    job_id: str, url: Annotated[str | None, typer.Option(help=URL_HELP)] = None
) -> None:
    """Cancel a queued or running job."""
    with _client(url) as c:
        console.print(_job_table([_check(c.post(f"/v1/jobs/{job_id}/cancel"))]))


@jobs_app.command("watch")
def jobs_watch(job_id: str, url: Annotated[str | None, typer.Option(help=URL_HELP)] = None) -> None:
    """Follow a job's live event stream with a progress bar, then print its result."""
    from tqdm import tqdm

    bar, job = None, None
    with _client(url) as c, c.stream("GET", f"/v1/jobs/{job_id}/events", timeout=None) as r:
        if r.status_code >= 400:
            r.read()
            _check(r)
        event = None
        for line in r.iter_lines():
            if line.startswith("event: "):
                event = line[7:]
            elif line.startswith("data: "):
                data = json.loads(line[6:])
                if event == "state":
                    job = data
                    if bar is None:
                        bar = tqdm(total=data["spec"]["steps"], unit="step", desc=job_id)
                    bar.set_postfix(state=data["state"], refresh=True)
                elif event == "metrics" and bar is not None:
                    if data.get("kind") == "episode":
                        bar.n = max(bar.n, data["step"])
                        bar.refresh()
                    elif data.get("kind") == "eval":
                        bar.set_postfix(
                            state=job["state"] if job else "?",
                            eval_success=f"{data['success_rate']:.2f}",
                        )
    if bar is not None:
        bar.close()
    with _client(url) as c:
        job = _check(c.get(f"/v1/jobs/{job_id}"))
    console.print(_job_table([job]))
    if job["state"] != "succeeded":
        raise typer.Exit(1)


def _parse_mapping(items: list[str] | None) -> dict | None:
    """``--map observation.state=observation.proprio,observation.object`` -> a mapping."""
    if not items:
        return None
    out: dict = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not value:
            _fail(f"--map {item!r}: expected FEATURE=SOURCE[,SOURCE...]")
        srcs = value.split(",")
        out[key] = srcs if len(srcs) > 1 else srcs[0]
    return out


def _dataset_table(rows: list[dict]) -> Table:
    t = Table("id", "name", "task", "episodes", "frames", "success", "mean return", "path")
    for d in rows:
        s = d["stats"]
        succ = s.get("success_rate")
        ret = s.get("mean_return")
        t.add_row(
            d["id"], d["name"], d["task"], str(s.get("episodes", "-")), str(s.get("frames", "-")),
            "-" if succ is None else f"{succ:.0%}", "-" if ret is None else f"{ret:.2f}", d["path"],
        )  # fmt: skip
    return t


@datasets_app.command("import")
def datasets_import(
    path: Annotated[Path, typer.Argument(help="LeRobot v3.0 dataset root (or .tar/.zip).")],
    task: Annotated[str, typer.Option(help="Task the dataset is for.")] = "lift",
    name: Annotated[str | None, typer.Option()] = None,
    map_: Annotated[
        list[str] | None,
        typer.Option(
            "--map",
            help="FEATURE=SOURCE[,SOURCE...] (repeatable), e.g. "
            "observation.state=observation.proprio,observation.object",
        ),
    ] = None,
    on_server: Annotated[
        bool, typer.Option(help="PATH is on the server's disk: import it from there.")
    ] = False,
    url: Annotated[str | None, typer.Option(help=URL_HELP)] = None,
) -> None:
    """Validate and import a dataset: uploaded as an archive (default), or from the server's
    disk with --on-server. A refused dataset lists every problem."""
    import tarfile
    import tempfile

    mapping = _parse_mapping(map_)
    with _client(url) as c:
        if on_server:
            body = {"path": str(path.resolve()), "task": task, "name": name, "mapping": mapping}
            ds = _check(c.post("/v1/datasets", json=body))
        else:
            if not path.exists():
                _fail(f"{path}: no such file or directory")
            with tempfile.TemporaryDirectory() as tmp:
                archive = path
                if path.is_dir():
                    archive = Path(tmp) / f"{path.name}.tar.gz"
                    with tarfile.open(archive, "w:gz") as t:
                        t.add(path, arcname=path.name)
                form = {"task": task, "name": name or path.name}
                if mapping:
                    form["mapping"] = json.dumps(mapping)
                with open(archive, "rb") as f:
                    c.timeout = 600
                    ds = _check(c.post("/v1/datasets/upload", data=form,
                                       files={"file": (archive.name, f)}))  # fmt: skip
    console.print(_dataset_table([ds]))


@datasets_app.command("add", hidden=True)
def datasets_add(
    path: Annotated[Path, typer.Argument(help="LeRobot dataset root on the server.")],
    task: Annotated[str, typer.Option(help="Task the dataset is for.")] = "lift",
    name: Annotated[str | None, typer.Option()] = None,
    url: Annotated[str | None, typer.Option(help=URL_HELP)] = None,
) -> None:
    """Same as `datasets import --on-server`."""
    datasets_import(path, task, name, None, True, url)


@datasets_app.command("list")
def datasets_list(url: Annotated[str | None, typer.Option(help=URL_HELP)] = None) -> None:
    """List imported datasets."""
    with _client(url) as c:
        console.print(_dataset_table(_check(c.get("/v1/datasets"))))


@datasets_app.command("show")
def datasets_show(ds_id: str, url: Annotated[str | None, typer.Option(help=URL_HELP)] = None):
    """One dataset, with all its stats."""
    with _client(url) as c:
        console.print_json(json.dumps(_check(c.get(f"/v1/datasets/{ds_id}"))))


@datasets_app.command("delete")
def datasets_delete(
    ds_id: str, url: Annotated[str | None, typer.Option(help=URL_HELP)] = None
) -> None:
    """Delete a dataset (refused while a queued or running job uses it)."""
    with _client(url) as c:
        _check(c.delete(f"/v1/datasets/{ds_id}"))
    console.print(f"deleted {ds_id}")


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

    for f in files:
        if not f.is_file():
            _fail(f"{f}: no such file")
    try:
        main(files, connect=connect, speed=speed, topics=topics or None, loop=loop, job=job)
    except ValueError as e:
        _fail(str(e))


logs_app = typer.Typer(help="MCAP logs: export to LeRobot, verify by re-simulation.")
app.add_typer(logs_app, name="logs")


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
        _fail(f"--only must be interventions or successes, not {only!r}")
    for f in files:
        if not f.is_file():
            _fail(f"{f}: no such file")
    bar = tqdm(unit="episode", desc="export")

    def progress(done: int, total: int) -> None:
        bar.total = total
        bar.n = done
        bar.refresh()

    try:
        rep = export_logs(files, to, only=only, task=task, overwrite=overwrite, progress=progress)
    except (ValueError, FileExistsError) as e:
        _fail(str(e))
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
) -> None:
    """Re-simulate every recorded episode from its seed and actions; report the largest
    deviation of the observations from the recording, per episode."""
    from robot_io.verify import verify_logs

    try:
        rep = verify_logs(files, task=task)
    except ValueError as e:
        _fail(str(e))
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


@app.command()
def demo(
    steps: Annotated[int, typer.Option(min=1, help="Env-step budget of the lift job.")] = 30_000,
    data_dir: Annotated[Path, typer.Option(help="The service's data directory.")] = Path(
        "data/service"
    ),
    demos_dir: Annotated[Path, typer.Option(help="Where to record the demos.")] = Path(
        "data/demos/lift"
    ),
    port: Annotated[int, typer.Option(help="API port.")] = 8000,
) -> None:
    """The main job end to end: start the service, record 20 scripted lift demos, import
    them, submit a lift job, watch it to its end, print the success table, stop."""
    import os
    import subprocess
    import sys
    import time

    import httpx

    from demos.dataset import record_demos

    url = f"http://127.0.0.1:{port}"
    env = {**os.environ, "HILSERVE_DATA_DIR": str(data_dir), "HILSERVE_PORT": str(port)}
    data_dir.mkdir(parents=True, exist_ok=True)
    log = open(data_dir / "service.log", "ab")  # noqa: SIM115
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "serve"],
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        console.print(f"recording 20 scripted lift demos to {demos_dir} ...")
        record_demos("lift", 20, demos_dir, noise=0.1, seed=0, overwrite=True)
        t0 = time.monotonic()
        while True:
            try:
                httpx.get(url + "/v1/health", timeout=2)
                break
            except httpx.TransportError:
                if proc.poll() is not None or time.monotonic() - t0 > 120:
                    _fail(f"the service did not start; see {data_dir / 'service.log'}")
                time.sleep(0.3)
        with _client(url) as c:
            ds = _check(
                c.post(
                    "/v1/datasets",
                    json={
                        "path": str(demos_dir.resolve()),
                        "task": "lift",
                        "name": "lift scripted demos",
                    },
                )
            )
            console.print(f"imported dataset {ds['id']}: {ds['stats']['transitions']} transitions")
            job = _check(
                c.post("/v1/jobs", json={"task": "lift", "datasets": [ds["id"]], "steps": steps})
            )
        console.print(f"submitted job {job['id']}; watching (API: {url}/docs)")
        try:
            jobs_watch(job["id"], url)
        finally:
            console.print(
                f"job files: {data_dir / 'jobs' / job['id']} (logs/*.mcap, metrics.jsonl, learning_curve.png, policy/, policy_best/)"
            )
    finally:
        proc.send_signal(2)
        try:
            proc.wait(120)
        except subprocess.TimeoutExpired:
            proc.kill()


if __name__ == "__main__":
    app()
