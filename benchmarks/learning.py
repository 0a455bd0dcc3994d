"""Lift sample efficiency: SAC + 20 scripted demos (RLPD mixing, BC pre-training, TD3+BC term)
beside SAC from scratch and BC on the same demos, several seeds, two runs at a time.

    .venv/bin/python -m benchmarks.learning --out runs/bench/learning [--seeds 0 1 2] [--steps 30000]
    .venv/bin/python -m benchmarks.learning --out runs/bench/ablation --methods ablations --seeds 0
    .venv/bin/python -m benchmarks.learning --out runs/bench/link --methods link --seeds 0 1 2

``--methods link`` runs the same recipe in one process and as a whole ``hilserve run`` job
(robot, actor, learner and recorder as separate processes over zenoh on loopback), the same
seeds, demos and evaluation seeds, in one run.

Writes per-run directories, ``results.json``, ``results.md`` (the table for docs/BENCHMARKS.md)
and ``curves.png``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import statistics
import time
from pathlib import Path

# name -> (how it runs: "train" in one process or "link" as a whole job over zenoh, the
# JobConfig fields it sets over the benchmark's own)
Method = tuple[str, dict]
METHODS: dict[str, Method] = {
    "sac+demos": ("train", {}),
    "sac scratch": (
        "train",
        {
            "datasets": [],
            "learner": {
                "pretrain_steps": 0,
                "random_steps": 1000,
                "learning_starts": 1000,
                "bc_alpha": 0.0,
            },
        },
    ),
    "bc": ("train", {"learner": {"algo": "bc"}}),
}
# Variants of the recipe that measured worse (AWR, IBRL's proposal, a residual actor, success
# replay, the gripper from BC only, init_std, a success bonus) were removed from the code
# after their runs; docs/BENCHMARKS.md keeps their results, and e4ff114 their code.
ABLATIONS: dict[str, Method] = {
    "sac+demos (default)": METHODS["sac+demos"],
    "- BC term (bc_alpha 0)": ("train", {"learner": {"bc_alpha": 0.0}}),
    "- BC pre-training": ("train", {"learner": {"pretrain_steps": 0}}),
    "- LayerNorm critics": ("train", {"learner": {"layer_norm": False}}),
    "bf16 learner": ("train", {"learner": {"precision": "bf16"}}),
    "+ 10 critics, subset 2": ("train", {"learner": {"num_critics": 10, "critic_subset": 2}}),
    "+ dense reward": ("train", {"reward": "dense"}),
}
# The same recipe as a whole job over the link: JobRunner, as `hilserve run` starts it.
LINK: dict[str, Method] = {
    "sac+demos": METHODS["sac+demos"],
    "sac+demos over the link": ("link", {}),
}
LINK_ABLATIONS: dict[str, Method] = {
    "sac+demos over the link without the safety layer": (
        "link",
        {"actor": {"safety": {"enabled": False}}},
    ),
    # fresher weights and data: publish every 10 updates (default 50), ship every 8
    # transitions (default 64)
    "sac+demos over the link with tight sync": (
        "link",
        {"actor": {"batch_size": 8}, "publish_every": 10},
    ),
}


def job_config(job: dict):
    """The run's JobConfig: the benchmark's task, demos, budget, seed and evaluations, with
    the method's fields over them (BC: its gradient-step budget and evaluation interval)."""
    from learners.config import JobConfig, merged

    _, over = job["method"]
    bc = over.get("learner", {}).get("algo") == "bc"
    base = {
        "task": "lift", "datasets": [job["demos"]], "seed": job["seed"],
        "steps": job["bc_steps"] if bc else job["steps"],
        "eval": {"every": job["bc_eval_every"] if bc else job["eval_every"],
                 "episodes": job["episodes"], "final_episodes": job["episodes"]},
    }  # fmt: skip
    return JobConfig.model_validate(merged(base, over))


