"""PNG plots of learning curves (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def _evals(path: str | Path) -> list[dict]:
    from learners.metrics import read_metrics

    return [r for r in read_metrics(path) if r["kind"] == "eval"]


def plot_learning_curve(metrics: str | Path, out: str | Path, title: str = "") -> Path:
    """Evaluation success rate (and return) against env steps for one run."""
    ev = _evals(metrics)
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=110)
    ax.plot(
        [e["step"] for e in ev], [e["success_rate"] for e in ev], marker="o", label="success rate"
    )
    ax.set_xlabel("env steps")
    ax.set_ylabel("eval success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.axhline(0.9, color="grey", lw=0.8, ls="--")
    ax.grid(alpha=0.3)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return Path(out)


def align_evals(runs: list[list[dict]]):
    """Evaluation rows of several runs as (steps, success grid runs x steps). Runs with as
    many evaluations each are aligned by order, at each evaluation's median step: over the
    link an actor evaluates at the end of the first episode past each ``eval_every``, so the
    runs' steps differ by a few. Otherwise by exact step, NaN where a run has none."""
    import numpy as np

    if len({len(r) for r in runs}) == 1:
        steps = [float(np.median([r[k]["step"] for r in runs])) for k in range(len(runs[0]))]
        return steps, np.array([[e["success_rate"] for e in r] for r in runs], dtype=float)
    steps = sorted({e["step"] for r in runs for e in r})
    grid = np.full((len(runs), len(steps)), np.nan)
    for i, r in enumerate(runs):
        by_step = {e["step"]: e["success_rate"] for e in r}
        for j, s in enumerate(steps):
            grid[i, j] = by_step.get(s, np.nan)
    return steps, grid


def plot_curves(
    groups: dict[str, list[str | Path]],
    out: str | Path,
    title: str = "",
    xlabel: str = "env steps",
    hlines: dict[str, float] | None = None,
) -> Path:
    """Several methods, each the median (line) and range (band) over seeds; ``hlines`` adds
    labelled horizontal references (e.g. an offline baseline that uses no env steps)."""
    import numpy as np

    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    for label, paths in groups.items():
        runs = [_evals(p) for p in paths]
        runs = [r for r in runs if r]
        if not runs:
            continue
        steps, grid = align_evals(runs)
        med = np.nanmedian(grid, axis=0)
        ax.plot(steps, med, marker="o", ms=3, label=f"{label} (n={len(runs)})")
        ax.fill_between(steps, np.nanmin(grid, axis=0), np.nanmax(grid, axis=0), alpha=0.2)
    for i, (label, y) in enumerate((hlines or {}).items()):
        ax.axhline(y, color=f"C{len(groups) + i}", lw=1.2, ls=":", label=label)
    ax.axhline(0.9, color="grey", lw=0.8, ls="--")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("eval success rate")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return Path(out)
