"""Do scripted interventions speed up learning? Lift with 20 demos, over the zenoh link
(``hilserve run``'s processes), with a simulated human (``interventions: scripted``) and
without, several seeds, one job at a time.

    .venv/bin/python -m benchmarks.interventions --out runs/bench/interventions [--seeds 0 1 2]

Writes a run directory per job, ``results.json``, ``results.md`` (the table for
docs/BENCHMARKS.md) and ``interventions.png`` (evaluation success and intervention rate
against env steps).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

MODES = ("none", "scripted")


def job_config(mode: str, seed: int, demos: str, args):
    from learners.config import JobConfig

    return JobConfig(
        task="lift", steps=args.steps, seed=seed, datasets=[demos], interventions=mode,
        eval={"every": args.eval_every, "episodes": args.episodes,
              "final_episodes": args.episodes},
        human=json.loads(args.human),
    )  # fmt: skip


def run_one(mode: str, seed: int, demos: str, out: Path, args) -> dict:
    from service.runner import JobRunner

    run_dir = out / f"{mode}_s{seed}"
    if (run_dir / "summary.json").exists():  # finished earlier: keep it
        return json.loads((run_dir / "summary.json").read_text()) | {"dir": str(run_dir)}
    t = time.time()
    cfg = job_config(mode, seed, demos, args)
    res = JobRunner(f"iv-{mode}-s{seed}", cfg, run_dir, progress=False).run()
    s = res.summary | {"dir": str(run_dir)}
    print(
        f"[{time.strftime('%H:%M:%S')}] {mode} seed {seed}: ok={res.ok} steps_to_90="
        f"{s['steps_to_90']} final={s['final_eval'] and s['final_eval']['success_rate']} "
        f"({time.time() - t:.0f} s)",
        flush=True,
    )
    return s


def takeover_share(run_dir: str | Path) -> tuple[float, float]:
    """Share of training episodes with a takeover in the first and the last quarter."""
    from learners.metrics import read_metrics

    rows = [r for r in read_metrics(Path(run_dir) / "metrics.jsonl") if r["kind"] == "human"]
    q = max(len(rows) // 4, 1)
    share = lambda part: sum(r["takeovers"] > 0 for r in part) / max(len(part), 1)  # noqa: E731
    return share(rows[:q]), share(rows[-q:])


def episode_rows(run_dir: str | Path) -> list[dict]:
    from learners.metrics import read_metrics

    return [r for r in read_metrics(Path(run_dir) / "metrics.jsonl") if r["kind"] == "episode"]


def intervention_rate(run_dir: str | Path, bin_steps: int) -> tuple[list[int], list[float]]:
    """Intervention steps / env steps per ``bin_steps`` of training."""
    bins: dict[int, list[int]] = {}
    for r in episode_rows(run_dir):
        b = bins.setdefault((r["step"] - 1) // bin_steps, [0, 0])
        b[0] += r["interventions"]
        b[1] += r["length"]
    keys = sorted(bins)
    return [(k + 1) * bin_steps for k in keys], [bins[k][0] / max(bins[k][1], 1) for k in keys]


def plot(results: dict[str, list[dict]], out: Path, bin_steps: int) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7, 6), dpi=110, sharex=True)
    for i, (mode, runs) in enumerate(results.items()):
        for k, s in enumerate(runs):
            ev = s["evals"]
            top.plot([e["step"] for e in ev], [e["success_rate"] for e in ev], color=f"C{i}",
                     alpha=0.9, lw=1.2, marker="o", ms=3,
                     label=f"{mode} (seeds {len(runs)})" if k == 0 else None)  # fmt: skip
            if mode == "scripted":
                x, y = intervention_rate(s["dir"], bin_steps)
                bottom.plot(x, y, color=f"C{i}", alpha=0.5, lw=1)
        if mode == "scripted" and runs:
            curves = [intervention_rate(s["dir"], bin_steps) for s in runs]
            n = min(len(c[0]) for c in curves)
            med = np.median([c[1][:n] for c in curves], axis=0)
            bottom.plot(curves[0][0][:n], med, color=f"C{i}", lw=2.5, label="median")
    top.axhline(0.9, color="grey", lw=0.8, ls="--")
    top.set_ylim(-0.02, 1.02)
    top.set_ylabel("eval success rate")
    top.legend(loc="lower right", fontsize=8)
    top.grid(alpha=0.3)
    top.set_title("lift, 20 demos, over the link: scripted interventions vs none")
    bottom.set_ylabel(f"intervention rate\n(per {bin_steps} env steps)")
    bottom.set_xlabel("training env steps")
    bottom.set_ylim(-0.02, 1.02)
    bottom.grid(alpha=0.3)
    bottom.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


def _median_steps(steps: list[int | None], budget: int) -> str:
    """Median of steps-to-threshold, a run that never got there counting as over budget."""
    ranked = sorted(x if x is not None else float("inf") for x in steps)
    m = ranked[len(ranked) // 2]
    return f"> {budget:,}" if m == float("inf") else f"{m:,.0f}"


def table(results: dict[str, list[dict]], budget: int, bin_steps: int) -> str:
    rows = [
        "| interventions | seeds | env steps to >= 90% (median; per seed) | ... not counting "
        "the evaluation before training | mean eval success "
        "over training (median; per seed) | final success (median) | intervention rate, first"
        f" / last {bin_steps} steps (median) | episodes with a takeover, first / last quarter "
        "(median) | human steps (median) | wall per run |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for mode, runs in results.items():
        if not runs:
            continue
        from learners.evaluation import steps_to_threshold

        steps = [s["steps_to_90"] for s in runs]
        later = [steps_to_threshold([e for e in s["evals"] if e["step"] > 0], 0.9) for s in runs]
        med, med_later = _median_steps(steps, budget), _median_steps(later, budget)
        per_seed = ", ".join("-" if x is None else f"{x:,}" for x in steps)
        per_later = ", ".join("-" if x is None else f"{x:,}" for x in later)
        final = statistics.median(s["final_eval"]["success_rate"] for s in runs)
        means = [statistics.mean(e["success_rate"] for e in s["evals"]) for s in runs]
        mean_txt = f"{statistics.median(means):.0%} ({', '.join(f'{m:.0%}' for m in means)})"
        if mode == "scripted":
            rates = [intervention_rate(s["dir"], bin_steps)[1] for s in runs]
            rate = f"{statistics.median(r[0] for r in rates):.0%} / "
            rate += f"{statistics.median(r[-1] for r in rates):.0%}"
            human = statistics.median(
                sum(r["interventions"] for r in episode_rows(s["dir"])) for s in runs
            )
            human_txt = f"{human:,.0f}"
            shares = [takeover_share(s["dir"]) for s in runs]
            share_txt = f"{statistics.median(a for a, _ in shares):.0%} / "
            share_txt += f"{statistics.median(b for _, b in shares):.0%}"
        else:
            rate, human_txt, share_txt = "-", "0", "-"
        wall = statistics.median(s["wall_s"] for s in runs) / 60
        rows.append(
            f"| {mode} | {len(runs)} | {med} ({per_seed}) | {med_later} ({per_later}) | "
            f"{mean_txt} | {final:.0%} | {rate} | {share_txt} | "
            f"{human_txt} | {wall:.1f} min |"
        )
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", default="runs/bench/interventions")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    ap.add_argument("--steps", type=int, default=20_000)
    ap.add_argument("--eval-every", type=int, default=2_000)
    ap.add_argument("--episodes", type=int, default=20, help="evaluation episodes")
    ap.add_argument("--bin", type=int, default=2_000, help="env steps per intervention-rate bin")
    ap.add_argument("--demos", default=None, help="dataset root (default: record 20 in OUT)")
    ap.add_argument("--human", default="{}", help='HumanConfig overrides, e.g. {"patience": 30}')
    args = ap.parse_args()

    import torch

    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    demos = args.demos or str(out / "demos")
    if not Path(demos, "meta", "info.json").exists():
        from demos.dataset import record_demos

        print(record_demos("lift", 20, demos, noise=0.1, seed=0))
    results: dict[str, list[dict]] = {m: [] for m in args.modes}
    for seed in args.seeds:  # interleaved: a partial run still compares like with like
        for mode in args.modes:
            results[mode].append(run_one(mode, seed, demos, out, args))
            (out / "results.json").write_text(json.dumps(results, indent=2, default=str))
    md = table(results, args.steps, args.bin)
    (out / "results.md").write_text(md + "\n")
    plot(results, out / "interventions.png", args.bin)
    print(md)
    print(f"wrote {out / 'results.md'} and {out / 'interventions.png'}")


if __name__ == "__main__":
    main()
