"""Link benchmarks (issue #3), each measured side by side in one run.

- **actor overhead**: env steps/s of the full robot + actor loop over zenoh (robot and actor
  in their own processes; policy, safety layer, transitions shipped to a consumer, recorder
  on or off) beside bare ``env.step(policy(obs))`` in one process. Rounds alternate.
- **weights swap latency**: while the actor runs, weights of the default actor are published
  every 0.25 s; the actor reports publish -> loaded-in-the-loop latency (p50/p99), pooled
  over every swap of a row. One row loads weights only between steps, as hilserve did before
  it loaded them while waiting for the robot.
- **recorder**: MB/s written, and its cost to actor throughput (recorder on vs off).
- **recorder, toggled**: its cost within one run, window against window: a job's
  link+record rounds whose recorder listens in alternate 2 s windows of the wall clock
  (``hilserve record --toggle-s``), the robot's steps/s per window from its heartbeats.
  Each listening window is paired with the mean of its two neighbours, which cancels the
  drift of this VM's speed that separate rounds cannot.
- **actor overhead, alternated**: the same within one run: a job's link+record rounds and
  a bare loop on the robot's CPU, each frozen (SIGSTOP) in the other's 2 s windows.
- **link capacity**: transitions/s that one sender process pushes through the router into
  the learner's intake (decode, gap accounting, replay-buffer insert), and how many were lost.
- **policy inference** at batch 1 beside LeRobot's ``select_action`` for the same network,
  back to back and after a 6 ms idle wait (as in the actor loop).
- **idle penalty**: ``env.step`` and the policy after a sleep, with and without the CPU
  latency request (:mod:`robot_io.latency`) that a job's robot and actor hold.

The bare loop and the link rounds hold the same CPU latency request (``--cpu-latency-us``,
default 0 as in a job); with a request, one more link row and its bare row run without.
The link rounds place their threads as a job does (``cpu_placement: isolate``: the robot's
loop alone on the last CPU, see :mod:`robot_io.cpus`), and the bare loop runs on that CPU
too; one row with ``cpu_placement: none`` faces a bare loop the scheduler places.

    .venv/bin/python -m benchmarks.link [--steps 1500] [--rounds 3] [--cpu-latency-us 0|none]
        [--toggle-steps 6000] [--skip overhead toggled alternated capacity inference idle]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import os
import signal
import statistics
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import machine, print_table, side_by_side

TASK = "lift"
NO_QOS = ", no CPU latency request"
RX2 = ", zenoh's default 2 receive workers"
CALLBACK = ", callback inboxes"
UNPLACED = ", cpu_placement none"
UNPINNED = ", not pinned"
SWAP_BETWEEN = ", weights swapped between steps only"
ACTOR = {"link+record, peer" + SWAP_BETWEEN: {"swap_while_stepping": False}}
"""ActorConfig overrides of the rows that have some."""
RX2_RUNTIME = "(rx: (worker_threads: 2))"


def bare_loop(steps: int, cpu_latency_us: int | None = 0, cpu: int | None = None) -> float:
    """Steps/s of env.step(safety(policy(obs))) in one process, resets included; the policy
    runs as in the actor process (numpy, :func:`learners.inference.fast_policy`), and the
    process holds the CPU latency request a job's robot and actor would hold. ``cpu``: the
    loop runs on this CPU only, as a placed robot's control loop does."""
    from robot_io import cpus
    from robot_io.latency import CpuLatencyRequest

    with CpuLatencyRequest(cpu_latency_us), cpus.restricted(None if cpu is None else {cpu}):
        return _bare_loop(steps)


def _bare_parts():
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


def _bare_step(env, policy, safety, obs, ep: int):
    """One step of a bare loop, and a reset (seeded with the next episode) where it ended
    the episode: the next observation and episode."""
    r = env.step(safety(obs, policy.act(obs, deterministic=False)))
    if r.terminated or r.truncated:
        return env.reset(seed=ep + 1), ep + 1
    return r.obs, ep


