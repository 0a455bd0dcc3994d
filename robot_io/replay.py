"""Replaying recorded MCAP logs on zenoh at their recorded timing, like ``rosbag play``.

Why: a recorded job can drive the same consumers again (a dashboard, Foxglove through a
bridge, a new actor or learner under test, the recorder itself) without the robot, the
actor or the learner; under another job name it runs next to live jobs without touching them.

What is sent: the recorded payloads, byte for byte, on their recorded topics (or renamed
from ``hil/<job>/...`` to ``hil/<new job>/...``), in file order (the recorder writes what
arrived in timestamp order). Message ``i`` is sent at ``t0 + (log_time_i - log_time_0) / speed``: every
send is scheduled from the start of the pass, never from the previous send, so a late send
does not delay the ones after it. A sleep gets within :data:`SPIN_S` of the deadline and a
spin does the rest. A log time before the previous one (the recorder's wall clock stepped
back) is sent right after the previous message.

Truncated files (a crashed run) are replayed up to their last complete chunk and reported in
:attr:`ReplayReport.truncated`; that is not an error.

Beware of what a replay into the original namespace of a live job reaches: the recording
holds commands (``robot/<i>/cmd``), teleop commands and policy weights too; filter them with
``topics`` or replay under another ``job``.
"""

from __future__ import annotations

import random
import threading
import time
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from fnmatch import fnmatchcase
from pathlib import Path

import numpy as np
import zenoh
from mcap.exceptions import McapError
from mcap.reader import make_reader
from tqdm import tqdm

from robot_io.link import DEFAULT_PORT, Keys, open_session
from robot_io.logs import LogFiles, LogMessage

DEFAULT_CONNECT = f"tcp/127.0.0.1:{DEFAULT_PORT}"
SPIN_S = 0.0015
"""The last stretch before a deadline is spun (the OS oversleeps by up to about a ms)."""
KEEP_LATENESS = 100_000
"""Lateness samples kept for the percentiles; exact up to this many sends, sampled after."""


@dataclass
class ReplayReport:
    """What a :func:`replay` sent, how it ended, and how well it kept to the schedule."""

    files: list[Path]
    speed: float
    sent: int = 0
    per_topic: Counter[str] = field(default_factory=Counter)
    """Messages sent per published (renamed) topic."""
    passes: int = 0
    """Complete passes over the files (more than one with ``loop``)."""
    truncated: bool = False
    reason: str | None = None
    """Why the truncated files end early, ``"<file name>: <reason>"`` joined with ``"; "``."""
    interrupted: bool = False
    """Stopped by the ``stop`` event or Ctrl-C before the end."""
    wall_s: float = 0.0
    late_p50_ms: float = 0.0
    """Percentiles of each send's lateness: its actual send time minus its scheduled one."""
    late_p99_ms: float = 0.0
    late_max_ms: float = 0.0

    @property
    def rate(self) -> float:
        """Messages sent per second."""
        return self.sent / self.wall_s if self.wall_s > 0 else 0.0

    def summary(self) -> str:
        lines = [
            f"replayed {self.sent} messages from {len(self.files)} file(s) in {self.wall_s:.2f} s"
            f" at {self.speed:g}x ({self.rate:.0f} msg/s, {self.passes} complete pass(es)"
            f"{', interrupted' if self.interrupted else ''})",
            f"lateness vs schedule: p50 {self.late_p50_ms:.3f} ms, p99 {self.late_p99_ms:.3f} ms,"
            f" max {self.late_max_ms:.3f} ms",
        ]
        if self.truncated:
            lines.append(f"truncated (replayed up to the last complete chunk): {self.reason}")
        lines += [f"  {n:8d}  {topic}" for topic, n in sorted(self.per_topic.items())]
        return "\n".join(lines)