def _run(job: dict) -> dict:
    import torch

    t = time.time()
    cfg = job_config(job)
    if job["method"][0] == "link":
        from service.runner import JobRunner

        job_id = f"bench-{Path(job['dir']).name}".replace("+", "-")  # letters, digits, _ and -
        result = JobRunner(job_id, cfg, job["dir"], progress=False).run()
        if not result.ok:
            raise RuntimeError(f"{job['name']} seed {job['seed']}: {result.reason}")
        summary = result.summary
    else:
        from learners.trainer import train

        torch.set_num_threads(1)
        summary = train(cfg, job["dir"], progress=False)
    summary = {**summary, "name": job["name"], "seed": job["seed"], "dir": job["dir"]}
    summary["wall_s"] = time.time() - t
    lost = f" lost {summary['lost_transitions']}" if "lost_transitions" in summary else ""
    print(f"[{time.strftime('%H:%M:%S')}] {job['name']} seed {job['seed']}: final "
          f"{summary['final_eval']['success_rate']:.2f} steps_to_90 {summary.get('steps_to_90')}"
          f"{lost} ({summary['wall_s']:.0f}s)", flush=True)  # fmt: skip
    return summary


def _evals(run_dir: str) -> list[dict]:
    from learners.metrics import read_metrics

    return [r for r in read_metrics(Path(run_dir) / "metrics.jsonl") if r["kind"] == "eval"]


def _stays(
    evals: list[dict], step: int | None, threshold: float = 0.9, slack: float = 0.1
) -> bool | None:
    """After first reaching the threshold, does every later evaluation stay within ``slack``?"""
    if step is None:
        return None
    return all(e["success_rate"] >= threshold - slack for e in evals if e["step"] >= step)


def is_offline(name: str) -> bool:
    over = {**METHODS, **ABLATIONS, **LINK, **LINK_ABLATIONS}[name][1]
    return over.get("learner", {}).get("algo") == "bc"


