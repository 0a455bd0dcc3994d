"""PPO beside SAC on a robot task (issue #11, item 5), as the lecture frames them: on lift,
SAC + demos (the job's defaults: RLPD mixing, pre-training on the demos), PPO from scratch,
and PPO started from behaviour cloning on the same demos (``learner.bc_init_steps``). Each
run is ``hilserve train`` (env and learner in one process), one after the other.

    .venv/bin/python -m benchmarks.ppo_vs_sac --out runs/bench/ppo_vs_sac [--seeds 0 1 2]
        [--methods sac ppo "ppo + bc init"] [--sac-steps 30000] [--ppo-steps 300000]
        [--eval-every 5000] [--episodes 20] [--final-episodes 50] [--reward sparse]

Every method gets the same 20 noisy scripted demos (noise 0.1, as the results table's);
PPO from scratch takes none. Per run: each evaluation's success against env steps and
against wall-clock (evaluations' own time left out), env steps and minutes to the first
evaluation at >= 90%, the final success; ``results.json``, ``results.md`` and
``curves.png``. Resumable: a run with its ``summary.json`` is not run again.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

from benchmarks.common import machine
from benchmarks.table import DEMOS, demos_for

METHODS: dict[str, dict] = {
    "sac": {"learner": {"algo": "sac"}},
    "ppo": {"learner": {"algo": "ppo"}},
    "ppo + bc init": {"learner": {"algo": "ppo", "bc_init_steps": 5000}},
    "ppo + bc init, std 1": {
        "learner": {"algo": "ppo", "bc_init_steps": 5000, "bc_init_std": "keep"}
    },
    "ppo + bc init, kl 0.02": {
        "learner": {"algo": "ppo", "bc_init_steps": 5000, "target_kl": 0.02}
    },
    "ppo + bc init + demo bc": {
        "learner": {
            "algo": "ppo",
            "bc_init_steps": 5000,
            "demo_bc_coef": 0.3,
            "demo_bc_decay": 0.95,
        }
    },
}
"""Each method's job over the defaults (PPO's are CleanRL's continuous ones; 5,000 cloning
steps as the results table's BC row). ``ppo + bc init, std 1`` is the ablation of the cloned
start's std: the initial std 1 kept instead of fitted to the demos (``bc_init_std``).
``ppo + bc init, kl 0.02`` stops an update's epochs once its KL to the rollout's policy
passes 1.5 x 0.02 (``target_kl``; SB3's rule). ``ppo + bc init + demo bc`` keeps a BC term
on the demos in PPO's loss after cloning (``demo_bc_coef`` 0.3 ~ DAPG's lambda0 0.1 times
the largest normalised advantage, decaying by its lambda1 0.95 an update)."""


def run_one(method: str, seed: int, demos: Path, run_dir: Path, args) -> dict:
    """The run's summary and its evaluation rows (run once; read back after)."""
    summary = run_dir / "summary.json"
    if not summary.exists():
        run_dir.mkdir(parents=True, exist_ok=True)
        doc = json.loads(json.dumps(METHODS[method]))
        algo = doc["learner"]["algo"]
        doc |= {"task": args.task, "seed": seed, "reward": args.reward,
                "steps": args.sac_steps if algo == "sac" else args.ppo_steps,
                "eval": {"every": args.eval_every, "episodes": args.episodes,
                         "final_episodes": args.final_episodes}}  # fmt: skip
        if algo == "sac" or doc["learner"].get("bc_init_steps"):
            doc["datasets"] = [str(demos)]
        cfg = run_dir / "job_request.json"
        cfg.write_text(json.dumps(doc, indent=2))
        print(f"{method} seed {seed}: {doc['steps']} env steps -> {run_dir}", flush=True)
        subprocess.run([sys.executable, "-m", "service.cli", "train", "--config", str(cfg),
                        "--out", str(run_dir)], check=True, stdout=subprocess.DEVNULL)  # fmt: skip
    rows = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    evals = [r for r in rows if r["kind"] == "eval"]
    s = json.loads(summary.read_text())
    curve = [(e["step"], (e["wall_s"] - e.get("eval_s", 0.0)) / 60, e["success_rate"])
             for e in evals]  # fmt: skip
    first = next(((st, m) for st, m, sr in curve if sr >= 0.9), (None, None))
    return {"method": method, "seed": seed, "curve": curve, "steps_to_90": first[0],
            "minutes_to_90": first[1], "final": s["final_eval"]["success_rate"],
            "env_steps": evals[-1]["step"] if evals else None,
            "wall_min": s["wall_s"] / 60, "train_min": (s["wall_s"] - s.get("eval_s", 0)) / 60}  # fmt: skip


