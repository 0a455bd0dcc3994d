"""What the link benchmarks share: a job's robot and actor run as ``hilserve`` processes
beside a stand-in learner (:class:`Publisher`), the bare loop they are compared with, and the
window-against-window summaries of the within-one-run variants.

- :class:`Row`: one link row of a benchmark (its recorder, sessions, CPU latency request,
  environment, placement, actor overrides and benchmark-only process variants);
- :func:`link_loop`: one round of a row, the actor's own report with the other processes'
  counters, usage and the robot's heartbeats;
- :func:`bare_loop`: ``env.step(safety(policy(obs)))`` in one process, as the actor does it;
- :func:`window_rates`, :func:`window_pairs`, :func:`ratio_summary`, :func:`windows_text`:
  the robot's steps/s per window of the wall clock, and windows against their neighbours.

Not a benchmark of its own: see :mod:`benchmarks.link` and the modules it runs.
"""

from __future__ import annotations

import contextlib
import json
import os
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

TASK = "lift"
VARIANTS = [sys.executable, "-m", "benchmarks.variants"]
"""How a process with a benchmark-only variant starts (:mod:`benchmarks.variants`)."""


def cpu_latency_arg(v: str) -> int | None:
    """``--cpu-latency-us``: microseconds, or ``none`` for no request."""
    return None if v == "none" else int(v)


@dataclass(frozen=True)
class Row:
    """One link row: a job's robot and actor (and recorder), and the bare row it faces.

    Args:
        name: the row's name in tables and results.json.
        record: the job's recorder runs.
        link: the job's zenoh sessions, ``client`` or ``peer``.
        cpu_latency_us: the job's CPU latency request (None: none).
        env: environment variables of the job's processes (None: hilserve's defaults).
        cpu_placement: the job's (:mod:`robot_io.cpus`).
        against: the bare row it is compared with (the same request, the loop placed alike).
        actor: :class:`learners.config.ActorConfig` overrides.
        variants: by process name (``actor/0``), the options of :mod:`benchmarks.variants`
            it runs with; the other processes start as a job's do.
    """

    name: str
    record: bool = True
    link: str = "peer"
    cpu_latency_us: int | None = 0
    env: Mapping[str, str] | None = None
    cpu_placement: str = "isolate"
    against: str = "bare"
    actor: Mapping[str, object] | None = None
    variants: Mapping[str, tuple[str, ...]] = field(default_factory=dict)


def bare_loop(steps: int, cpu_latency_us: int | None = 0, cpu: int | None = None) -> float:
    """Steps/s of env.step(safety(policy(obs))) in one process, resets included; the policy
    runs as in the actor process (numpy, :func:`learners.inference.fast_policy`), and the
    process holds the CPU latency request a job's robot and actor would hold. ``cpu``: the
    loop runs on this CPU only, as a placed robot's control loop does."""
    from robot_io import cpus
    from robot_io.latency import CpuLatencyRequest

    with CpuLatencyRequest(cpu_latency_us), cpus.restricted(None if cpu is None else {cpu}):
        return _bare_loop(steps)


def bare_parts():
    """The env, the policy (numpy, as in the actor) and the safety layer of a bare loop."""
    from learners.inference import fast_policy
    from learners.networks import TanhGaussianActor
    from robot_io.safety import SafetyLayer
    from robot_io.tasks import make_env

    env = make_env(TASK)
    spec = env.spec
    torch.manual_seed(0)
    module = TanhGaussianActor(spec.obs_dim, spec.action_dim, (256, 256), False).eval()
    return env, fast_policy(module, np.random.default_rng(0)), SafetyLayer(spec)


def bare_step(env, policy, safety, obs, ep: int):
    """One step of a bare loop, and a reset (seeded with the next episode) where it ended
    the episode: the next observation and episode."""
    r = env.step(safety(obs, policy.act(obs, deterministic=False)))
    if r.terminated or r.truncated:
        return env.reset(seed=ep + 1), ep + 1
    return r.obs, ep


def _bare_loop(steps: int) -> float:
    env, policy, safety = bare_parts()
    t0 = time.perf_counter()
    n, ep = 0, 0
    obs = env.reset(seed=ep)
    with torch.inference_mode():
        while n < steps:
            obs, ep = bare_step(env, policy, safety, obs, ep)
            n += 1
    rate = n / (time.perf_counter() - t0)
    env.close()
    return rate