def summarise(results: list[dict], names: list[str]) -> str:
    rows = [
        "| method | seeds | env steps to >= 90% (median; per seed) | final success (median) | "
        "peak success | stays >= 80% after | cycle time (s) | wall-clock per run (median) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name in names:
        rs = [r for r in results if r["name"] == name]
        if not rs:
            continue
        evs = [_evals(r["dir"]) for r in rs]
        steps = [r.get("steps_to_90") for r in rs]
        reached = [s for s in steps if s is not None]
        offline = is_offline(name)
        if offline:
            med = "n/a (offline, no env steps)"
        elif len(reached) == len(steps):
            med = f"{statistics.median(steps):,.0f}"
        else:
            med = f"{len(reached)}/{len(steps)} reached" if reached else "not reached"
        per_seed = "-" if offline else ", ".join("-" if s is None else f"{s:,}" for s in steps)
        final = statistics.median(r["final_eval"]["success_rate"] for r in rs)
        peak = statistics.median(max(e["success_rate"] for e in ev) for ev in evs)
        stays = [_stays(ev, s) for ev, s in zip(evs, steps, strict=True)]
        stays_txt = (
            "-"
            if all(s is None for s in stays)
            else f"{sum(bool(s) for s in stays)}/{len(reached)}"
        )
        cycles = [r["final_eval"]["cycle_time_s"] for r in rs if r["final_eval"]["cycle_time_s"]]
        cyc = f"{statistics.median(cycles):.2f}" if cycles else "-"
        wall = statistics.median(r["wall_s"] for r in rs)
        rows.append(
            f"| {name} | {len(rs)} | {med} ({per_seed}) | {final:.0%} | {peak:.0%} | {stays_txt} | {cyc} | {wall / 60:.1f} min |"
        )
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", default="runs/bench/learning")
    ap.add_argument(
        "--methods", default="main", help="main | ablations | link | comma-separated names"
    )
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--steps", type=int, default=30_000)
    ap.add_argument("--eval-every", type=int, default=2_500)
    ap.add_argument("--episodes", type=int, default=50, help="evaluation episodes")
    ap.add_argument("--bc-steps", type=int, default=20_000)
    ap.add_argument(
        "--demos", default=None, help="dataset root (default: record 20 into OUT/demos)"
    )
    ap.add_argument(
        "--demo-mistakes",
        type=float,
        default=0.0,
        help="share of recorded demos with a premature grasp and its recovery",
    )
    ap.add_argument(
        "--scratch-seeds",
        type=int,
        nargs="+",
        default=None,
        help="seeds of 'sac scratch' (default: --seeds)",
    )
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--summarise-only", action="store_true", help="rebuild the table from finished runs in OUT"
    )
    args = ap.parse_args()

    table = {"main": METHODS, "ablations": ABLATIONS, "link": LINK}.get(args.methods)
    if table is None:
        every = {**METHODS, **ABLATIONS, **LINK, **LINK_ABLATIONS}
        table = {n: every[n] for n in args.methods.split(",")}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    demos = args.demos or str(out / "demos")
    from demos.dataset import record_demos

    recipe = {"noise": 0.1, "seed": 0, "mistakes": args.demo_mistakes}
    if not Path(demos, "meta", "info.json").exists():
        print(record_demos("lift", 20, demos, **recipe))
    # The same 20 episodes with robosuite's shaped reward, for the dense-reward methods.
    dense_demos = str(Path(demos).with_name(Path(demos).name + "_dense"))
    if (
        any(m[1].get("reward") == "dense" for m in table.values())
        and not Path(dense_demos, "meta", "info.json").exists()
    ):
        print(record_demos("lift", 20, dense_demos, reward="dense", **recipe))
    jobs = [
        {
            "name": name,
            "method": m,
            "seed": seed,
            "demos": dense_demos if m[1].get("reward") == "dense" else demos,
            "steps": args.steps,
            "eval_every": args.eval_every,
            "episodes": args.episodes,
            "bc_steps": args.bc_steps,
            "bc_eval_every": max(args.bc_steps // 8, 1),
            "dir": str(out / f"{name.replace(' ', '_')}_s{seed}"),
        }
        for name, m in table.items()
        for seed in (
            args.scratch_seeds if name == "sac scratch" and args.scratch_seeds else args.seeds
        )
    ]
    # The first method's seeds first (the headline figure), then the short BC runs.
    first = next(iter(table))
    jobs.sort(key=lambda j: (j["name"] != first, not is_offline(j["name"])))
    if any(m[0] == "link" for m in table.values()):  # each seed's pair side by side
        jobs.sort(key=lambda j: j["seed"])
    if args.summarise_only:
        results = []
        for j in jobs:
            f = Path(j["dir"]) / "summary.json"
            if f.exists():
                results.append(
                    {
                        **json.loads(f.read_text()),
                        "name": j["name"],
                        "seed": j["seed"],
                        "dir": j["dir"],
                    }
                )
    else:
        with mp.get_context("spawn").Pool(args.workers) as pool:
            results = pool.map(_run, jobs, chunksize=1)
    (out / "results.json").write_text(json.dumps(results, indent=2))
    md = summarise(results, list(table))
    (out / "results.md").write_text(md + "\n")
    from learners.plots import plot_curves

    # Offline methods (BC) use no env steps: drawn as their median final success.
    groups = {
        n: [Path(r["dir"]) / "metrics.jsonl" for r in results if r["name"] == n]
        for n in table
        if not is_offline(n)
    }
    hlines = {
        f"{n} (offline, median final)": statistics.median(
            r["final_eval"]["success_rate"] for r in results if r["name"] == n
        )
        for n in table
        if is_offline(n) and any(r["name"] == n for r in results)
    }
    plot_curves(
        groups,
        out / "curves.png",
        title="lift, 20 scripted demos: deterministic eval success (median, range)",
        hlines=hlines,
    )
    print(md)


if __name__ == "__main__":
    main()
