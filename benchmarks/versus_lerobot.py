"""Head to head with LeRobot's HIL-SERL on its own environment (issue #28): LeRobot's learner
and actor processes (its defaults, and matched to ours) and a hilserve job, on gym-hil's
PandaPickCube with the same scripted-expert demos, one after the other on this machine.

    .venv/bin/python -m benchmarks.versus_lerobot --out runs/bench/versus \
        [--systems lerobot-defaults lerobot-matched hilserve] [--seeds 0 1 2] \
        [--steps 2000] [--minutes 10] [--eval-episodes 20] [--final-episodes 50]
    .venv/bin/python -m benchmarks.versus_lerobot --out runs/bench/versus --report

Needs the ``benchmark`` dependency group (``uv sync --group benchmark``). Per system and seed:
success over evaluation episodes against env steps and wall-clock (from each system's first
process start), env steps and minutes to 90%, learner updates/s, actor env steps/s, CPU and
peak memory per process (psutil), transitions lost where the system counts them. LeRobot is
evaluated at its learner's checkpoints (every ``--save-freq`` optimisation steps,
``benchmarks.versus_lerobot_eval``), hilserve by its job's own evaluations (every
``--eval-every`` env steps). Both act at the task's 10 Hz (LeRobot's actor sleeps to its
``fps``; hilserve ``--pacing realtime``). Every run writes ``result.json`` in its directory
and is not run again (resumable); ``results.json`` and ``table.md`` hold them all. A LeRobot
process still running at its hard timeout (``--lerobot-timeout``, default the minutes bound +
5 min) is killed and the run recorded as "hung after N s"; one that fails is recorded with
its error. ``--kill-actor-at S``: each system's actor gets a ``kill -9`` S seconds into
its run (hilserve's runner restarts it; LeRobot's actor is started again with the same
command, as its user would); the table says what came after (LeRobot #3979 reports a hang).
The table leads with the medians over seeds per system; ``--img`` is the PNG of the curves
(success against env steps and against minutes); ``--report`` writes both from the finished
runs and runs nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

SYSTEMS = ("lerobot-guide", "lerobot-defaults", "lerobot-matched", "hilserve")


def record_demos_once(out: Path, n: int) -> Path:
    demos = out / "demos"
    if not (demos / "meta" / "info.json").exists():
        from demos.dataset import record_demos

        record_demos("panda_pick_cube", n, demos, noise=0.2, seed=0, overwrite=True)
    return demos


def run_hilserve(run_dir: Path, demos: Path, seed: int, args) -> dict:
    """``hilserve run`` on the job below, stopped (SIGTERM) at the minutes bound."""
    from benchmarks.versus_procs import ProcMonitor
    from learners.config import JobConfig

    run_dir.mkdir(parents=True, exist_ok=True)
    job_dir = run_dir / "job"
    cfg = JobConfig(task="panda_pick_cube", datasets=[str(demos)], steps=args.steps, seed=seed,
                    pacing=args.pacing, cpu_placement="none",
                    eval={"every": args.eval_every, "episodes": args.eval_episodes,
                          "final_episodes": args.final_episodes})  # fmt: skip
    cfg_path = run_dir / "job_config.json"
    cfg.save(cfg_path)
    argv = [
        sys.executable,
        "-m",
        "service.cli",
        "run",
        "--config",
        str(cfg_path),
        "--out",
        str(job_dir),
    ]
    t0 = time.time()
    with open(run_dir / "run.log", "ab") as log:
        p = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT)
    roles = {p.pid: "runner"}

    def roots() -> list[int]:
        import psutil

        try:
            kids = psutil.Process(p.pid).children()
        except psutil.Error:
            return []
        for k in kids:
            if k.pid not in roles:
                try:
                    roles[k.pid] = k.cmdline()[3]  # python -m service.cli <role> ...
                except (psutil.Error, IndexError):
                    roles[k.pid] = "?"
        return [p.pid, *(k.pid for k in kids)]

    status = "ok"
    kill: dict = {}
    if args.kill_actor_at is not None:  # kill -9 of the actor; the runner restarts it
        at = t0 + args.kill_actor_at
        threading.Thread(
            target=_kill_actor, args=(roots, roles, kill, t0, at, p), daemon=True
        ).start()
    mon = ProcMonitor(roots, lambda q: roles.get(q.pid, "?"), recursive=False)
    with mon:
        try:
            p.wait(args.minutes * 60)
        except subprocess.TimeoutExpired:
            status = "stopped at the minutes bound"
            p.send_signal(signal.SIGTERM)  # the runner stops its processes, writes its summary
            try:
                p.wait(120)
            except subprocess.TimeoutExpired:
                p.kill()
                status = f"hung after {time.time() - t0:.0f} s"
    wall = time.time() - t0
    summary_path = job_dir / "summary.json"
    if not summary_path.exists():
        return {"system": "hilserve", "seed": seed, "status": "failed", "wall_s": wall,
                "errors": {"runner": _last_line(run_dir / "run.log")}, "procs": mon.figures()}  # fmt: skip
    s = json.loads(summary_path.read_text())
    if not s.get("ok") and status == "ok":
        status = f"failed: {s.get('reason')}"
    curve = []
    from learners.metrics import read_metrics

    rows = read_metrics(job_dir / "metrics.jsonl")
    for r in rows:
        if r.get("kind") == "eval":
            curve.append({"step": r["step"], "wall_s": r["time"] - t0, "final": bool(r.get("final")),
                          "success_rate": r.get("success_rate"), "episodes": r.get("episodes")})  # fmt: skip
    out = {"system": "hilserve", "seed": seed, "status": status, "wall_s": wall,
           "env_steps": s.get("env_steps"), "curve": curve, "lost": s.get("lost_transitions"),
           "procs": mon.figures(), "errors": {}}  # fmt: skip
    if kill:
        restarts = sum(r.get("restarts", 0) for r in s.get("robots", []))
        kill |= {"restarts": restarts, "recovered": bool(s.get("ok")) and restarts > 0}
        out["actor_kill"] = kill
    try:
        out |= _rates(s, job_dir, args.pacing)
    except Exception as e:  # a short or interrupted job may lack the rows these need
        out["notes"] = {"figures": repr(e)}
        eps = [r for r in rows if r.get("kind") == "episode"]
        if eps:  # the actor's pace from its episodes; updates/s needs the learner's rows
            t_a, t_b = min(r["time"] - r["wall_s"] for r in eps), max(r["time"] for r in eps)
            learner = s.get("heartbeats", {}).get("learner/0", {}).get("counters", {})
            out["actor_steps_per_s"] = learner.get("transitions", 0) / max(t_b - t_a, 1e-9)
            out["updates"] = learner.get("updates")
    return out


def _rates(summary: dict, job_dir: Path, pacing: str) -> dict:
    """A hilserve job's learner updates and actor pace, from its summary and metrics."""
    from benchmarks.robots import figures

    f = figures(1, summary, job_dir, pacing)
    return {"updates": f["updates"], "updates_per_s": f["updates_per_s"],
            "actor_steps_per_s": f["collect_steps_per_s"], "utd": f["utd"]}  # fmt: skip


