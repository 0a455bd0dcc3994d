"""Weights swap latency (issue #3): how long after the learner publishes new weights does
the actor act with them?

While the actor of a link round (:mod:`benchmarks.link_overhead`) runs, weights of the
default actor are published every 0.25 s; the actor reports, for each swap, publish ->
loaded in the loop and publish -> arrived (decoded), pooled over every swap of a row and of
all rows. One row loads weights only between steps, as hilserve did before it loaded them
while waiting for the robot (:mod:`benchmarks.variants` ``--swap-between-steps``).

    .venv/bin/python -m benchmarks.swap_latency [--steps 1500] [--rounds 3]
        [--cpu-latency-us 0|none] [--only ROW...] [--out runs/bench/link]
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import machine
from benchmarks.link_harness import cpu_latency_arg
from benchmarks.link_overhead import SWAP_BETWEEN, run_rounds

ROWS = ["link+record, peer", "link+record, peer" + SWAP_BETWEEN]
"""The rows this module runs alone: the job's swaps, and those between steps only."""


def swap_summary(swaps: list[tuple[float, float]], target_ms: float = 50.0) -> dict:
    """Every swap of a run pooled: (publish -> in use, publish -> arrived) in ms each. The
    part after arrival is the wait for the actor loop's next step."""
    total = np.asarray([a for a, _ in swaps])
    delivery = np.asarray([b for _, b in swaps])
    wait = total - delivery
    worst = int(np.argmax(total))

    def pct(a: np.ndarray, q: float) -> float:
        return float(np.percentile(a, q))

    return {
        "n": len(swaps),
        "p50": pct(total, 50),
        "p99": pct(total, 99),
        "max": float(total[worst]),
        "over_target": int((total > target_ms).sum()),
        "target_ms": target_ms,
        "delivery_p50": pct(delivery, 50),
        "delivery_p99": pct(delivery, 99),
        "wait_p50": pct(wait, 50),
        "wait_p99": pct(wait, 99),
        "worst_split": (float(delivery[worst]), float(wait[worst])),
    }


def swap_text(s: dict) -> str:
    return (
        f"  pooled over all {s['n']} swaps: p50 {s['p50']:.1f} ms, p99 {s['p99']:.1f} ms, "
        f"max {s['max']:.1f} ms; {s['over_target']} over {s['target_ms']:.0f} ms\n"
        f"  publish -> arrived (decoded): p50 {s['delivery_p50']:.1f}, p99 {s['delivery_p99']:.1f} ms; "
        f"arrived -> in use: p50 {s['wait_p50']:.1f}, p99 {s['wait_p99']:.1f} ms; "
        f"the slowest swap: {s['worst_split'][0]:.1f} + {s['worst_split'][1]:.1f} ms"
    )


def swap_results(reports: dict[str, list[dict]]) -> dict:
    """The swaps of link rounds' reports (by row), printed: ``swaps`` pooled over every row,
    and ``swaps_by_row`` where more than one row swapped (rows may swap differently)."""
    out: dict = {}
    lat = [r["swap_latency_ms"] for rs in reports.values() for r in rs if r["swap_latency_ms"]]
    if lat:
        print(
            f"Weights swap latency (publish -> in use): p50 {statistics.median([x['p50'] for x in lat]):.1f} ms, p99 {max(x['p99'] for x in lat):.1f} ms (worst round), {sum(x['n'] for x in lat)} swaps"
        )
    swaps = [sw for rs in reports.values() for r in rs for sw in r.get("swaps_ms", [])]
    if swaps:
        out["swaps"] = swap_summary(swaps)
        print(swap_text(out["swaps"]))
    by_row = {n: [sw for r in rs for sw in r.get("swaps_ms", [])] for n, rs in reports.items()}
    by_row = {n: swap_summary(sw) for n, sw in by_row.items() if sw}
    if len(by_row) > 1:
        out["swaps_by_row"] = by_row
        for name, summary in by_row.items():
            print(f"{name}:\n{swap_text(summary)}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--steps", type=int, default=1500, help="env steps of each round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--cpu-latency-us", type=cpu_latency_arg, default=0)
    ap.add_argument("--only", nargs="*", default=ROWS, help="link rows to run, with their bares")
    ap.add_argument("--out", type=Path, default=Path("runs/bench/link"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    try:
        ov = run_rounds(args.steps, args.rounds, args.out, args.cpu_latency_us, args.only)
    except ValueError as e:
        ap.error(f"--only: {e}")
    results = {"machine": machine(), **swap_results(ov["reports"]), "overhead": ov}
    (args.out / "swap_latency.json").write_text(json.dumps(results, indent=2, default=str))


if __name__ == "__main__":
    main()