def _bare_loop(steps: int) -> float:
    env, policy, safety = _bare_parts()
    t0 = time.perf_counter()
    n, ep = 0, 0
    obs = env.reset(seed=ep)
    with torch.inference_mode():
        while n < steps:
            obs, ep = _bare_step(env, policy, safety, obs, ep)
            n += 1
    rate = n / (time.perf_counter() - t0)
    env.close()
    return rate


def _bare_worker(conn, cpu: int | None, cpu_latency_us: int | None, beat_s: float = 0.25):
    """The bare loop in a process of its own, until ``conn`` receives anything: sends
    "ready" once built, then the list of its ``(time, steps)`` beats, one each ``beat_s``."""
    from robot_io import cpus
    from robot_io.latency import CpuLatencyRequest

    torch.set_num_threads(1)
    with CpuLatencyRequest(cpu_latency_us), cpus.restricted(None if cpu is None else {cpu}):
        env, policy, safety = _bare_parts()
        obs, n, ep = env.reset(seed=0), 0, 0
        conn.send("ready")
        beats, last = [], 0.0
        with torch.inference_mode():
            while True:
                obs, ep = _bare_step(env, policy, safety, obs, ep)
                n += 1
                if (now := time.time()) - last >= beat_s:
                    beats.append((now, n))
                    last = now
                    if conn.poll():
                        break
        conn.send(beats)
    env.close()