class _Lateness:
    """Send lateness samples (seconds): all of them up to ``keep``, then a uniform reservoir,
    so an endless loop stays in bounded memory; the maximum is always exact."""

    def __init__(self, keep: int = KEEP_LATENESS):
        self.keep = keep
        self.samples: list[float] = []
        self.seen = 0
        self.max = 0.0
        self._rng = random.Random(0)

    def add(self, late_s: float) -> None:
        self.seen += 1
        self.max = max(self.max, late_s)
        if len(self.samples) < self.keep:
            self.samples.append(late_s)
        elif (j := self._rng.randrange(self.seen)) < self.keep:
            self.samples[j] = late_s

    def fill(self, report: ReplayReport) -> None:
        if self.samples:
            p50, p99 = np.percentile(self.samples, [50, 99]) * 1e3
            report.late_p50_ms, report.late_p99_ms = float(p50), float(p99)
            report.late_max_ms = self.max * 1e3


def split_topic(topic: str) -> tuple[str, str]:
    """``hil/<job>/<rest>`` -> ``(job, rest)``; anything else is not a hilserve topic."""
    parts = topic.split("/", 2)
    if len(parts) < 3 or parts[0] != "hil" or not parts[1] or not parts[2]:
        raise ValueError(f"topic {topic!r} is not under hil/<job>/: not a hilserve recording")
    return parts[1], parts[2]


class _Routes:
    """Which recorded topics are sent and under which key (cached per topic)."""

    def __init__(self, topics: str | Sequence[str] | None, job: str | None):
        if isinstance(topics, str):
            topics = [topics]
        self.patterns = list(topics) if topics is not None else None
        self.job = Keys(job).job if job is not None else None
        self._routes: dict[str, str | None] = {}

    def _route(self, topic: str) -> str | None:
        original, rest = split_topic(topic)
        if self.patterns is not None and not any(fnmatchcase(rest, p) for p in self.patterns):
            return None
        return f"hil/{self.job or original}/{rest}"

    def __call__(self, topic: str) -> str | None:
        if topic not in self._routes:
            self._routes[topic] = self._route(topic)
        return self._routes[topic]

    def keeps(self, topic: str) -> bool:
        return self(topic) is not None


def _wait_until(deadline: float, stop: threading.Event) -> bool:
    """Sleep until ``SPIN_S`` before ``deadline`` (a ``perf_counter`` time), then spin to it
    (yielding the GIL); False if ``stop`` was set meanwhile."""
    while (left := deadline - time.perf_counter()) > SPIN_S:
        if stop.wait(left - SPIN_S):
            return False
    while time.perf_counter() < deadline:
        time.sleep(0)
    return not stop.is_set()


def _summary_count(path: Path, routes: _Routes) -> int | None:
    """Messages of ``path`` that will be sent, from its summary (None: no summary, e.g. a
    truncated file)."""
    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except (McapError, EOFError, ValueError, AssertionError, KeyError):
        return None
    if summary is None or summary.statistics is None:
        return None
    counts = summary.statistics.channel_message_counts
    return sum(n for ch, n in counts.items() if routes.keeps(summary.channels[ch].topic))


def _total(files: list[Path], routes: _Routes) -> int | None:
    counts = [_summary_count(p, routes) for p in files]
    return None if None in counts else sum(counts)


class _Sender:
    """One session's publishers (one per key, declared on first use) and the pass loop."""

    def __init__(self, session: zenoh.Session, speed: float, routes: _Routes, bar: tqdm):
        self.session, self.speed, self.routes, self.bar = session, speed, routes, bar
        self.lateness = _Lateness()
        self._pubs: dict[str, zenoh.Publisher] = {}

    def publisher(self, key: str) -> zenoh.Publisher:
        if key not in self._pubs:
            self._pubs[key] = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK
            )
        return self._pubs[key]

    def one_pass(
        self,
        messages: Iterable[LogMessage],
        report: ReplayReport,
        stop: threading.Event,
    ) -> bool:
        """Send one pass of ``messages`` on schedule; False if stopped before the end."""
        t0 = log0 = None
        offset = 0.0
        for m in messages:
            key = self.routes(m.topic)
            if key is None:
                continue
            pub = self.publisher(key)  # declared before the wait, not in the send's time
            if t0 is None:
                t0, log0 = time.perf_counter(), m.log_time
            offset = max(offset, (m.log_time - log0) / 1e9 / self.speed)
            if not _wait_until(t0 + offset, stop):
                return False
            self.lateness.add(time.perf_counter() - (t0 + offset))
            pub.put(m.data)
            report.sent += 1
            report.per_topic[key] += 1
            self.bar.update()
        return True

    def close(self) -> None:
        for pub in self._pubs.values():
            pub.undeclare()


