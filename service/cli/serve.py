"""The service: ``hilserve serve``, and ``hilserve demo`` (the main job end to end)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Annotated

import typer

from service.cli.client import check, client, jobs_watch
from service.cli.common import app, console, fail

SHUTDOWN_GRACE_S = 3
"""How long a stopping service waits for open HTTP streams before it closes them."""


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
    # open streams (a job's event stream, a teleop socket) get a few seconds, not forever:
    # SIGTERM stops the service as promptly as Ctrl-C (docker stop, systemd)
    uvicorn.run(
        create_app(settings), host=settings.host, port=settings.port, log_level="warning",
        timeout_graceful_shutdown=SHUTDOWN_GRACE_S,
    )  # fmt: skip


@app.command()
def demo(
    steps: Annotated[int, typer.Option(min=1, help="Env-step budget of the job.")] = 30_000,
    task: Annotated[str, typer.Option(help="lift, stack or pick_place_can.")] = "lift",
    data_dir: Annotated[Path, typer.Option(help="The service's data directory.")] = Path(
        "data/service"
    ),
    demos_dir: Annotated[
        Path | None, typer.Option(help="Where to record the demos (data/demos/TASK).")
    ] = None,
    port: Annotated[int, typer.Option(help="API port.")] = 8000,
) -> None:
    """The main job end to end: start the service, record 20 scripted demos of the task,
    import them, submit a job, watch it to its end, print the success table, stop."""
    import httpx

    from demos.dataset import record_demos
    from robot_io.tasks import TASKS

    if task not in TASKS:
        fail(f"unknown task {task!r}; registered: {', '.join(sorted(TASKS))}")
    demos_dir = demos_dir or Path("data/demos") / task
    url = f"http://127.0.0.1:{port}"
    env = {**os.environ, "HILSERVE_DATA_DIR": str(data_dir), "HILSERVE_PORT": str(port)}
    data_dir.mkdir(parents=True, exist_ok=True)
    log = open(data_dir / "service.log", "ab")  # noqa: SIM115
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "serve"], env=env, stdout=log,
        stderr=subprocess.STDOUT,
    )  # fmt: skip
    try:
        console.print(f"recording 20 scripted {task} demos to {demos_dir} ...")
        record_demos(task, 20, demos_dir, noise=0.1, seed=0, overwrite=True)
        t0 = time.monotonic()
        while True:
            try:
                httpx.get(url + "/v1/health", timeout=2)
                break
            except httpx.TransportError:
                if proc.poll() is not None or time.monotonic() - t0 > 120:
                    fail(f"the service did not start; see {data_dir / 'service.log'}")
                time.sleep(0.3)
        with client(url) as c:
            body = {
                "path": str(demos_dir.resolve()),
                "task": task,
                "name": f"{task} scripted demos",
            }
            ds = check(c.post("/v1/datasets", json=body))
            console.print(f"imported dataset {ds['id']}: {ds['stats']['transitions']} transitions")
            job = check(
                c.post("/v1/jobs", json={"task": task, "datasets": [ds["id"]], "steps": steps})
            )
        console.print(f"submitted job {job['id']}; watching (API: {url}/docs)")
        try:
            jobs_watch(job["id"], url)
        finally:
            console.print(
                f"job files: {data_dir / 'jobs' / job['id']} (logs/*.mcap, metrics.jsonl, "
                "learning_curve.png, policy/, policy_best/)"
            )
    finally:
        proc.send_signal(2)
        try:
            proc.wait(120)
        except subprocess.TimeoutExpired:
            proc.kill()
