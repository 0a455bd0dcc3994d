"""Service benchmarks (issue #4): API latency under 50 concurrent clients, and the service's
own CPU cost while a job runs.

- ``GET /v1/jobs/{id}`` and ``POST /v1/jobs`` (submission: validation, dataset lookup, store
  insert, run directory) with ``--clients`` concurrent keep-alive clients, each sending
  requests back to back for ``--seconds``; p50/p99 latency and requests/s. The service runs
  with one job slot, held by a long job during the measurement (its processes run beside
  it, as in real use), so the submitted jobs stay queued.
- the service process's CPU seconds (from /proc) per wall second while one lift job runs,
  beside the job's own processes.

    .venv/bin/python -m benchmarks.api [--clients 50] [--seconds 10]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

from robot_io.link import free_port

TINY_JOB = {
    "task": "lift",
    "learner": {"train": {"pretrain_steps": 200}},
    "eval": {"every": 0, "episodes": 0, "final_episodes": 5},
}


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def hammer(url: str, clients: int, seconds: float, make_request) -> dict:
    lat: list[float] = []
    errors = 0
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    async with httpx.AsyncClient(base_url=url, limits=limits, timeout=60) as c:
        stop = time.perf_counter() + seconds

        async def worker():
            nonlocal errors
            while time.perf_counter() < stop:
                t = time.perf_counter()
                r = await make_request(c)
                lat.append(time.perf_counter() - t)
                errors += r.status_code >= 400

        t0 = time.perf_counter()
        await asyncio.gather(*(worker() for _ in range(clients)))
        wall = time.perf_counter() - t0
    a = np.asarray(lat) * 1e3
    return {
        "requests": len(lat),
        "errors": errors,
        "per_s": len(lat) / wall,
        "p50_ms": float(np.percentile(a, 50)),
        "p99_ms": float(np.percentile(a, 99)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--clients", type=int, default=50)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--demos", type=Path, help="lift dataset (default: record 5 demos)")
    ap.add_argument("--job-steps", type=int, default=3000)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="hilserve-api-bench-"))
    demos = args.demos
    if demos is None:
        from demos.dataset import record_demos

        demos = tmp / "demos"
        record_demos("lift", 5, demos, noise=0.1, seed=0)
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    env = {**os.environ, "HILSERVE_DATA_DIR": str(tmp / "data"), "HILSERVE_PORT": str(port),
           "HILSERVE_ROUTER_LISTEN": f"tcp/127.0.0.1:{free_port()}", "HILSERVE_MAX_CONCURRENT_JOBS": "1"}  # fmt: skip
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve"], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    results: dict = {"clients": args.clients, "seconds": args.seconds}
    try:
        while True:
            try:
                httpx.get(url + "/v1/health", timeout=2)
                break
            except httpx.TransportError:
                time.sleep(0.3)
        c = httpx.Client(base_url=url, timeout=60)
        ds = c.post("/v1/datasets", json={"path": str(demos), "task": "lift"}).json()
        spec = {**TINY_JOB, "datasets": [ds["id"]], "steps": args.job_steps}

        # CPU cost of the service while one job runs (nothing else talks to it)
        job = c.post("/v1/jobs", json=spec).json()
        while c.get(f"/v1/jobs/{job['id']}").json()["state"] != "running":
            time.sleep(0.2)
        cpu0, t0 = cpu_seconds(proc.pid), time.monotonic()
        while c.get(f"/v1/jobs/{job['id']}").json()["state"] == "running":
            time.sleep(1.0)  # one light poll a second, as a watching client would
        wall = time.monotonic() - t0
        results["service_cpu_while_job_runs"] = {
            "cpu_s": cpu_seconds(proc.pid) - cpu0, "wall_s": wall,
            "cpu_fraction_of_one_core": (cpu_seconds(proc.pid) - cpu0) / wall,
            "job_state": c.get(f"/v1/jobs/{job['id']}").json()["state"],
        }  # fmt: skip
        print("service CPU while a job runs:", json.dumps(results["service_cpu_while_job_runs"]))

        # API latency, a long job holding the only slot so submissions stay queued
        hold = c.post("/v1/jobs", json={**spec, "steps": 1_000_000}).json()

        async def get_job(ac):
            return await ac.get(f"/v1/jobs/{hold['id']}")

        async def submit(ac):
            return await ac.post("/v1/jobs", json=spec)

        for name, fn in (("GET /v1/jobs/{id}", get_job), ("POST /v1/jobs", submit)):
            r = asyncio.run(hammer(url, args.clients, args.seconds, fn))
            results[name] = r
            print(f"{name:20s} {args.clients} clients: p50 {r['p50_ms']:.1f} ms, p99 {r['p99_ms']:.1f} ms, "
                  f"{r['per_s']:.0f} req/s, {r['errors']} errors")  # fmt: skip
        c.close()
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(120)
        except subprocess.TimeoutExpired:
            proc.kill()
    out = Path("runs/bench/api")
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