class _Alternator:
    """Runs one of two processes at a time, by windows of ``toggle_s`` of the wall clock:
    ``even`` in even windows, ``odd`` in odd ones; the other is frozen (SIGSTOP)."""

    def __init__(self, even: int, odd: int, toggle_s: float):
        self.pids, self.toggle_s = (even, odd), toggle_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _signal(self, pid: int, sig) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, sig)

    def _loop(self) -> None:
        while not self._stop.is_set():
            now = time.time()
            k = int(now // self.toggle_s) % 2
            self._signal(self.pids[1 - k], signal.SIGSTOP)  # never both running
            self._signal(self.pids[k], signal.SIGCONT)
            self._stop.wait(self.toggle_s - now % self.toggle_s + 1e-3)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        for pid in self.pids:
            self._signal(pid, signal.SIGCONT)


def overhead_alternated(
    steps: int, rounds: int, workdir: Path, toggle_s: float = 2.0, cpu_latency_us: int | None = 0
) -> dict:
    """The actor overhead within runs: a job's link+record rounds (defaults: peer sessions,
    robot's loop isolated) and a bare loop on the robot's CPU, each frozen in the other's
    windows (even: the link, odd: the bare loop). The link windows' rates (the robot's,
    from its heartbeats) against their bare neighbours' (:func:`window_pairs`)."""
    from robot_io import cpus

    place = cpus.plan(1, shared_min=cpus.SHARED_MIN["isolate"])
    core = place.control[0] if place else None
    rounds_pairs = []
    ctx = mp.get_context("spawn")
    for _ in range(rounds):
        conn, child = ctx.Pipe()
        bare = ctx.Process(target=_bare_worker, args=(child, core, cpu_latency_us), daemon=True)
        bare.start()
        if conn.recv() != "ready":
            raise RuntimeError("the bare loop did not start")
        os.kill(bare.pid, signal.SIGSTOP)

        @contextlib.contextmanager
        def alternate(actor_pid: int, bare_pid: int = bare.pid):
            alt = _Alternator(actor_pid, bare_pid, toggle_s)
            try:
                yield
            finally:
                alt.close()

        try:
            rep = link_loop(
                steps, True, workdir, cpu_latency_us=cpu_latency_us, alternate=alternate
            )
        finally:
            os.kill(bare.pid, signal.SIGCONT)
            conn.send("stop")
        bare_w = window_rates(conn.recv(), toggle_s)
        bare.join(30)
        link_w = window_rates(rep["robot_beats"], toggle_s)
        got = window_pairs(link_w, bare_w)
        rounds_pairs.append(got)
        print(
            f"alternated round: {len(got)} link windows, {_ratio(got):.3f}x bare; "
            f"steps/s by window, mean: link {np.mean([a for a, _ in got]):.1f}, "
            f"its neighbours {np.mean([b for _, b in got]):.1f}"
            if got
            else "alternated round: no windows",
            flush=True,
        )
    return _ratio_summary(rounds_pairs, toggle_s)


def window_pairs(on: dict[int, float], off: dict[int, float]) -> list[tuple[float, float]]:
    """For each even window of ``on``: its rate and the mean rate of its odd neighbours in
    ``off`` (one or two), which cancels a drift of the machine's speed over the two."""
    return [
        (rate, statistics.mean(off[j] for j in (k - 1, k + 1) if j in off))
        for k, rate in on.items()
        if k % 2 == 0 and (k - 1 in off or k + 1 in off)
    ]


def _ratio(pairs) -> float:
    """The mean rate of the windows over the mean of their neighbours' (a mean of per-window
    ratios would be biased up by the noise of their denominators)."""
    return sum(a for a, _ in pairs) / sum(b for _, b in pairs)


def _ratio_summary(rounds_pairs: list[list[tuple[float, float]]], toggle_s: float) -> dict:
    """Every round's window pairs pooled: their ratio (:func:`_ratio`) with a bootstrap 95%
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
        "ratio": _ratio(pairs),
        "ratio_ci95": [float(np.quantile(boot, 0.025)), float(np.quantile(boot, 0.975))],
        "median_of_ratios": statistics.median(x / y for x, y in pairs),
        "by_round": [_ratio(ps) if ps else None for ps in rounds_pairs],
        "pairs": rounds_pairs,
    }


def _windows_text(summary: dict, cost: bool) -> str:
    """A :func:`_ratio_summary` in words: the ratio (as a cost, 1 - ratio, where ``cost``),
    its interval, the median of the windows' own ratios, and each round's."""
    fmt = (lambda r: f"{1 - r:+.1%}") if cost else (lambda r: f"{r:.3f}x")
    lo, hi = summary["ratio_ci95"]
    ends = (hi, lo) if cost else (lo, hi)  # a cost falls as the ratio rises
    rounds = ", ".join(fmt(c) for c in summary["by_round"] if c is not None)
    return (
        f"{fmt(summary['ratio'])} (95% CI {fmt(ends[0])} .. {fmt(ends[1])}; median of the "
        f"windows' own {fmt(summary['median_of_ratios'])}); by round {rounds}"
    )


class Publisher:
    """Stands in for the learner: publishes default-size actor weights every ``period_s``
    (and answers the actor's first query), consumes and counts transitions."""

    def __init__(self, session, keys, spec, period_s: float = 0.25):
        from learners.process import actor_bytes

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


def link_loop(
    steps: int,
    record: bool,
    workdir: Path,
    link: str = "peer",
    cpu_latency_us: int | None = 0,
    env: dict[str, str] | None = None,
    cpu_placement: str = "isolate",
    actor: dict | None = None,
    recorder_args: tuple[str, ...] = (),
    alternate=None,
) -> dict:
    """Robot and actor as `hilserve` processes; returns the actor's own report. ``link``:
    the job's zenoh sessions (client or peer). ``cpu_latency_us``: the job's PM QoS request
    (None: none). ``env``: environment variables for the processes (e.g.
    ``ZENOH_RUNTIME``). ``cpu_placement``: the job's (:mod:`robot_io.cpus`); placed, this
    process (router and learner stand-in) keeps to the shared cores as a runner does.
    ``actor``: :class:`ActorConfig` overrides. ``recorder_args``: added to the recorder's.
    ``alternate(actor_pid)``: a context manager held while the actor runs."""
    from robot_io.actor import ActorConfig

    from learners.trainer import TrainConfig
    from robot_io import cpus
    from robot_io.link import free_port
    from service.runner import JobSpec, placement, role_commands

    job = f"bench{int(time.time() * 1000) % 10**8}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    actor_cfg = ActorConfig(
        task=TASK, steps=steps, eval_episodes=0, final_eval_episodes=0, eval_at_start=False,
        eval_every=0, final_sync_timeout_s=5, **(actor or {}),
    )  # fmt: skip
    js = JobSpec(
        job=job, train=TrainConfig(task=TASK), actor=actor_cfg, link=link,
        cpu_latency_us=cpu_latency_us, cpu_placement=cpu_placement,
    )  # fmt: skip
    spec_path = workdir / f"{job}.json"
    js.save(spec_path)
    place = placement(js, endpoint)
    cmds = role_commands(spec_path, js, endpoint, workdir / job, place)  # the job's own argv
    cmds["recorder/0"] += list(recorder_args)
    with cpus.restricted(None if place is None else set(place.shared)):
        report = _run_link(job, endpoint, cmds, record, workdir / job / "logs", env, alternate)
    report["cpu_placement"] = place and {"control": place.control, "shared": place.shared}
    return report


def _run_link(
    job: str, endpoint: str, cmds: dict, record: bool, logdir: Path, env, alternate=None
) -> dict:
    from robot_io.link import Inbox, Keys, open_router
    from robot_io.liveness import LivenessMonitor
    from robot_io.messages import Heartbeat
    from robot_io.tasks import get_task

    router = open_router(endpoint)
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


def step_split(report: dict) -> dict[str, float]:
    """Where one step of a link round went (ms), from the processes' own counters: the env
    step in the robot; the command's and the observation's one-way transit (sent -> decoded
    by the receiving loop, zenoh and inbox hand-offs included); the robot's remaining work
    (validation, building and encoding the observation); the actor's own work outside its
    wait for the robot (policy, safety layer, transitions, teleop poll)."""
    c, rc = report["counters"], report.get("robot_counters", {})
    n, per_step = report["train_steps"], 1e3 / report["steps_per_s"]
    if not n or not rc.get("steps"):
        return {}
    ms = lambda us, k: us / max(k, 1) / 1e3  # noqa: E731
    env = ms(rc["env_step_us"], rc["steps"])
    cmd = ms(rc.get("cmd_transit_us", 0), rc.get("cmds", 0))
    obs = ms(c.get("obs_transit_us", 0), n)
    wait = ms(c["robot_wait_us"], n)
    return {
        "step": per_step,
        "env.step": env,
        "cmd transit": cmd,
        "obs transit": obs,
        "robot other": wait - env - cmd - obs,
        "actor own + resets": per_step - wait,
    }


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


def recorder_toggled(steps: int, rounds: int, workdir: Path, toggle_s: float = 2.0) -> dict:
    """The recorder's cost within runs: the listening windows' rates against their quiet
    neighbours' (:func:`window_pairs`); the job's defaults otherwise (peer sessions, robot's
    loop isolated). What the recorder costs while idle (its process, heartbeats, writer
    thread) is in both windows and not in this figure."""
    rounds_pairs, mb = [], []
    for _ in range(rounds):
        rep = link_loop(steps, True, workdir, recorder_args=("--toggle-s", str(toggle_s)))
        w = window_rates(rep["robot_beats"], toggle_s)
        got = window_pairs(w, w)
        rounds_pairs.append(got)
        mb.append(rep["mcap_mb_per_s"])
        print(
            f"toggled round: {rep['steps_per_s']:.1f} steps/s, {len(got)} listening windows, "
            f"cost {1 - _ratio(got):+.1%}"
            if got
            else "toggled round: no windows",
            flush=True,
        )
    return {**_ratio_summary(rounds_pairs, toggle_s), "mb_per_s_half_time": statistics.median(mb)}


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


def usage_per_step(report: dict) -> dict[str, dict[str, float]]:
    """Each process's CPU ms and context switches per env step of a link round (the actor's
    over its training loop; the robot's and the recorder's from their heartbeats just
    before the actor started and just after it ended). Switches are counts, so they do not
    vary with the machine's load as timings do."""
    n = max(report["train_steps"], 1)
    return {name: {k: v / n for k, v in u.items()} for name, u in report.get("usage", {}).items()}


def _sender(endpoint: str, job: str, batches: int, n: int) -> None:
    import zenoh

    from robot_io.link import Keys, open_session
    from robot_io.messages import TransitionBatch, encode

    s = open_session(endpoint)
    pub = s.declare_publisher(
        Keys(job).transitions, congestion_control=zenoh.CongestionControl.BLOCK
    )
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((n, 42)).astype(np.float32).tolist()
    act = rng.uniform(-1, 1, (n, 7)).astype(np.float32).tolist()
    time.sleep(1.0)
    for k in range(batches):
        msg = TransitionBatch(
            first=k * n, obs=obs, action=act, reward=[0.0] * n, next_obs=obs,
            terminated=[False] * n, truncated=[False] * n, is_intervention=[False] * n,
            policy_version=[1] * n, episode=[0] * n, step=list(range(n)),
        )  # fmt: skip
        pub.put(encode(msg))
    time.sleep(1.0)
    pub.undeclare()
    s.close()


def link_capacity(batches: int = 1500, n: int = 64) -> dict:
    """Transitions/s from a sender process through the router into the learner's intake."""
    import tempfile

    from learners.process import Learner

    from learners.sac import SACConfig
    from learners.trainer import TrainConfig
    from robot_io.link import Keys, free_port, open_router, open_session

    job = "capacity"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(endpoint)
    session = open_session(endpoint)
    cfg = TrainConfig(task=TASK, steps=batches * n, sac=SACConfig())
    with tempfile.TemporaryDirectory() as tmp:
        learner = Learner(session, Keys(job), cfg, tmp, resume=False)
        ctx = mp.get_context("spawn")
        p = ctx.Process(target=_sender, args=(endpoint, job, batches, n))
        p.start()
        total = batches * n
        t_first = None
        deadline = time.monotonic() + 300
        while (
            learner.transitions + learner.counters["lost"] < total and time.monotonic() < deadline
        ):
            b = learner.inbox.get(timeout=0.5)
            if b is None:
                if not p.is_alive() and learner.inbox.q.empty():
                    break
                continue
            if t_first is None:
                t_first = time.perf_counter() - 1e-9
            learner.ingest(b)
        elapsed = time.perf_counter() - t_first
        p.join(30)
        res = {
            "transitions": learner.transitions,
            "sent": total,
            "lost": learner.counters["lost"],
            "per_s": learner.transitions / elapsed,
            "batch": n,
        }
        learner.close()
    session.close()
    router.close()
    return res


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
        "LeRobot GaussianActorPolicy.select_action": lerobot_select_action(60, 7),
        "hilserve TanhGaussianActor.act": ours,
        "hilserve actor policy (numpy)": lambda: fast.act(obs, False),
    }
    out = side_by_side(
        contenders, baseline="LeRobot GaussianActorPolicy.select_action", rounds=rounds,
        seconds=seconds,
    )  # fmt: skip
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", type=Path, default=Path("runs/bench/link"))
    ap.add_argument(
        "--skip", nargs="*", default=[], help="overhead toggled alternated capacity inference idle"
    )
    ap.add_argument(
        "--toggle-steps",
        type=int,
        default=6000,
        help="env steps of each toggled or alternated round",
    )
    ap.add_argument(
        "--only",
        nargs="*",
        default=None,
        help='link rows to run (e.g. "link, peer" "link+record, peer"), with their bare rows: '
        "fewer rows per round keep each link round nearer its bare one",
    )
    ap.add_argument(
        "--cpu-latency-us",
        type=lambda v: None if v == "none" else int(v),
        default=0,
        help="the CPU latency request of the bare loop and the jobs (none: no request); with "
        "a request, a peer link+record row and a bare row without one are added",
    )
    args = ap.parse_args()
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    results: dict = {"machine": machine()}
    if "inference" not in args.skip:
        inf = inference(args.rounds, 2.0)
        print_table(
            "Policy inference, batch 1, obs 60, [256, 256]",
            inf,
            "calls",
            "LeRobot GaussianActorPolicy.select_action",
        )
        for name, r in inf.items():
            r["ms"] = 1e3 / r["per_s"]
            print(
                f"{name}: {r['ms']:.3f} ms back to back, {r['after_wait_ms']:.3f} ms after 6 ms idle (median)"
            )
        results["inference"] = inf
    if "idle" not in args.skip:
        idle = idle_penalty()
        print("\nIdle penalty: median ms per call after a sleep of the given length")
        for k, v in idle.items():
            print(f"  {k:55s} {v:7.3f} ms")
        results["idle"] = idle
    if "capacity" not in args.skip:
        cap = link_capacity()
        print(
            f"\nLink capacity: {cap['per_s']:.0f} transitions/s ({cap['transitions']} of {cap['sent']} received, {cap['lost']} lost, batches of {cap['batch']})"
        )
        results["capacity"] = cap
    if "toggled" not in args.skip:
        tog = recorder_toggled(args.toggle_steps, args.rounds, args.out)
        if tog["windows"]:
            print(
                f"\nRecorder, toggled every {tog['toggle_s']:.0f} s, {tog['windows']} listening "
                "windows against their quiet neighbours: cost " + _windows_text(tog, cost=True)
            )
        results["recorder_toggled"] = tog
    if "alternated" not in args.skip:
        alt = overhead_alternated(
            args.toggle_steps, args.rounds, args.out, 2.0, args.cpu_latency_us
        )
        if alt["windows"]:
            print(
                f"\nActor overhead, link+record and bare alternating every {alt['toggle_s']:.0f} "
                f"s, {alt['windows']} link windows against their bare neighbours, x bare: "
                + _windows_text(alt, cost=False)
            )
        results["overhead_alternated"] = alt
    if "overhead" not in args.skip:
        from robot_io import cpus
        from robot_io.link import HOT_INBOX

        qos = args.cpu_latency_us
        place = cpus.plan(1, shared_min=cpus.SHARED_MIN["isolate"])
        core = place.control[0] if place else None  # where a placed robot's loop runs
        # bare rows: name -> (CPU latency request, CPU of the loop; None: the scheduler's)
        bares = {"bare": (qos, core), "bare" + UNPINNED: (qos, None)}
        if qos is not None:
            bares["bare" + NO_QOS] = (None, core)
        # name, recorder, sessions, CPU latency request (None: none), environment of the
        # job's processes (None: hilserve's defaults), the job's cpu_placement, and the bare
        # row it is compared with (the same request, the loop placed alike)
        variants = [
            ("link", False, "client", qos, None, "isolate", "bare"),
            ("link+record", True, "client", qos, None, "isolate", "bare"),
            ("link, peer", False, "peer", qos, None, "isolate", "bare"),
            ("link+record, peer", True, "peer", qos, None, "isolate", "bare"),
            ("link+record, peer" + UNPLACED, True, "peer", qos, None, "none", "bare" + UNPINNED),
            ("link+record, peer" + RX2, True, "peer", qos, {"ZENOH_RUNTIME": RX2_RUNTIME},
             "isolate", "bare"),
            ("link+record, peer" + CALLBACK, True, "peer", qos, {HOT_INBOX: "callback"},
             "isolate", "bare"),
            ("link+record, peer" + SWAP_BETWEEN, True, "peer", qos, None, "isolate", "bare"),
        ]  # fmt: skip
        if qos is not None:
            variants += [
                ("link+record, peer" + NO_QOS, True, "peer", None, None, "isolate", "bare" + NO_QOS)
            ]
        if args.only is not None:
            unknown = set(args.only) - {v[0] for v in variants}
            if unknown:
                ap.error(
                    f"--only: no such rows {sorted(unknown)}; rows: {[v[0] for v in variants]}"
                )
            variants = [v for v in variants if v[0] in args.only]
            bares = {b: bares[b] for b in {v[6] for v in variants}}
        base_of = {v[0]: v[6] for v in variants} | {b: b for b in bares}
        rows = {**{b: [] for b in bares}, **{v[0]: [] for v in variants}}
        reports = {v[0]: [] for v in variants}
        for _ in range(args.rounds):
            for name, (us, cpu) in bares.items():
                rows[name].append(bare_loop(args.steps, us, cpu))
            for name, rec, link, us, env, placement, _base in variants:
                rep = link_loop(
                    args.steps, rec, args.out, link, us, env, placement, ACTOR.get(name)
                )
                rows[name].append(rep["steps_per_s"])
                reports[name].append(rep)
            print("round:", {k: round(v[-1], 1) for k, v in rows.items()}, flush=True)
        ov = {}
        for name, rates in rows.items():
            base = rows[base_of[name]]
            ratios = [r / b for r, b in zip(rates, base, strict=True)]
            ov[name] = {
                "per_s": statistics.median(rates),
                "min_per_s": min(rates),
                "max_per_s": max(rates),
                "ratio": statistics.median(ratios),
                "best_ratio": max(rates) / max(base),
                "against": base_of[name],
            }
        print_table(
            f"Actor loop, lift, env steps/s (CPU latency request: {qos} us; robot's loop on "
            f"CPU {core}; x bare: against the bare loop with the same request, on the "
            "robot's CPU unless unplaced)", ov, "steps", "bare",
        )  # fmt: skip
        print(
            "Fastest round / fastest bare round (this VM's noise only ever slows a round):\n"
            + "\n".join(
                f"  {name}: {r['best_ratio']:.2f}x ({r['against']})"
                for name, r in ov.items()
                if name in reports
            )
        )
        for name, reps in reports.items():
            split = step_split(max(reps, key=lambda r: r["steps_per_s"]))
            print(
                f"{name}, fastest round, ms per step: "
                + ", ".join(f"{k} {v:.3f}" for k, v in split.items())
            )
            for r in reps:
                r["step_split_ms"] = step_split(r)
                r["usage_per_step"] = usage_per_step(r)
        print("\nPer env step, median of rounds: CPU ms / context switches of each process")
        for name, reps in reports.items():
            per = [r["usage_per_step"] for r in reps]
            cells = [
                f"{p} {statistics.median(u[p]['cpu_ms'] for u in per):.2f} ms / "
                f"{statistics.median(u[p]['ctx_switches'] for u in per):.1f}"
                for p in per[0]
            ]
            print(f"  {name}: " + ", ".join(cells))
        rec_cost = {}
        for link in ("", ", peer"):
            if "link+record" + link not in reports or "link" + link not in reports:
                continue
            rec_cost[link or ", client"] = [
                1 - a["steps_per_s"] / b["steps_per_s"]
                for a, b in zip(reports["link+record" + link], reports["link" + link], strict=True)
            ]
        lat = [r["swap_latency_ms"] for rs in reports.values() for r in rs if r["swap_latency_ms"]]
        mb = [r["mcap_mb_per_s"] for rs in reports.values() for r in rs if "mcap_mb_per_s" in r]
        if mb:
            print(f"\nRecorder: {statistics.median(mb):.2f} MB/s written")
        for link, cost in rec_cost.items():
            print(
                f"  throughput cost{link}: {statistics.median(cost):+.1%} (rounds: {[f'{c:+.1%}' for c in cost]})"
            )
        if lat:
            print(
                f"Weights swap latency (publish -> in use): p50 {statistics.median([x['p50'] for x in lat]):.1f} ms, p99 {max(x['p99'] for x in lat):.1f} ms (worst round), {sum(x['n'] for x in lat)} swaps"
            )
        swaps = [sw for rs in reports.values() for r in rs for sw in r.get("swaps_ms", [])]
        if swaps:
            results["swaps"] = swap_summary(swaps)
            print(swap_text(results["swaps"]))
        by_row = {n: [sw for r in rs for sw in r.get("swaps_ms", [])] for n, rs in reports.items()}
        by_row = {n: swap_summary(sw) for n, sw in by_row.items() if sw}
        if len(by_row) > 1:  # rows may swap differently (SWAP_BETWEEN): each row's own
            results["swaps_by_row"] = by_row
            for name, summary in by_row.items():
                print(f"{name}:\n{swap_text(summary)}")
        results["overhead"] = {"table": ov, "reports": reports, "recorder_cost": rec_cost}
    (args.out / "results.json").write_text(json.dumps(results, indent=2, default=str))


if __name__ == "__main__":
    main()
