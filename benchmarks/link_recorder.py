"""The MCAP recorder's cost (issue #3): how many MB/s does a job's recorder write, and how
much does it slow the robot?

- **rounds**: MB/s written, and the throughput cost of the recorder, link+record rounds
  against link rounds of the same sessions (client and peer; the rows of
  :mod:`benchmarks.link_overhead`).
- **toggled**: its cost within one run, window against window: a job's link+record rounds
  whose recorder listens in alternate 2 s windows of the wall clock
  (:mod:`benchmarks.variants` ``--record-toggle-s``), the robot's steps/s per window from its
  heartbeats. Each listening window is paired with the mean of its two neighbours, which
  cancels the drift of this VM's speed that separate rounds cannot.

    .venv/bin/python -m benchmarks.link_recorder [--steps 1500] [--rounds 3]
        [--toggle-steps 6000] [--cpu-latency-us 0|none] [--skip rounds toggled] [--out runs/bench/link]
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import torch

from benchmarks.common import machine
from benchmarks.link_harness import (
    Row,
    cpu_latency_arg,
    link_loop,
    ratio,
    ratio_summary,
    window_pairs,
    window_rates,
    windows_text,
)
from benchmarks.link_overhead import run_rounds

ROWS = ["link", "link+record", "link, peer", "link+record, peer"]
"""The rows of :mod:`benchmarks.link_overhead` that this module runs alone."""


def recorder_cost(reports: dict[str, list[dict]]) -> dict[str, list[float]]:
    """The recorder's throughput cost in each round, by sessions (``, client``, ``, peer``),
    from link rounds' reports (by row), printed with the MB/s written."""
    cost = {}
    for link in ("", ", peer"):
        if "link+record" + link not in reports or "link" + link not in reports:
            continue
        cost[link or ", client"] = [
            1 - a["steps_per_s"] / b["steps_per_s"]
            for a, b in zip(reports["link+record" + link], reports["link" + link], strict=True)
        ]
    mb = [r["mcap_mb_per_s"] for rs in reports.values() for r in rs if "mcap_mb_per_s" in r]
    if mb:
        print(f"\nRecorder: {statistics.median(mb):.2f} MB/s written")
    for link, c in cost.items():
        print(
            f"  throughput cost{link}: {statistics.median(c):+.1%} (rounds: {[f'{x:+.1%}' for x in c]})"
        )
    return cost


def recorder_toggled(steps: int, rounds: int, workdir: Path, toggle_s: float = 2.0) -> dict:
    """The recorder's cost within runs: the listening windows' rates against their quiet
    neighbours' (:func:`window_pairs`); the job's defaults otherwise (peer sessions, robot's
    loop isolated). What the recorder costs while idle (its process, heartbeats, writer
    thread) is in both windows and not in this figure."""
    row = Row(
        "link+record, peer, toggled",
        variants={"recorder/0": ("--record-toggle-s", str(toggle_s))},
    )
    rounds_pairs, mb = [], []
    for _ in range(rounds):
        rep = link_loop(steps, row, workdir)
        w = window_rates(rep["robot_beats"], toggle_s)
        got = window_pairs(w, w)
        rounds_pairs.append(got)
        mb.append(rep["mcap_mb_per_s"])
        print(
            f"toggled round: {rep['steps_per_s']:.1f} steps/s, {len(got)} listening windows, "
            f"cost {1 - ratio(got):+.1%}"
            if got
            else "toggled round: no windows",
            flush=True,
        )
    return {**ratio_summary(rounds_pairs, toggle_s), "mb_per_s_half_time": statistics.median(mb)}


def run_toggled(steps: int, rounds: int, workdir: Path, toggle_s: float = 2.0) -> dict:
    """:func:`recorder_toggled`, printed."""
    tog = recorder_toggled(steps, rounds, workdir, toggle_s)
    if tog["windows"]:
        print(
            f"\nRecorder, toggled every {tog['toggle_s']:.0f} s, {tog['windows']} listening "
            "windows against their quiet neighbours: cost " + windows_text(tog, cost=True)
        )
    return tog


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--steps", type=int, default=1500, help="env steps of each round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--toggle-steps", type=int, default=6000, help="of each toggled round")
    ap.add_argument("--cpu-latency-us", type=cpu_latency_arg, default=0, help="of the rounds")
    ap.add_argument("--skip", nargs="*", default=[], help="rounds toggled")
    ap.add_argument("--out", type=Path, default=Path("runs/bench/link"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    results: dict = {"machine": machine()}
    if "toggled" not in args.skip:
        results["recorder_toggled"] = run_toggled(args.toggle_steps, args.rounds, args.out)
    if "rounds" not in args.skip:
        ov = run_rounds(args.steps, args.rounds, args.out, args.cpu_latency_us, ROWS)
        results["overhead"] = {**ov, "recorder_cost": recorder_cost(ov["reports"])}
    (args.out / "recorder.json").write_text(json.dumps(results, indent=2, default=str))


if __name__ == "__main__":
    main()
