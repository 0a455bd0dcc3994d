"""Side-by-side timing: contenders are timed in interleaved rounds within one process, so a
load change on this noisy 2-core machine hits every contender alike; ratios are taken per
round and their median is reported."""

from __future__ import annotations

import platform
import statistics
import time
from collections.abc import Callable

import torch


def rate(fn: Callable[[], object], seconds: float) -> float:
    """Calls per second of ``fn`` over a window of ``seconds``."""
    n, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        fn()
        n += 1
    return n / elapsed


def side_by_side(
    contenders: dict[str, Callable[[], object]],
    baseline: str,
    rounds: int = 5,
    seconds: float = 2.0,
) -> dict[str, dict[str, float]]:
    """Median calls/s of each contender and median per-round ratio to ``baseline``."""
    for fn in contenders.values():  # warm-up: allocator, lazy init, caches
        rate(fn, 0.5)
    per_round: dict[str, list[float]] = {k: [] for k in contenders}
    for _ in range(rounds):
        for name, fn in contenders.items():
            per_round[name].append(rate(fn, seconds))
    out = {}
    for name, rates in per_round.items():
        ratios = [r / b for r, b in zip(rates, per_round[baseline], strict=True)]
        out[name] = {
            "per_s": statistics.median(rates),
            "min_per_s": min(rates),
            "max_per_s": max(rates),
            "ratio": statistics.median(ratios),
        }
    return out


def machine() -> str:
    import os

    load = os.getloadavg()[0]
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, threads {torch.get_num_threads()}, load {load:.2f}"


def print_table(title: str, results: dict[str, dict[str, float]], unit: str, baseline: str) -> None:
    print(f"\n{title}  [{machine()}]")
    print(f"{'contender':34s} {unit + '/s (median)':>18s} {'range':>19s} {'x ' + baseline:>12s}")
    for name, r in results.items():
        rng = f"{r['min_per_s']:.0f}-{r['max_per_s']:.0f}"
        print(f"{name:34s} {r['per_s']:18.1f} {rng:>19s} {r['ratio']:12.2f}")


def random_transitions(n: int, obs_dim: int, action_dim: int, rng, done_p: float = 0.005):
    """``n`` transitions of random observations and actions (next obs = obs)."""
    import numpy as np

    from robot_io.transitions import Transitions

    f32 = np.float32
    o = rng.normal(size=(n, obs_dim)).astype(f32)
    return Transitions(
        obs=o, action=rng.uniform(-1, 1, (n, action_dim)).astype(f32),
        reward=rng.normal(size=n).astype(f32), next_obs=o, done=(rng.random(n) < done_p).astype(f32),
        is_intervention=np.zeros(n, f32), episode_index=np.zeros(n, np.int64),
    )  # fmt: skip
