"""Policy inference on the actor's CPU (issue #3): how fast is hilserve's policy at batch 1
beside LeRobot's ``select_action`` for the same network, and how much slower is a call (or an
``env.step``) that follows an idle wait, as each does in the lockstep loop?

- **inference**: calls/s back to back, side by side, then each contender's median latency
  after a 6 ms idle wait (as in the actor loop).
- **idle penalty**: ``env.step`` and the policy after a sleep, with and without the CPU
  latency request (:mod:`robot_io.latency`) that a job's robot and actor hold.

    .venv/bin/python -m benchmarks.inference [--rounds 3] [--seconds 2] [--calls 300]
        [--skip inference idle] [--out runs/bench/link]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import machine, print_table, side_by_side
from benchmarks.link_harness import TASK

BASELINE = "LeRobot GaussianActorPolicy.select_action"


def inference(rounds: int, seconds: float, wait_s: float = 0.006, calls: int = 300) -> dict:
    """Calls/s back to back, side by side; then each contender's median latency per call when
    every call follows a ``wait_s`` sleep, as in the actor loop (it waits for the robot's
    env step between calls, and a CPU that has idled that long runs the next call cold)."""
    from benchmarks.peers import lerobot_select_action
    from learners.inference import fast_policy
    from learners.networks import TanhGaussianActor

    torch.manual_seed(0)
    actor = TanhGaussianActor(60, 7, (256, 256), False).eval()
    fast = fast_policy(actor, np.random.default_rng(0))
    obs = np.random.default_rng(0).standard_normal(60).astype(np.float32)

    def ours():
        with torch.inference_mode():
            return actor.act(obs, deterministic=False)

    contenders = {
        BASELINE: lerobot_select_action(60, 7),
        "hilserve TanhGaussianActor.act": ours,
        "hilserve actor policy (numpy)": lambda: fast.act(obs, False),
    }
    out = side_by_side(contenders, baseline=BASELINE, rounds=rounds, seconds=seconds)
    for name, fn in contenders.items():
        out[name]["after_wait_ms"] = _median_ms_after_sleep(fn, wait_s, calls)
    return out


def _median_ms_after_sleep(fn, sleep_s: float, calls: int, between=None) -> float:
    """Median ms of ``fn()`` over ``calls`` calls, each after a ``sleep_s`` sleep (0: back to
    back); ``between(i)``, if given, runs untimed after call ``i``."""
    ts = []
    for i in range(calls):
        if sleep_s:
            time.sleep(sleep_s)
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
        if between is not None:
            between(i)
    return 1e3 * statistics.median(ts)


def idle_penalty(calls: int = 300, gaps_ms=(0.0, 1.0, 6.0)) -> dict:
    """Median time of one ``env.step`` and one policy call (numpy and torch) when each call
    follows a sleep of ``gap`` ms, as in the lockstep loop, with and without the CPU latency
    request of :mod:`robot_io.latency`. Gap 0: back to back."""
    from learners.inference import fast_policy
    from learners.networks import TanhGaussianActor
    from robot_io.latency import CpuLatencyRequest
    from robot_io.tasks import make_env

    env = make_env(TASK)
    torch.manual_seed(0)
    module = TanhGaussianActor(env.spec.obs_dim, env.spec.action_dim, (256, 256), False).eval()
    fast = fast_policy(module, np.random.default_rng(0))
    obs = env.reset(seed=0)
    action = np.zeros(env.spec.action_dim, dtype=np.float32)

    def torch_act():
        with torch.inference_mode():
            module.act(obs, deterministic=False)

    def reset_every_100(i: int) -> None:
        if i % 100 == 99:
            env.reset(seed=i)

    work = {
        "env.step": lambda: env.step(action),
        "policy, numpy": lambda: fast.act(obs, False),
        "policy, torch": torch_act,
    }
    out: dict = {}
    for us in (None, 0):
        with CpuLatencyRequest(us) as req:
            label = (
                "no request"
                if us is None
                else f"{us} us request" + ("" if req.active else " (inactive)")
            )
            for name, fn in work.items():
                between = reset_every_100 if name == "env.step" else None
                for gap in gaps_ms:
                    out[f"{name}, {label}, after {gap:g} ms"] = _median_ms_after_sleep(
                        fn, gap / 1e3, calls, between
                    )
    env.close()
    return out


def run_inference(rounds: int, seconds: float = 2.0, calls: int = 300) -> dict:
    """:func:`inference`, printed (with each contender's ms per call)."""
    inf = inference(rounds, seconds, calls=calls)
    print_table("Policy inference, batch 1, obs 60, [256, 256]", inf, "calls", BASELINE)
    for name, r in inf.items():
        r["ms"] = 1e3 / r["per_s"]
        print(
            f"{name}: {r['ms']:.3f} ms back to back, {r['after_wait_ms']:.3f} ms after 6 ms idle (median)"
        )
    return inf


def run_idle(calls: int = 300) -> dict:
    """:func:`idle_penalty`, printed."""
    idle = idle_penalty(calls)
    print("\nIdle penalty: median ms per call after a sleep of the given length")
    for k, v in idle.items():
        print(f"  {k:55s} {v:7.3f} ms")
    return idle


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=2.0, help="per contender and round")
    ap.add_argument("--calls", type=int, default=300, help="timed calls after each wait")
    ap.add_argument("--skip", nargs="*", default=[], help="inference idle")
    ap.add_argument("--out", type=Path, default=Path("runs/bench/link"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    results: dict = {"machine": machine()}
    if "inference" not in args.skip:
        results["inference"] = run_inference(args.rounds, args.seconds, args.calls)
    if "idle" not in args.skip:
        results["idle"] = run_idle(args.calls)
    (args.out / "inference.json").write_text(json.dumps(results, indent=2, default=str))


if __name__ == "__main__":
    main()
