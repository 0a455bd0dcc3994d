"""The results table (HIL-SERL's Table 1 in simulation): for lift, stack and pick_place_can,
BC beside SAC + demos beside SAC + demos + a simulated human, through the real system.

    .venv/bin/python -m benchmarks.table --out runs/table [--tasks lift stack pick_place_can]
        [--seeds 0 1 2] [--methods bc sac sac+human] [--url http://127.0.0.1:8000]
        [--variant NAME --learner '{"gripper_critic": true}']

- The SAC rows are jobs submitted to a running ``hilserve serve`` over REST (one is started
  on a free port unless ``--url`` names one): robot, actor, learner, recorder and simulated
  human as separate processes over zenoh; every job's MCAP log is kept. BC trains offline
  in one process (``hilserve train``), as it has no env loop.
- Every method gets the same 20 noisy scripted demos per task (noise 0.1, seeds 0..).
- Resumable: a finished run (``OUT/runs/<task>_<method>_s<seed>/result.json``) is not run
  again; a job that was running when the harness stopped is waited for, not resubmitted.
  Each finished run's result is also kept in the repository (``--record``, default
  ``docs/results/table/<task>_<method>_s<seed>.json``, and the verified logs in its
  ``verified.json``): a fresh clone, which has no ``OUT``, resumes from there too.
- Per run: the final policy's success over ``--final-episodes`` on seeds no evaluation used
  (from ``FRESH_SEED_BASE``), its cycle time, the step-0 success of the pre-trained policy,
  env steps to the first evaluation >= 90% after which none falls below 80%, wall-clock, and
  for the human rows the human's share of steps in the first and last 10% of training and
  its total steps. ``hilserve logs verify`` re-simulates one job's log per task.
- An ablation is a variant: ``--variant NAME --learner JSON`` merges the JSON into the SAC
  rows' ``learner`` section and names the runs ``<task>_<method>@NAME_s<seed>``, reported as
  rows of their own beside the defaults.
- ``--report`` runs nothing: it writes the report from every finished run under ``OUT/runs``
  and in the record, and the verified logs in ``OUT/verified.json`` and the record's (each
  harness run adds its own there).
- Writes ``OUT/results.json``, ``docs/RESULTS.md`` (``--doc``) and a PNG of the curves per
  task (``docs/img/results_<task>.png``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tarfile
import time
from pathlib import Path

from benchmarks.table_report import write_report

TASKS = ("lift", "stack", "pick_place_can")
METHODS = ("bc", "sac", "sac+human")
BUDGET = {"lift": 30_000, "stack": 100_000, "pick_place_can": 100_000}
"""Env steps per SAC run: the issue's targets (<= 30k lift, <= 100k the others)."""
EVAL_EVERY = {"lift": 2_500, "stack": 5_000, "pick_place_can": 5_000}
BC_STEPS = 5_000
"""BC's gradient steps. Measured on lift (20 demos): success peaks at 2.5k-7.5k gradient
steps and falls as BC overfits (0.82 at 5k, 0.52-0.72 at 20k): 5k is near its best."""
FRESH_SEED_BASE = 2_000_000
"""Final evaluations run here: periodic evaluations use 1,000,000 + k, training 500,000 up."""
DEMOS = 20


def _client(url: str):
    import httpx

    token = os.environ.get("HILSERVE_API_TOKEN")
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    return httpx.Client(base_url=url, headers=headers, timeout=120)


def _ok(r):
    if r.status_code >= 400:
        raise RuntimeError(f"{r.request.method} {r.request.url}: {r.status_code} {r.text}")
    return r.json()


class Service:
    """``hilserve serve`` on a free port with its data under ``OUT/service`` (or a running
    service at ``url``)."""

    def __init__(self, out: Path, url: str | None):
        self.proc = None
        self.url = url
        if url is None:
            from robot_io.link import free_port

            port = free_port()
            self.url = f"http://127.0.0.1:{port}"
            data = out / "service"
            data.mkdir(parents=True, exist_ok=True)
            env = {**os.environ, "HILSERVE_DATA_DIR": str(data), "HILSERVE_PORT": str(port),
                   "HILSERVE_ROUTER_LISTEN": f"tcp/127.0.0.1:{free_port()}"}  # fmt: skip
            log = open(data / "service.log", "ab")  # noqa: SIM115 (the child keeps it)
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "service.cli", "serve"], env=env, stdout=log,
                stderr=subprocess.STDOUT,
            )  # fmt: skip
            t0 = time.monotonic()
            while True:
                try:
                    with _client(self.url) as c:
                        c.get("/v1/health")
                    break
                except Exception:
                    if self.proc.poll() is not None or time.monotonic() - t0 > 120:
                        raise RuntimeError(
                            f"the service did not start: {data}/service.log"
                        ) from None
                    time.sleep(0.5)

    def close(self) -> None:
        if self.proc is not None:
            self.proc.send_signal(2)
            try:
                self.proc.wait(180)
            except subprocess.TimeoutExpired:
                self.proc.kill()