def _med(xs):
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if xs else None


def report(results: list[dict], args) -> str:
    def f(x, spec):
        return "-" if x is None else format(x, spec)

    lines = [
        f"lift, {args.reward} reward, {DEMOS} noisy demos; evaluations of {args.episodes} "
        f"episodes every {args.eval_every} env steps, final {args.final_episodes}; "
        f"{machine()}",
        "",
        "| method | seeds | final success (median; per seed) | env steps to 90% (median; per "
        "seed) | minutes to 90%, training only | env steps run | wall-clock, min |",
        "|---|---|---|---|---|---|---|",
    ]
    for m in args.methods:
        rs = [r for r in results if r["method"] == m]
        if not rs:
            continue
        finals = " / ".join(f"{r['final']:.2f}" for r in rs)
        steps = " / ".join(f(r["steps_to_90"], "d") for r in rs)
        reached = [r for r in rs if r["steps_to_90"] is not None]
        lines.append(
            f"| {m} | {len(rs)} | {_med([r['final'] for r in rs]):.2f} ({finals}) | "
            f"{f(_med([r['steps_to_90'] for r in reached]), '.0f')} ({steps}) | "
            f"{f(_med([r['minutes_to_90'] for r in reached]), '.1f')} | "
            f"{rs[0]['env_steps']} | {_med([r['wall_min'] for r in rs]):.1f} |"
        )
    return "\n".join(lines) + "\n"


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    colors = {m: f"C{i}" for i, m in enumerate(METHODS)}
    for r in results:
        steps, mins, sr = zip(*r["curve"], strict=True) if r["curve"] else ((), (), ())
        label = r["method"] if r["seed"] == min(x["seed"] for x in results) else None
        axes[0].plot(steps, sr, color=colors[r["method"]], label=label, alpha=0.8)
        axes[1].plot(mins, sr, color=colors[r["method"]], alpha=0.8)
    ends = [r["curve"][-1][0] for r in results if r["curve"] and r["curve"][-1][0] > 0]
    wide = bool(ends) and max(ends) > 3 * min(ends)  # runs of very different lengths
    axes[0].set(xlabel="env steps", ylabel="success rate", xscale="symlog" if wide else "linear",
                ylim=(-0.02, 1.02))  # fmt: skip
    axes[1].set(xlabel="minutes of training (evaluations left out)", ylim=(-0.02, 1.02))
    for ax in axes:
        ax.axhline(0.9, color="grey", lw=0.5, ls="--")
    axes[0].legend()
    fig.suptitle("lift: PPO beside SAC + demos (one line per seed)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("runs/bench/ppo_vs_sac"))
    ap.add_argument("--task", default="lift")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    ap.add_argument("--sac-steps", type=int, default=30_000)
    ap.add_argument("--ppo-steps", type=int, default=300_000)
    ap.add_argument("--eval-every", type=int, default=5_000)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--final-episodes", type=int, default=50)
    ap.add_argument("--reward", default="sparse", choices=["sparse", "dense"])
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    demos = demos_for(args.task, args.out)
    results = []
    for seed in args.seeds:
        for m in args.methods:
            run_dir = (
                args.out
                / "runs"
                / f"{m.replace(' ', '_').replace('+', 'p').replace(',', '')}_s{seed}"
            )
            results.append(run_one(m, seed, demos, run_dir, args))
            r = results[-1]
            print(f"{m} seed {seed}: final {r['final']:.2f}, 90% at {r['steps_to_90']} env "
                  f"steps, {r['wall_min']:.1f} min", flush=True)  # fmt: skip
    (args.out / "results.json").write_text(json.dumps(results, indent=2))
    md = report(results, args)
    (args.out / "results.md").write_text(md)
    plot(results, args.out / "curves.png")
    print(md)


if __name__ == "__main__":
    main()
