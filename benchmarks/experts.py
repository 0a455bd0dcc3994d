"""Scripted-expert success rate per task on fixed seeds (the demos' quality).

.venv/bin/python -m benchmarks.experts [--episodes 50] [--noise 0.0]
"""

from __future__ import annotations

import argparse
import time

from demos.experts import make_expert
from robot_io.tasks import TASKS, make_env


def success_rate(
    task: str, episodes: int, noise: float, seed0: int = 0
) -> tuple[float, float, float]:
    """(success rate, mean episode length, env steps/s) over seeds seed0 .. seed0+episodes-1."""
    env = make_env(task)
    expert = make_expert(env, noise=noise, seed=seed0)
    wins, steps, t0 = 0, 0, time.perf_counter()
    for k in range(episodes):
        obs = env.reset(seed=seed0 + k)
        expert.reset()
        while True:
            r = env.step(expert.act(obs))
            obs = r.obs
            if r.terminated or r.truncated:
                break
        wins += r.success
        steps += env.t
    env.close()
    return wins / episodes, steps / episodes, steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--noise", type=float, default=0.0)
    ap.add_argument("--tasks", nargs="+", default=sorted(TASKS))
    args = ap.parse_args()
    print("| task | episodes | noise | expert success | mean length (steps) | env steps/s |")
    print("|---|---|---|---|---|---|")
    for task in args.tasks:
        rate, length, sps = success_rate(task, args.episodes, args.noise)
        print(
            f"| {task} | {args.episodes} | {args.noise} | {rate:.0%} | {length:.0f} | {sps:.0f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