def refigure(r: dict, run_dir: Path) -> dict:
    """A hilserve run whose rates could not be read when it ended (an older harness), read
    again from its job directory where it is still there."""
    job = run_dir / "job"
    if r["system"] != "hilserve" or "updates_per_s" in r or not (job / "summary.json").exists():
        return r
    try:
        rates = _rates(json.loads((job / "summary.json").read_text()), job,
                       r.get("args", {}).get("pacing", "realtime"))  # fmt: skip
    except Exception:
        return r
    return {k: v for k, v in r.items() if k != "notes"} | rates


def _kill_actor(roots, roles: dict, kill: dict, t0: float, at: float, runner) -> None:
    """SIGKILL the job's actor process (by its role) at ``at``, once it has run for 10 s
    (one that dies while it starts fails the job, by the runner's rule); noting when."""
    import psutil

    time.sleep(max(at - time.time(), 0))
    while runner.poll() is None:
        pid = next((q for q in roots() if roles.get(q) == "actor"), None)
        try:
            up = pid is not None and time.time() - psutil.Process(pid).create_time() > 10
        except psutil.Error:
            up = False
        if up:
            os.kill(pid, signal.SIGKILL)
            kill["at_s"] = time.time() - t0
            return
        time.sleep(0.5)


def kill_note(r: dict) -> str:
    """The actor-kill column: when, and what came after."""
    k = r.get("actor_kill")
    if not k:
        return "-"
    if "restarts" in k:  # hilserve: the runner's restart
        return (f"at {k['at_s']:.0f} s: restarted {k['restarts']}x, "
                f"{'finished' if k['recovered'] else 'did not finish'}")  # fmt: skip
    return (f"at {k['at_s']:.0f} s, started again: {k['episodes_after']} episodes and "
            f"{k['updates_after']} learner steps after ({'recovered' if k['recovered'] else 'no progress'})")  # fmt: skip


