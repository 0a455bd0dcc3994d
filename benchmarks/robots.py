"""Several robots per job on this machine: aggregate env steps/s, learner updates/s, lost
transitions and each process's CPU share with 1, 2 and 4 robots (lockstep and realtime
pacing, the learner's UTD ratio held), and the weights broadcast to every actor (the
publish -> swap latency per actor, the policy lag of the transitions in versions).

    .venv/bin/python -m benchmarks.robots --out runs/bench/robots [--robots 1 2 4] \
        [--steps 3000] [--pacing lockstep realtime]
    .venv/bin/python -m benchmarks.robots --learning --out runs/bench/robots_learning \
        [--robots 1 2] [--steps 20000] [--seeds 0]

Each job runs ``--steps`` env steps in all (every robot's), after the learner's demo
pre-training; the rates are taken over the training window only (from the first to the
last transition in the learner). Writes ``results.json`` and prints the table for
docs/BENCHMARKS.md. With 2 cores the aggregate cannot scale far: the table says what each
process costs, from which a machine with more cores is projected (one robot + actor pair
per core beside the learner's).

``--learning``: the same total env steps with 1 and with 2 robots on lift (20 noisy demos,
periodic evaluations of 20 episodes, a final one of 50): env steps and wall-clock to the
first evaluation at >= 90%, and the final success.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import numpy as np


def job_config(n: int, demos: str, args, seed: int = 0, pacing: str = "lockstep"):
    from learners.config import JobConfig

    if args.learning:
        return JobConfig(task="lift", datasets=[demos], steps=args.steps, num_actors=n,
                         seed=seed, cpu_placement="none",
                         eval={"every": 2500, "episodes": 20, "final_episodes": 50})  # fmt: skip
    return JobConfig(
        task="lift", datasets=[demos], steps=args.steps, num_actors=n, seed=0,
        eval={"every": 0, "episodes": 0, "final_episodes": 0},
        learner={"pretrain_steps": 200}, cpu_placement="none", pacing=pacing,
    )  # fmt: skip


def run_dir_of(n: int, out: Path, args, seed: int = 0, pacing: str = "lockstep") -> Path:
    if args.learning:
        return out / f"robots{n}_s{seed}"
    return out / (f"robots{n}" if pacing == "lockstep" else f"robots{n}-{pacing}")


def run_one(n: int, demos: str, out: Path, args, seed: int = 0, pacing: str = "lockstep") -> dict:
    from service.runner import JobRunner

    run_dir = run_dir_of(n, out, args, seed, pacing)
    if (run_dir / "summary.json").exists():
        return json.loads((run_dir / "summary.json").read_text())
    t = time.time()
    cfg = job_config(n, demos, args, seed, pacing)
    res = JobRunner(f"bench-robots{n}-s{seed}", cfg, run_dir, progress=False).run()
    print(f"[{time.strftime('%H:%M:%S')}] {n} robots ({pacing}): ok={res.ok} {res.reason or ''} "
          f"({time.time() - t:.0f} s)", flush=True)  # fmt: skip
    return res.summary


def actor_swaps(run_dir: Path) -> dict[int, list[tuple[float, float]]]:
    """Per actor, its swaps (publish -> in use, publish -> arrived; ms) from the report it
    prints at its end (the last JSON object of its log), each actor's first swap left out:
    that one is of the weights it asked for at its start, not a broadcast."""
    out = {}
    for log in sorted((run_dir / "logs").glob("actor-*.log")):
        text = log.read_text()
        start = text.rfind("\n{\n")
        if start < 0:
            continue
        report = json.loads(text[start:])
        out[int(log.stem.split("-")[1])] = [tuple(s) for s in report.get("swaps_ms", [])[1:]]
    return out


def p99(xs) -> float | None:
    return float(np.percentile(xs, 99)) if len(xs) else None


def figures(n: int, summary: dict, run_dir: Path, pacing: str) -> dict:
    """The table's figures from a job's summary and metrics."""
    from learners.learner import per_actor
    from learners.metrics import read_metrics

    rows = read_metrics(run_dir / "metrics.jsonl")
    eps = [r for r in rows if r["kind"] == "episode"]
    train = [r for r in rows if r["kind"] == "train"]
    hb = summary["heartbeats"]
    learner = hb["learner/0"]["counters"]
    # collection: from the first episode's start to the last episode's end (the actors'
    # pace); the job: from the first episode's start to the end of the final sync, when the
    # learner holds every transition with every update due (its UTD held)
    t0 = min(r["time"] - r["wall_s"] for r in eps)
    t1 = max(r["time"] for r in eps)
    done = max(  # a job stopped before its actors were done: its last row
        (r["time"] for r in rows if r["kind"] == "event" and r["event"] == "actors done"),
        default=max(r["time"] for r in rows),
    )
    wall, job_wall = t1 - t0, done - t0
    cpu = {}
    for name, h in hb.items():
        c = h.get("counters", {})
        if "cpu_ms" in c:
            cpu[name] = c["cpu_ms"] / 1e3
    swaps = actor_swaps(run_dir)
    pooled = [s for sw in swaps.values() for s in sw]
    acct = per_actor(learner)
    lag_mean = [a["lag_mean"] for a in acct.values() if a["lag_mean"] is not None]
    return {
        "robots": n,
        "pacing": pacing,
        "env_steps": learner["transitions"],
        "collect_wall_s": wall,
        "job_wall_s": job_wall,
        "collect_steps_per_s": learner["transitions"] / wall,
        "job_steps_per_s": learner["transitions"] / job_wall,
        "per_robot_steps_per_s": [a["transitions"] / wall for a in acct.values()],
        "updates": learner["updates"],
        "updates_per_s": statistics.median(r["updates_per_s"] for r in train),
        "cpu_ms_per_step": {
            role: 1e3
            * sum(v for k, v in cpu.items() if k.startswith(role))
            / max(learner["transitions"], 1)
            for role in ("robot", "actor", "recorder")
        },
        "learner_cpu_ms_per_update": 1e3 * cpu.get("learner/0", 0) / max(learner["updates"], 1),
        "actor_wait_s": sum(
            h.get("counters", {}).get("learner_wait_ms", 0)
            for k, h in hb.items()
            if k.startswith("actor/")
        )
        / 1e3,
        "utd": learner["updates"] / max(learner["transitions"], 1),
        "lost": learner["lost"],
        "duplicates": learner["duplicates"],
        "cpu_s": cpu,
        "swaps": len(pooled),
        "swap_p99_ms_per_actor": {i: p99([a for a, _ in sw]) for i, sw in swaps.items()},
        "swap_p50_ms": float(np.median([a for a, _ in pooled])) if pooled else None,
        "swap_p99_ms": p99([a for a, _ in pooled]),
        "swap_max_ms": max((a for a, _ in pooled), default=None),
        "delivery_p99_ms": p99([b for _, b in pooled]),
        "lag_mean": statistics.fmean(lag_mean) if lag_mean else None,
        "lag_max": max((a["lag_max"] for a in acct.values()), default=None),
        "train_rows": len(train),
    }


def learning_row(n: int, seed: int, s: dict, run_dir: Path) -> dict:
    """Steps and minutes to 90% (the first evaluation at >= 90%), the final success."""
    from learners.metrics import read_metrics

    rows = read_metrics(run_dir / "metrics.jsonl")
    t0 = min(r["time"] for r in rows)
    at90 = next((e for e in s["evals"] if e["success_rate"] >= 0.9 and not e.get("final")), None)
    wall90 = None
    if at90 is not None:  # when that evaluation's row was written
        match = [r for r in rows if r["kind"] == "eval" and r["step"] == at90["step"]]
        wall90 = (match[0]["time"] - t0) / 60 if match else None
    final = s["final_eval"] or {}
    return {"robots": n, "seed": seed, "steps_to_90": s["steps_to_90"],
            "minutes_to_90": wall90, "final": final.get("success_rate"),
            "final_episodes": final.get("episodes"), "wall_min": s["wall_s"] / 60,
            "env_steps": s.get("env_steps"), "initial": (s.get("initial_eval") or {}).get(
                "success_rate")}  # fmt: skip


def learning(args, demos: str) -> None:
    rows = []
    for seed in args.seeds:
        for n in args.robots:
            s = run_one(n, demos, args.out, args, seed)
            if s.get("ok"):
                rows.append(learning_row(n, seed, s, args.out / f"robots{n}_s{seed}"))
    (args.out / "results.json").write_text(json.dumps(rows, indent=2))
    print(
        "| robots | seed | success at step 0 | env steps to 90% | minutes to 90% | final "
        "(of 50) | wall (min) |\n|---|---|---|---|---|---|---|"
    )
    for r in rows:
        m90 = "-" if r["minutes_to_90"] is None else f"{r['minutes_to_90']:.1f}"
        print(f"| {r['robots']} | {r['seed']} | {r['initial']} | {r['steps_to_90']} | {m90} | "
              f"{r['final']} | {r['wall_min']:.1f} |")  # fmt: skip


def _ms(x: float | None) -> str:
    return "-" if x is None else f"{x:.1f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("runs/bench/robots"))
    ap.add_argument("--robots", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--demos", type=Path, default=None)
    ap.add_argument("--learning", action="store_true", help="learning with 1 vs 2 robots")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--pacing", nargs="+", default=["lockstep", "realtime"],
                    choices=["lockstep", "realtime"])  # fmt: skip
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    demos = args.demos or args.out / "demos"
    if not demos.exists():
        from demos.dataset import record_demos

        record_demos("lift", 20, demos, noise=0.1, seed=0)
    if args.learning:
        return learning(args, str(demos))
    results = []
    for pacing in args.pacing:
        for n in args.robots:
            s = run_one(n, str(demos), args.out, args, pacing=pacing)
            if s.get("ok"):
                results.append(figures(n, s, run_dir_of(n, args.out, args, pacing=pacing), pacing))
    (args.out / "results.json").write_text(json.dumps(results, indent=2))
    print(f"\n{os.cpu_count()} CPUs")
    print(
        "| pacing | robots | env steps/s, UTD held (job) | collected (actors' pace) | per robot | "
        "learner updates/s | UTD | lost | swaps: n, in use p50 / p99 ms (worst actor's p99), arrived p99, max | policy lag mean / max | "
        "CPU ms per env step: robot, actor, recorder; learner per update | actors waiting (s) |"
    )
    print("|---" * 12 + "|")
    for r in results:
        c = r["cpu_ms_per_step"]
        print(f"| {r['pacing']} | {r['robots']} | {r['job_steps_per_s']:.1f} | {r['collect_steps_per_s']:.1f} | "
              f"{', '.join(f'{x:.0f}' for x in r['per_robot_steps_per_s'])} | "
              f"{r['updates_per_s']:.1f} | {r['utd']:.2f} | {r['lost']} | "
              f"{r['swaps']}, {_ms(r['swap_p50_ms'])} / {_ms(r['swap_p99_ms'])} "
              f"({_ms(max(r['swap_p99_ms_per_actor'].values()))}), {_ms(r['delivery_p99_ms'])}, "
              f"{_ms(r['swap_max_ms'])} | "
              f"{r['lag_mean'] and round(r['lag_mean'], 2)} / {r['lag_max']} | "
              f"{c['robot']:.1f}, {c['actor']:.1f}, {c['recorder']:.1f}; "
              f"{r['learner_cpu_ms_per_update']:.1f} | {r['actor_wait_s']:.0f} |")  # fmt: skip


if __name__ == "__main__":
    main()
