"""Teleop latency (issue #5): a teleop command -> the robot executing it, p50/p99.

Robot and actor run as ``hilserve`` processes (as in a job); this process publishes the
policy weights (stand-in learner) and, as the human, a teleop command with a unique action
at random phases relative to the robot's control slots, while intervening. Two latencies per
command, both from its first publication:

- *executed*: until the robot began executing it (the ``cmd_applied_ns`` stamp of the first
  observation whose executed action is that command's; same machine, same clock);
- *observed*: until that observation arrived back here (it adds the rest of the step and the
  trip back: an upper bound of what a person sees).

Both pacings: ``realtime`` (a real arm at 20 Hz: the target is one control period, 50 ms)
and ``lockstep``.

    .venv/bin/python -m benchmarks.teleop_latency [--commands 100]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time
from pathlib import Path

import numpy as np


def measure(pacing: str, commands: int, workdir: Path) -> dict:
    from benchmarks.link_harness import Publisher
    from learners.config import JobConfig
    from robot_io.link import Inbox, Keys, free_port, open_router
    from robot_io.liveness import LivenessMonitor
    from robot_io.messages import Observation, TeleopCommand, encode
    from robot_io.tasks import get_task
    from service.roles import role_commands

    job = f"tl{pacing}{int(time.time()) % 10**6}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(endpoint)
    keys = Keys(job)
    monitor = LivenessMonitor(router, keys)
    pub_w = Publisher(router, keys, get_task("lift"))
    js = JobConfig(steps=10**7, eval={"episodes": 0, "final_episodes": 0}, pacing=pacing)
    spec_path = workdir / f"{job}.json"
    js.save(spec_path)
    cmds = role_commands(job, spec_path, js, endpoint, workdir / job)  # the job's own argv
    procs = [
        subprocess.Popen(cmds[name], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        for name in ("robot/0", "actor/0")
    ]
    obs_in = Inbox(router, keys.obs(0), Observation)
    tele = router.declare_publisher(keys.teleop(0))
    lat: list[float] = []
    applied: list[float] = []
    rng = np.random.default_rng(0)
    try:
        for name in ("robot/0", "actor/0"):
            while monitor.state(name) != "alive":
                time.sleep(0.05)
        time.sleep(2.0)  # the actor is stepping
        for k in range(commands):
            value = round(0.1 + 0.001 * (k % 500), 3)
            action = [value, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]
            time.sleep(rng.uniform(0, 0.05))  # a person's key press has no phase with the robot
            obs_in.drain()
            sent_ns = time.time_ns()
            sent = time.perf_counter()
            t_end = sent + 0.2
            got = None
            while time.perf_counter() < t_end:
                # a person holding the key: the command repeats at 50 Hz
                tele.put(encode(TeleopCommand(client="bench", action=action, intervene=True)))
                o = obs_in.get(timeout=0.02)
                while o is not None and got is None:
                    if o.action is not None and abs(o.action[0] - value) < 1e-6:
                        got = time.perf_counter() - sent
                        applied.append((o.cmd_applied_ns - sent_ns) / 1e9)
                    o = obs_in.get(timeout=0) if got is None else None
                if got is not None:
                    break
            if got is not None:
                lat.append(got)
            # between commands: a different value, so the next one is recognisable
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(30)
        obs_in.close()
        tele.undeclare()
        pub_w.close()
        monitor.close()
        router.close()

    def stats(xs: list[float], name: str) -> dict:
        a = np.asarray(xs) * 1e3
        return {
            f"{name}_p50_ms": float(np.percentile(a, 50)) if len(a) else None,
            f"{name}_p99_ms": float(np.percentile(a, 99)) if len(a) else None,
            f"{name}_max_ms": float(a.max()) if len(a) else None,
        }

    return {
        "pacing": pacing,
        "commands": commands,
        "executed": len(lat),
        **stats(applied, "executed"),
        **stats(lat, "observed"),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--commands", type=int, default=100)
    ap.add_argument("--out", type=Path, default=Path("runs/bench/teleop"))
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    results = [measure(p, args.commands, args.out) for p in ("realtime", "lockstep")]
    for r in results:
        for name in ("executed", "observed"):
            print(f"{r['pacing']:9s} teleop -> {name}: p50 {r[name + '_p50_ms']:.1f} ms, "
                  f"p99 {r[name + '_p99_ms']:.1f} ms, max {r[name + '_max_ms']:.1f} ms "
                  f"({r['executed']}/{r['commands']} commands seen executed)")  # fmt: skip
    (args.out / "results.json").write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
