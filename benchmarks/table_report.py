"""The results table's Markdown and curve PNGs (``benchmarks.table``)."""

from __future__ import annotations

import statistics
from pathlib import Path

LABELS = {"bc": "BC", "sac": "SAC + demos", "sac+human": "SAC + demos + interventions"}


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{x:.0%}"


def _med(xs: list) -> float | None:
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if xs else None


def _steps(xs: list[int | None]) -> str:
    reached = [x for x in xs if x is not None]
    per = ", ".join("-" if x is None else f"{x:,}" for x in xs)
    if len(reached) == len(xs):
        return f"{statistics.median(xs):,.0f} ({per})"
    return f"{len(reached)}/{len(xs)} reached ({per})"


def _json(d: dict | None) -> str:
    import json

    return json.dumps(d or {}, separators=(", ", ": "))


def _groups(runs: list[dict]) -> list[list[dict]]:
    """A task's runs grouped by (method, variant): BC, then each SAC method with its
    defaults before its variants."""
    order = {"bc": 0, "sac": 1, "sac+human": 2}
    keys = sorted({(r["method"], r.get("variant") or "") for r in runs},
                  key=lambda k: (order[k[0]], k[1]))  # fmt: skip
    return [[r for r in runs if (r["method"], r.get("variant") or "") == k] for k in keys]


def row(runs: list[dict]) -> list[str]:
    """One table row from a method's seeds: medians with the per-seed figures beside them."""
    finals = [r["final"]["success_rate"] for r in runs]
    cycles = [r["final"]["cycle_time_s"] for r in runs]
    method = runs[0]["method"]
    variant = runs[0].get("variant")
    cells = [
        LABELS[method] + (f" [{variant}: `{_json(runs[0]['learner'])}`]" if variant else ""),
        f"**{_pct(_med(finals))}** ({', '.join(_pct(f) for f in finals)})",
        f"{_pct(_med([r['step0'] for r in runs]))}",
        "-" if _med(cycles) is None else f"{_med(cycles):.2f}",
        "n/a (offline)" if method == "bc" else _steps([r["stable_90"] for r in runs]),
        f"{_med([r['wall_s'] for r in runs]) / 60:.0f} min",
    ]
    if method == "sac+human":
        cells.append(
            f"{_pct(_med([r['human_share_first'] for r in runs]))} -> "
            f"{_pct(_med([r['human_share_last'] for r in runs]))}, "
            f"{_med([r['human_steps'] for r in runs]):,.0f} steps"
        )
    else:
        cells.append("-")
    return cells


HEADER = (
    "| method | final success, fresh seeds (median; per seed) | step 0 | cycle time (s) | "
    "env steps to stable 90% (median; per seed) | wall-clock per run | human share of steps "
    "(first -> last 10%), total |\n|---|---|---|---|---|---|---|"
)


def plot_task(task: str, runs: list[dict], out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 3.6), dpi=110)
    colors = iter(["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown"])
    for group in _groups(runs):
        method, variant = group[0]["method"], group[0].get("variant")
        if method == "bc":
            continue
        color = next(colors, "black")
        for k, r in enumerate(group):
            steps, succ = zip(*r["curve"], strict=True) if r["curve"] else ((), ())
            label = LABELS[method] + (f" [{variant}]" if variant else "")
            ax.plot(steps, succ, color=color, alpha=0.8, marker=".",
                    label=label if k == 0 else None)  # fmt: skip
    bc = [r["final"]["success_rate"] for r in runs if r["method"] == "bc"]
    if bc:
        ax.axhline(statistics.median(bc), color="grey", ls=":", label="BC (median, fresh seeds)")
    ax.axhline(0.9, color="grey", lw=0.6, ls="--")
    ax.set(xlabel="env steps", ylabel="eval success", ylim=(-0.02, 1.02), title=task)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    path = out / f"results_{task}.png"
    fig.savefig(path)
    plt.close(fig)
    return path


def write_report(
    results: list[dict], verified: dict, args, img_dir: Path, doc_dir: Path | None = None
) -> str:
    """The Markdown of the table (one section per task) and a PNG per task in ``img_dir``,
    linked relative to ``doc_dir`` (where the Markdown goes; default ``img_dir``)."""
    import os

    img_dir.mkdir(parents=True, exist_ok=True)
    lines = ["# Results", ""]
    lines.append(
        "HIL-SERL's Table 1 in simulation, produced by one command through the real system "
        "(`python -m benchmarks.table`): the SAC rows are jobs submitted to the service over "
        "REST, robot, actor, learner, recorder and simulated human as separate processes over "
        "zenoh. 20 noisy scripted demos per task (the same for every method); medians of the "
        "seeds with the per-seed figures beside them; state observations; this 2-core CPU. "
        "Final success is over fresh seeds no evaluation used; env steps to stable 90% count "
        "to the first evaluation at >= 90% after which none falls below 80%; BC trains "
        f"{args.bc_steps:,} gradient steps offline."
    )
    lines.append("")
    for task in dict.fromkeys(r["task"] for r in results):
        runs = [r for r in results if r["task"] == task]
        seeds = sorted({r["seed"] for r in runs})
        lines += [f"## {task}", "", f"Seeds {', '.join(map(str, seeds))}.", "", HEADER]
        for group in _groups(runs):
            lines.append("| " + " | ".join(row(group)) + " |")
        png = plot_task(task, runs, img_dir)
        lines += ["", f"![{task} curves]({os.path.relpath(png, doc_dir or img_dir)})", ""]
        if task in verified:
            v = verified[task]
            lines.append(
                f"`hilserve logs verify` on job {v['job']}'s log: "
                f"{'passed' if v['ok'] else 'FAILED'} ({v['summary']})."
            )
            lines.append("")
    return "\n".join(lines) + "\n"