def _last_line(log: Path) -> str | None:
    lines = (
        [x for x in log.read_text(errors="replace").splitlines() if x.strip()]
        if log.exists()
        else []
    )
    return lines[-1] if lines else None


def run_lerobot_evaluated(run_dir: Path, demos: Path, seed: int, variant: str, args) -> dict:
    from benchmarks.versus_lerobot_side import evaluate, run_lerobot

    r = run_lerobot(run_dir, demos, seed, args.steps, args.minutes, variant, args)
    curve = []
    ckpts = r["checkpoints"]
    if len(ckpts) > args.max_evals > 0:  # evenly spaced, the last one always
        ckpts = [ckpts[round(i * (len(ckpts) - 1) / (args.max_evals - 1))] if args.max_evals > 1
                 else ckpts[-1] for i in range(args.max_evals)]  # fmt: skip
    for i, c in enumerate(ckpts):
        final = i == len(ckpts) - 1
        n = args.final_episodes if final else args.eval_episodes
        if n == 0:
            continue
        e = evaluate(c, run_dir / "train_config.json", n, seed, args)
        curve.append({"step": c["step"], "wall_s": c["wall_s"], "opt_step": c["opt_step"],
                      "final": final, "success_rate": e.get("success_rate"), "episodes": n,
                      "error": e.get("error")})  # fmt: skip
        print(f"  checkpoint {c['opt_step']} (env step {c['step']}): {e}", flush=True)
    r["curve"] = curve
    return r


def to_90(curve: list[dict]) -> tuple[int | None, float | None]:
    hit = next((c for c in curve if (c.get("success_rate") or 0) >= 0.9), None)
    return (None, None) if hit is None else (hit["step"], hit["wall_s"] / 60)


def row(r: dict) -> str:
    curve = r.get("curve") or []
    pts = ", ".join(f"{c['step']}: {'err' if c.get('success_rate') is None else round(100 * c['success_rate'])}"
                    for c in curve)  # fmt: skip
    s90, m90 = to_90(curve)
    fin = next((c for c in reversed(curve) if c.get("final")), None)
    fin_s = (
        "-"
        if not fin or fin.get("success_rate") is None
        else f"{100 * fin['success_rate']:.0f}% of {fin['episodes']}"
    )
    procs = "; ".join(f"{k} {v['cpu_pct']:.0f}% {v['rss_max_mb'] or 0:.0f} MiB"
                      for k, v in sorted((r.get("procs") or {}).items()) if v.get("cpu_pct") is not None)  # fmt: skip

    def f(x, d=1):
        return "-" if x is None else f"{x:.{d}f}"

    status = r["status"] + (
        ""
        if not r.get("errors")
        else f" ({'; '.join(f'{k}: {v}' for k, v in r['errors'].items())})"
    )
    return (f"| {r['system']} | {r['seed']} | {status} | {r.get('env_steps')} | {r['wall_s'] / 60:.1f} | "
            f"{pts or '-'} | {s90 if s90 is not None else '-'} | {f(m90)} | {fin_s} | "
            f"{f(r.get('updates_per_s'))} | {f(r.get('actor_steps_per_s'))} | {procs or '-'} | "
            f"{'-' if r.get('lost') is None else r['lost']} | {kill_note(r)} |")  # fmt: skip