class Publisher:
    """Stands in for the learner: publishes default-size actor weights every ``period_s``
    (and answers the actor's first query), consumes and counts transitions."""

    def __init__(self, session, keys, spec, period_s: float = 0.25):
        from learners.learner import actor_bytes
        from learners.networks import TanhGaussianActor
        from robot_io.link import Inbox
        from robot_io.messages import TransitionBatch

        torch.manual_seed(0)
        self.actor = TanhGaussianActor(spec.obs_dim, spec.action_dim, (256, 256), False)
        self.data = actor_bytes(self.actor)
        self.session, self.keys, self.period_s = session, keys, period_s
        self.pub = session.declare_publisher(keys.policy)
        self.inbox = Inbox(session, keys.transitions, TransitionBatch)
        self.version = 0
        self.received = 0
        self.stop = threading.Event()
        self.queries: list = []
        self.qbl = session.declare_queryable(keys.policy, self.queries.append)
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def _msg(self) -> bytes:
        from robot_io.messages import PolicyWeights, encode

        self.version += 1
        return encode(
            PolicyWeights(
                version=self.version,
                config=self.actor.config(),
                data=self.data,
                transitions_seen=self.received,
            )
        )

    def _loop(self) -> None:
        last = 0.0
        while not self.stop.is_set():
            while self.queries:
                q = self.queries.pop()
                q.reply(q.key_expr, self._msg())
                q.drop()
            for b in self.inbox.drain():
                self.received += b.n
            if time.monotonic() - last >= self.period_s:
                self.pub.put(self._msg())
                last = time.monotonic()
            time.sleep(0.005)

    def close(self) -> None:
        self.stop.set()
        self.thread.join()
        self.qbl.undeclare()
        self.inbox.close()
        self.pub.undeclare()


def link_loop(steps: int, row: Row, workdir: Path, alternate=None) -> dict:
    """One round of ``row``: robot and actor (and recorder) as `hilserve` processes, this
    process the router and the learner stand-in; returns the actor's own report. Placed
    (``row.cpu_placement``), this process keeps to the shared cores as a runner does.
    ``alternate(actor_pid)``: a context manager held while the actor runs."""
    from learners.config import JobConfig
    from robot_io import cpus
    from robot_io.auth import JobAuth
    from robot_io.link import free_port
    from service.roles import placement, role_commands

    job = f"bench{int(time.time() * 1000) % 10**8}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = JobConfig(
        task=TASK, steps=steps, eval={"every": 0, "episodes": 0, "final_episodes": 0},
        actor={"final_sync_timeout_s": 5, **(row.actor or {})}, link=row.link,
        cpu_latency_us=row.cpu_latency_us, cpu_placement=row.cpu_placement,
    )  # fmt: skip
    spec_path = workdir / f"{job}.json"
    cfg.save(spec_path)
    place = placement(cfg, endpoint)
    run_dir = workdir / job
    # as a job runs: its own router, which admits only the job's users, each to its own keys
    auth = JobAuth(run_dir / "credentials", job)
    creds = auth.dir
    cmds = role_commands(job, spec_path, cfg, endpoint, run_dir, place, credentials=creds)
    for name, options in row.variants.items():
        base = [*VARIANTS, *options]
        variant = role_commands(job, spec_path, cfg, endpoint, run_dir, place, base, creds)
        cmds[name] = variant[name]
    with cpus.restricted(None if place is None else set(place.shared)):
        report = _run_link(job, endpoint, cmds, row.record, run_dir / "logs", row.env, alternate,
                           router_creds=auth.router())  # fmt: skip
    report["cpu_placement"] = place and {"control": place.control, "shared": place.shared}
    return report


def _run_link(
    job: str,
    endpoint: str,
    cmds: dict,
    record: bool,
    logdir: Path,
    env,
    alternate=None,
    router_creds=None,
) -> dict:
    from robot_io.link import Inbox, Keys, open_router
    from robot_io.liveness import LivenessMonitor
    from robot_io.messages import Heartbeat
    from robot_io.tasks import get_task

    router = open_router(endpoint, creds=router_creds)
    keys = Keys(job)
    monitor = LivenessMonitor(router, keys)
    beats = Inbox(router, keys.heartbeat("robot", 0), Heartbeat)
    pub = Publisher(router, keys, get_task(TASK))
    procs = []
    env = {**os.environ, **(env or {})}
    started = (["recorder/0"] if record else []) + ["robot/0"]
    try:
        for name in started:
            quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, "env": env}
            procs.append(subprocess.Popen(cmds[name], **quiet))
            while monitor.state(name) != "alive":
                time.sleep(0.05)
        time.sleep(0.6)  # a heartbeat with each idle process's usage before the actor starts
        before = {n: monitor.heartbeat(n).counters for n in started}
        pipes = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True, "env": env}
        actor = subprocess.Popen(cmds["actor/0"], **pipes)
        with alternate(actor.pid) if alternate else contextlib.nullcontext():
            stdout, stderr = actor.communicate()
        if actor.returncode:
            raise subprocess.CalledProcessError(actor.returncode, cmds["actor/0"], stdout, stderr)
        report = json.loads(stdout[stdout.index("{") :])
        time.sleep(0.6)  # one more heartbeat of each, with its counters and usage
        after = {n: monitor.heartbeat(n).counters for n in started}
        report["robot_counters"] = dict(after["robot/0"])
        report["usage"] = {"actor/0": report["train_usage"]}
        for n in started:
            report["usage"][n] = {k: after[n][k] - before[n][k] for k in report["train_usage"]}
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(30)
        received = pub.received
        pub.close()
        # the robot's step count over time (a beat at most every 0.5 s, from its loop)
        robot_beats = [(hb.stamp, hb.counters.get("steps", 0)) for hb in beats.drain()]
        beats.close()
        monitor.close()
        router.close()
    report["consumer_received"] = received
    report["robot_beats"] = robot_beats
    if record:
        files = sorted(logdir.glob("*.mcap"))
        report["mcap_bytes"] = sum(f.stat().st_size for f in files)
        report["mcap_mb_per_s"] = report["mcap_bytes"] / 1e6 / report["train_wall_s"]
    return report