def demos_for(task: str, out: Path) -> Path:
    from demos.dataset import record_demos

    root = out / "demos" / task
    if not (root / "meta" / "info.json").exists():
        print(record_demos(task, DEMOS, root, noise=0.1, seed=0, overwrite=True), flush=True)
    return root


def job_config(task: str, method: str, seed: int, datasets: list[str], args) -> dict:
    """The JobConfig document of one run (the body of POST /v1/jobs for the SAC rows)."""
    if method == "bc":
        return {"task": task, "datasets": datasets, "seed": seed, "steps": args.bc_steps,
                "learner": {"algo": "bc"},
                "eval": {"every": max(args.bc_steps // 5, 1), "episodes": args.episodes,
                         "final_episodes": args.episodes}}  # fmt: skip
    doc = {"task": task, "datasets": datasets, "seed": seed,
           "steps": args.steps or BUDGET[task],
           "eval": {"every": args.eval_every or EVAL_EVERY[task], "episodes": args.episodes,
                    "final_episodes": args.episodes}}  # fmt: skip
    if method == "sac+human":
        doc["interventions"] = "scripted"
    if getattr(args, "learner", None):
        doc["learner"] = dict(args.learner)
    return doc


def fresh_eval(policy_dir: Path, episodes: int) -> dict:
    """The exported policy on ``episodes`` seeds no evaluation used."""
    from learners.checkpoint import load_actor
    from learners.evaluation import evaluate
    from robot_io.tasks import make_env

    actor, meta = load_actor(policy_dir)
    env = make_env(meta["task"]["name"])
    try:
        return evaluate(actor, env, episodes, FRESH_SEED_BASE).to_dict()
    finally:
        env.close()


def _run_bc(task: str, seed: int, demos: Path, run_dir: Path, args) -> dict:
    cfg = run_dir / "job_request.json"
    cfg.write_text(json.dumps(job_config(task, "bc", seed, [str(demos)], args)))
    t = time.time()
    subprocess.run([sys.executable, "-m", "service.cli", "train", "--out", str(run_dir / "run"),
                    "--config", str(cfg)], check=True, stdout=subprocess.DEVNULL)  # fmt: skip
    wall = time.time() - t
    metrics = [json.loads(x) for x in (run_dir / "run" / "metrics.jsonl").read_text().splitlines()]
    return {"wall_s": wall, "rows": metrics, "policy": str(run_dir / "run" / "policy")}


def _run_job(c, task: str, method: str, seed: int, ds_id: str, run_dir: Path, args) -> dict:
    """Submit (or find again) the run's job, wait for its end, fetch its rows and policy."""
    state = run_dir / "job.json"
    if state.exists():
        job_id = json.loads(state.read_text())["id"]
    else:
        body = job_config(task, method, seed, [ds_id], args)
        job_id = _ok(c.post("/v1/jobs", json=body))["id"]
        state.write_text(json.dumps({"id": job_id, "request": body}))
    last = ""
    while True:
        job = _ok(c.get(f"/v1/jobs/{job_id}"))
        line = f"{job['state']} {job['env_steps']}"
        if line != last:
            print(f"[{time.strftime('%H:%M:%S')}] {run_dir.name} {job_id}: {line}", flush=True)
            last = line
        if job["state"] in ("succeeded", "failed", "cancelled"):
            break
        time.sleep(10)
    if job["state"] != "succeeded":
        raise RuntimeError(f"{run_dir.name}: job {job_id} {job['state']}: {job['reason']}")
    rows = _ok(c.get(f"/v1/jobs/{job_id}/metrics"))["rows"]
    with c.stream("GET", f"/v1/jobs/{job_id}/checkpoints/policy") as r:
        r.raise_for_status()
        tgz = run_dir / "policy.tar.gz"
        with open(tgz, "wb") as f:
            for chunk in r.iter_bytes():
                f.write(chunk)
    with tarfile.open(tgz) as t:
        t.extractall(run_dir, filter="data")
    logs = [f["name"] for f in _ok(c.get(f"/v1/jobs/{job_id}/logs"))["files"]]
    return {"job": job_id, "wall_s": job["result"]["wall_s"], "rows": rows,
            "policy": str(run_dir / "policy"), "logs": logs,
            "lost_transitions": job["result"]["lost_transitions"]}  # fmt: skip


def stable_step(evals: list[dict], reach: float = 0.9, floor: float = 0.8) -> int | None:
    """Env steps to the first evaluation at >= ``reach`` that no later one falls below
    ``floor`` from."""
    for i, e in enumerate(evals):
        if e["success_rate"] >= reach and all(x["success_rate"] >= floor for x in evals[i:]):
            return e["step"]
    return None


def human_effort(rows: list[dict], steps: int) -> dict:
    """The simulated human's share of env steps in the first and last 10% of training, and
    its total steps, from the actor's episode rows."""
    eps = [r for r in rows if r.get("kind") == "episode"]
    total = sum(r.get("interventions", 0) for r in eps)

    def share(lo: float, hi: float) -> float | None:
        part = [r for r in eps if lo * steps < r["step"] <= hi * steps]
        n = sum(r["length"] for r in part)
        return sum(r.get("interventions", 0) for r in part) / n if n else None

    return {"human_steps": total, "human_share_first": share(0.0, 0.1),
            "human_share_last": share(0.9, 1.0)}  # fmt: skip


def summarise_run(task: str, method: str, seed: int, raw: dict, args) -> dict:
    evals = [r for r in raw["rows"] if r.get("kind") == "eval"]
    final = fresh_eval(Path(raw["policy"]), args.final_episodes)
    out = {
        "task": task, "method": method, "seed": seed, "final": final,
        "step0": evals[0]["success_rate"] if evals and evals[0]["step"] == 0 else None,
        "stable_90": None if method == "bc" else stable_step(evals),
        "curve": [(e["step"], e["success_rate"]) for e in evals],
        "wall_s": raw["wall_s"], "job": raw.get("job"), "logs": raw.get("logs"),
        "lost_transitions": raw.get("lost_transitions"),
        "variant": getattr(args, "variant", None), "learner": getattr(args, "learner", None),
    }  # fmt: skip
    if method == "sac+human":
        out |= human_effort(raw["rows"], args.steps or BUDGET[task])
    return out


def verify_one(service_data: Path, result: dict) -> dict | None:
    """``hilserve logs verify`` on one job's log: re-simulated, every episode must match.
    None if the verification was stopped (killed by a signal): that is no verdict."""
    files = [str(service_data / "jobs" / result["job"] / "logs" / n) for n in result["logs"]]
    p = subprocess.run([sys.executable, "-m", "service.cli", "logs", "verify", *files],
                       capture_output=True, text=True)  # fmt: skip
    if p.returncode < 0:
        print(f"logs verify of job {result['job']} stopped by signal {-p.returncode}: "
              "not recorded", flush=True)  # fmt: skip
        return None
    tail = [x for x in p.stdout.splitlines() if "episodes, largest deviation" in x]
    return {
        "job": result["job"],
        "ok": p.returncode == 0,
        "summary": tail[-1] if tail else p.stdout[-300:],
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", type=Path, default=Path("runs/table"))
    ap.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--steps", type=int, default=None, help="env steps per SAC run (per task)")
    ap.add_argument("--eval-every", type=int, default=None)
    ap.add_argument("--episodes", type=int, default=20, help="episodes per periodic evaluation")
    ap.add_argument("--final-episodes", type=int, default=50, help="fresh-seed final episodes")
    ap.add_argument("--bc-steps", type=int, default=BC_STEPS)
    ap.add_argument("--url", default=None, help="a running service (default: start one)")
    ap.add_argument("--doc", type=Path, default=None, help="write the table here (RESULTS.md)")
    ap.add_argument("--img", type=Path, default=None, help="directory of the curve PNGs")
    ap.add_argument("--report", action="store_true",
                    help="run nothing: report every finished run under OUT/runs")  # fmt: skip
    ap.add_argument("--record", type=Path, default=Path("docs/results/table"),
                    help="where finished runs' results are kept in the repository ('' for none)")  # fmt: skip
    ap.add_argument("--variant", default=None, help="name of an ablation (with --learner)")
    ap.add_argument("--learner", type=json.loads, default=None,
                    help="JSON merged into the SAC rows' learner section (needs --variant)")  # fmt: skip
    args = ap.parse_args()
    if (args.variant is None) != (args.learner is None):
        ap.error("--variant and --learner go together")
    if args.variant is not None and not args.variant.replace("-", "").replace("_", "").isalnum():
        ap.error("--variant: letters, digits, - and _ only")

    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    record = args.record if str(args.record) not in ("", ".") else None
    if args.report:
        results, verified = finished_runs(out, record), _verified(out, record)
        md = write_report(results, verified, args, img_dir=args.img or out,
                          doc_dir=args.doc.parent if args.doc else None)  # fmt: skip
        if args.doc:
            args.doc.write_text(md)
        print(md)
        return
    service = Service(out, args.url) if any(m != "bc" for m in args.methods) else None
    results: list[dict] = []
    verified: dict[str, dict] = {}
    try:
        for task in args.tasks:
            demos = demos_for(task, out)
            ds_id = None
            for seed in args.seeds:
                for method in args.methods:
                    name = (
                        method
                        if args.variant is None or method == "bc"
                        else (f"{method}@{args.variant}")
                    )
                    run_dir = out / "runs" / f"{task}_{name}_s{seed}"
                    run_dir.mkdir(parents=True, exist_ok=True)
                    done = run_dir / "result.json"
                    kept = record / f"{run_dir.name}.json" if record else None
                    if done.exists() or (kept is not None and kept.exists()):
                        results.append(json.loads((done if done.exists() else kept).read_text()))
                        continue
                    if method == "bc":
                        raw = _run_bc(task, seed, demos, run_dir, args)
                    else:
                        with _client(service.url) as c:
                            if ds_id is None:
                                ds_id = _dataset(c, out, task, demos)
                            raw = _run_job(c, task, method, seed, ds_id, run_dir, args)
                    res = summarise_run(task, method, seed, raw, args)
                    done.write_text(json.dumps(res, indent=2))
                    if kept is not None:
                        kept.parent.mkdir(parents=True, exist_ok=True)
                        kept.write_text(json.dumps(res, indent=2) + "\n")
                    results.append(res)
                    print(f"[{time.strftime('%H:%M:%S')}] {run_dir.name}: final "
                          f"{res['final']['success_rate']:.2f} stable_90 {res['stable_90']} "
                          f"({res['wall_s']:.0f} s)", flush=True)  # fmt: skip
            # a job whose log this OUT holds (one resumed from the record may have none)
            jobs = [r for r in results if r["task"] == task and r.get("job")
                    and (out / "service" / "jobs" / r["job"] / "logs").is_dir()]  # fmt: skip
            live = jobs and service is not None and service.proc is not None
            if live and (verdict := verify_one(out / "service", jobs[0])) is not None:
                verified[task] = verdict
    finally:
        if service is not None:
            service.close()
    (out / "results.json").write_text(json.dumps({"runs": results, "verified": verified}, indent=2))
    verified = _verified(out, record) | verified
    for where in (out, record) if record else (out,):
        where.mkdir(parents=True, exist_ok=True)
        (where / "verified.json").write_text(json.dumps(verified, indent=2) + "\n")
    md = write_report(results, verified, args, img_dir=args.img or out,
                      doc_dir=args.doc.parent if args.doc else None)  # fmt: skip
    if args.doc:
        args.doc.write_text(md)
    print(md)


def _verified(out: Path, record: Path | None = None) -> dict:
    """The verified logs by task: the record's, then OUT's over them."""
    found: dict = {}
    for f in (record / "verified.json" if record else None, out / "verified.json"):
        if f is not None and f.exists():
            found |= json.loads(f.read_text())
    return found


def finished_runs(out: Path, record: Path | None = None) -> list[dict]:
    """Every finished run's result under ``OUT/runs`` and in the record (a run in both
    once, OUT's copy), by task, method, variant and seed."""
    order = {t: i for i, t in enumerate(TASKS)} | {m: i for i, m in enumerate(METHODS)}
    by_name = {f.stem: f for f in record.glob("*_s*.json")} if record and record.exists() else {}
    by_name |= {f.parent.name: f for f in (out / "runs").glob("*/result.json")}
    runs = [json.loads(f.read_text()) for f in by_name.values()]
    return sorted(runs, key=lambda r: (order[r["task"]], order[r["method"]],
                                       r.get("variant") or "", r["seed"]))  # fmt: skip


def _dataset(c, out: Path, task: str, demos: Path) -> str:
    """The demos' dataset id on the service (imported once; kept in OUT/datasets.json)."""
    f = out / "datasets.json"
    known = json.loads(f.read_text()) if f.exists() else {}
    ids = {d["id"] for d in _ok(c.get("/v1/datasets"))}
    if known.get(task) not in ids:
        body = {"path": str(demos.resolve()), "task": task, "name": f"{task} scripted demos"}
        known[task] = _ok(c.post("/v1/datasets", json=body))["id"]
        f.write_text(json.dumps(known, indent=2))
    return known[task]


if __name__ == "__main__":
    main()