HEADER = (
    "| system | seed | status | env steps | wall (min) | success % at env step (evaluations) | "
    "env steps to 90% | min to 90% | final | learner updates/s | actor env steps/s | "
    "CPU (% of a core) and peak RSS per process | lost | actor killed (kill -9) |\n"
    + "|---" * 14
    + "|"
)


def plot(results: list[dict], path: Path) -> Path:
    """Success against env steps and against wall-clock minutes, a line per run, a colour
    per system."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    colours = dict(zip(SYSTEMS, ["tab:gray", "tab:orange", "tab:red", "tab:blue"], strict=True))
    seen: set[str] = set()
    for r in results:
        pts = [c for c in r.get("curve") or [] if c.get("success_rate") is not None]
        if not pts:
            continue
        label = None if r["system"] in seen else r["system"]
        seen.add(r["system"])
        for ax, x in zip(axes, ([c["step"] or 0 for c in pts], [c["wall_s"] / 60 for c in pts]),
                         strict=True):  # fmt: skip
            ax.plot(x, [100 * c["success_rate"] for c in pts], "o-", lw=1.2, ms=3,
                    color=colours[r["system"]], label=label, alpha=0.8)  # fmt: skip
    axes[0].set_xlabel("env steps")
    axes[1].set_xlabel("wall-clock (min, from the first process start)")
    axes[0].set_ylabel("success %")
    for ax in axes:
        ax.axhline(90, color="k", lw=0.5, ls=":")
        ax.grid(alpha=0.3)
    if seen:
        axes[0].legend(loc="lower right", fontsize=8)
    fig.suptitle("gym-hil PandaPickCube: LeRobot's HIL-SERL vs hilserve (a line per seed)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _med(xs: list[float], fmt: str) -> str:
    import statistics

    return "-" if not xs else format(statistics.median(xs), fmt)


def _med_bound(xs: list[tuple[float, bool]], fmt: str) -> str:
    """The lower median of (value, short) pairs, marked '>' where it is a lower bound."""
    if not xs:
        return "-"
    v, short = sorted(xs)[(len(xs) - 1) // 2]
    return ("> " if short else "") + format(v, fmt)


def medians(results: list[dict]) -> str:
    """Per system: median over seeds of env steps and minutes to 90% (a run that never got
    there counts as its whole budget, marked '>'), final success, actor env steps/s."""
    lines = ["| system | seeds | env steps to 90% (median) | min to 90% (median) | final success "
             "% (median) | actor env steps/s (median) |", "|---|---|---|---|---|---|"]  # fmt: skip
    for system in SYSTEMS:
        rs = [r for r in results if r["system"] == system]
        if not rs:
            continue
        steps, mins = [], []
        for r in rs:
            if r["status"] == "failed" and not r.get("curve"):
                continue  # no evaluation to count (its row says why)
            s90, m90 = to_90(r.get("curve") or [])
            short = s90 is None  # never at 90%: at least the whole run
            if short:
                s90, m90 = r.get("env_steps") or 0, r["wall_s"] / 60
            steps.append((s90, short))
            mins.append((m90, short))
        fins = [c["success_rate"] for r in rs for c in r.get("curve") or []
                if c.get("final") and c.get("success_rate") is not None]  # fmt: skip
        sps = [r["actor_steps_per_s"] for r in rs if r.get("actor_steps_per_s")]
        lines.append(f"| {system} | {len(rs)} | {_med_bound(steps, '.0f')} | {_med_bound(mins, '.1f')} | "
                     f"{_med([100 * f for f in fins], '.0f')} | {_med(sps, '.2f')} |")  # fmt: skip
    return "\n".join(lines)


def report(results: list[dict], out: Path, img: Path | None) -> str:
    from benchmarks.common import machine

    (out / "results.json").write_text(json.dumps(results, indent=2, default=str))
    table = f"{machine()}\n\n{medians(results)}\n\n{HEADER}\n" + "\n".join(row(r) for r in results)
    (out / "table.md").write_text(table + "\n")
    if img is not None:
        print(f"curves: {plot(results, img)}")
    return table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("runs/bench/versus"))
    ap.add_argument("--systems", nargs="+", default=list(SYSTEMS), choices=SYSTEMS)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--steps", type=int, default=2000, help="env steps per run")
    ap.add_argument("--minutes", type=float, default=10.0, help="wall-clock bound per run")
    ap.add_argument("--demos", type=int, default=20, help="expert demos (noise 0.2)")
    ap.add_argument("--eval-every", type=int, default=500, help="hilserve: env steps")
    ap.add_argument("--eval-episodes", type=int, default=20)
    ap.add_argument("--final-episodes", type=int, default=50)
    ap.add_argument("--pacing", default="realtime", choices=["realtime", "lockstep"])
    ap.add_argument("--save-freq", type=int, default=1000, help="LeRobot: optimisation steps")
    ap.add_argument("--max-evals", type=int, default=5, help="LeRobot checkpoints evaluated")
    ap.add_argument("--lerobot-timeout", type=float, default=None, help="hard timeout (s)")
    ap.add_argument("--start-timeout", type=float, default=180.0, help="LeRobot learner's start")
    ap.add_argument("--grace", type=float, default=30.0, help="LeRobot: SIGINT -> SIGKILL (s)")
    ap.add_argument("--eval-timeout", type=float, default=600.0)
    ap.add_argument("--gl", default=os.environ.get("MUJOCO_GL", "egl"), help="MUJOCO_GL")
    ap.add_argument("--kill-actor-at", type=float, default=None,
                    help="kill -9 each system's actor this many s into its run (then hilserve's "
                    "runner restarts it; LeRobot's is started again, as a user would)")  # fmt: skip
    ap.add_argument("--img", type=Path, default=Path("docs/img/versus_lerobot.png"))
    ap.add_argument("--report", action="store_true",
                    help="run nothing: the table and PNG from the finished runs in --out")  # fmt: skip
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    if args.report:
        done = sorted(args.out.glob("*-s*/result.json"))
        results = [refigure(json.loads(d.read_text()), d.parent) for d in done]
        results.sort(key=lambda r: (r["seed"], SYSTEMS.index(r["system"])))
        print(report(results, args.out, args.img))
        return
    demos = record_demos_once(args.out, args.demos)
    results = []
    for seed in args.seeds:
        for system in args.systems:
            run_dir = args.out / f"{system}-s{seed}"
            done = run_dir / "result.json"
            if done.exists():
                results.append(json.loads(done.read_text()))
                continue
            print(f"[{time.strftime('%H:%M:%S')}] {system} seed {seed}", flush=True)
            if system == "hilserve":
                r = run_hilserve(run_dir, demos, seed, args)
            else:
                r = run_lerobot_evaluated(run_dir, demos, seed, system.split("-")[1], args)
            r["args"] = {k: str(v) for k, v in vars(args).items()}
            done.write_text(json.dumps(r, indent=2, default=str))
            print(f"  {r['status']} {r.get('errors') or ''}", flush=True)
            results.append(r)
    print(report(results, args.out, args.img))


if __name__ == "__main__":
    main()