def window_rates(
    beats: list[tuple[float, int]], toggle_s: float, settle_s: float = 0.3
) -> dict[int, float]:
    """The robot's steps/s in each ``toggle_s`` window of the wall clock (window ``k``:
    ``time.time() // toggle_s``), from its heartbeats ``(stamp, steps)`` stamped at least
    ``settle_s`` after the window opened (a toggle lands within 0.15 s); only windows that
    lie wholly inside the span in which the robot stepped, and hold two beats 0.8 s apart."""
    moved = [i for i in range(1, len(beats)) if beats[i][1] > beats[i - 1][1]]
    if len(moved) < 2:
        return {}
    first, last = beats[moved[0]][0], beats[moved[-1]][0]  # the robot stepped in between
    by_window: dict[int, list[tuple[float, int]]] = {}
    for t, n in beats:
        k = int(t // toggle_s)
        if t - k * toggle_s >= settle_s and k * toggle_s >= first and (k + 1) * toggle_s <= last:
            by_window.setdefault(k, []).append((t, n))
    return {
        k: (w[-1][1] - w[0][1]) / (w[-1][0] - w[0][0])
        for k, w in by_window.items()
        if len(w) >= 2 and w[-1][0] - w[0][0] >= 0.8
    }


def window_pairs(on: dict[int, float], off: dict[int, float]) -> list[tuple[float, float]]:
    """For each even window of ``on``: its rate and the mean rate of its odd neighbours in
    ``off`` (one or two), which cancels a drift of the machine's speed over the two."""
    return [
        (rate, statistics.mean(off[j] for j in (k - 1, k + 1) if j in off))
        for k, rate in on.items()
        if k % 2 == 0 and (k - 1 in off or k + 1 in off)
    ]


def ratio(pairs) -> float:
    """The mean rate of the windows over the mean of their neighbours' (a mean of per-window
    ratios would be biased up by the noise of their denominators)."""
    return sum(a for a, _ in pairs) / sum(b for _, b in pairs)


def ratio_summary(rounds_pairs: list[list[tuple[float, float]]], toggle_s: float) -> dict:
    """Every round's window pairs pooled: their ratio (:func:`ratio`) with a bootstrap 95%
    CI over windows (windows that share a neighbour are not independent: a little narrower
    than it is), the median of the windows' own ratios, and each round's ratio."""
    pairs = [p for ps in rounds_pairs for p in ps]
    if not pairs:
        return {"windows": 0}
    a = np.array(pairs)
    idx = np.random.default_rng(0).integers(0, len(a), (4000, len(a)))
    boot = a[idx, 0].sum(1) / a[idx, 1].sum(1)
    return {
        "windows": len(pairs),
        "toggle_s": toggle_s,
        "ratio": ratio(pairs),
        "ratio_ci95": [float(np.quantile(boot, 0.025)), float(np.quantile(boot, 0.975))],
        "median_of_ratios": statistics.median(x / y for x, y in pairs),
        "by_round": [ratio(ps) if ps else None for ps in rounds_pairs],
        "pairs": rounds_pairs,
    }


def windows_text(summary: dict, cost: bool) -> str:
    """A :func:`ratio_summary` in words: the ratio (as a cost, 1 - ratio, where ``cost``),
    its interval, the median of the windows' own ratios, and each round's."""
    fmt = (lambda r: f"{1 - r:+.1%}") if cost else (lambda r: f"{r:.3f}x")
    lo, hi = summary["ratio_ci95"]
    ends = (hi, lo) if cost else (lo, hi)  # a cost falls as the ratio rises
    rounds = ", ".join(fmt(c) for c in summary["by_round"] if c is not None)
    return (
        f"{fmt(summary['ratio'])} (95% CI {fmt(ends[0])} .. {fmt(ends[1])}; median of the "
        f"windows' own {fmt(summary['median_of_ratios'])}); by round {rounds}"
    )