def _files(paths: Iterable[str | Path]) -> list[Path]:
    files = sorted(Path(p) for p in paths)
    if not files:
        raise ValueError("no MCAP file to replay")
    missing = [str(p) for p in files if not p.is_file()]
    if missing:
        raise FileNotFoundError(f"no such MCAP file: {', '.join(missing)}")
    return files


def replay(
    paths: Iterable[str | Path],
    connect: str = DEFAULT_CONNECT,
    speed: float = 1.0,
    topics: str | Sequence[str] | None = None,
    loop: bool = False,
    job: str | None = None,
    progress: bool = True,
    session: zenoh.Session | None = None,
    stop: threading.Event | None = None,
) -> ReplayReport:
    """Publish the messages of the MCAP files ``paths`` (taken in name order) at their
    recorded timing divided by ``speed``.

    - ``connect``: the router endpoint; a session is opened there (and closed at the end)
      unless ``session`` is given.
    - ``speed``: > 0; ``float("inf")`` (or any very large value) sends as fast as possible.
    - ``topics``: glob patterns (:func:`fnmatch.fnmatchcase`, where ``*`` also matches
      ``/``) matched against the topic relative to ``hil/<job>/``, e.g. ``robot/*/obs``;
      None: every topic.
    - ``job``: publish ``hil/<job>/...`` instead of each message's recorded namespace.
    - ``loop``: start again from the beginning after the end until ``stop`` is set or
      Ctrl-C; each pass is scheduled from its own start.

    Ctrl-C (KeyboardInterrupt) and ``stop`` end the replay early with ``interrupted=True``.
    """
    if not speed > 0:
        raise ValueError(f"speed must be > 0, got {speed!r}")
    files = _files(paths)
    routes = _Routes(topics, job)
    total = None if loop else _total(files, routes)
    stop = stop if stop is not None else threading.Event()
    report = ReplayReport(files=files, speed=speed)
    logs = LogFiles(files)
    own = session is None
    session = open_session(connect) if own else session
    bar = tqdm(total=total, desc="replay", unit="msg", disable=not progress)
    sender = _Sender(session, speed, routes, bar)
    start = time.perf_counter()
    try:
        while True:
            before = report.sent
            if not sender.one_pass(logs, report, stop):
                report.interrupted = True
                break
            report.passes += 1
            if not loop or report.sent == before:  # an empty pass would loop idly forever
                break
    except KeyboardInterrupt:
        report.interrupted = True
    finally:
        report.wall_s = time.perf_counter() - start
        bar.close()
        sender.close()
        if own:
            session.close()
    report.truncated = bool(logs.truncated)
    report.reason = "; ".join(f"{p.name}: {r}" for p, r in logs.truncated.items()) or None
    sender.lateness.fill(report)
    return report


def main(
    files: Sequence[str | Path],
    connect: str = DEFAULT_CONNECT,
    speed: float = 1.0,
    topics: Sequence[str] | None = None,
    loop: bool = False,
    job: str | None = None,
) -> ReplayReport:
    """The ``hilserve replay`` entry: replay ``files`` with a progress bar, print a summary."""
    report = replay(files, connect, speed=speed, topics=topics or None, loop=loop, job=job)
    print(report.summary())
    return report
