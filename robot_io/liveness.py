"""Liveness of a job's processes: each holds a zenoh liveliness token *and* sends heartbeats
from its main loop (a process stuck in Python keeps its token alive, so liveliness alone does
not detect a hang). :class:`Presence` is a process's own side, :class:`LivenessMonitor` the
watcher's (the runner's): ``dead`` when the token goes, ``hung`` when heartbeats stop while
the token stays, ``stopped`` when the process said so before leaving."""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import zenoh

from robot_io.link import Inbox, Keys
from robot_io.messages import Heartbeat, encode


def process_usage() -> dict[str, int]:
    """This process's CPU time (ms, user + system) and context switches (voluntary and
    not) so far, all threads: what each heartbeat reports beside the process's counters."""
    import resource

    ru = resource.getrusage(resource.RUSAGE_SELF)
    return {
        "cpu_ms": int((ru.ru_utime + ru.ru_stime) * 1e3),
        "ctx_switches": ru.ru_nvcsw + ru.ru_nivcsw,
    }


MAX_PERIOD_S = 5.0
"""The longest heartbeat period the monitor believes."""


class Presence:
    """A liveliness token plus heartbeats sent from the caller's loop via :meth:`beat`.
    Each heartbeat carries the process's counters and its :func:`process_usage`."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        role: str,
        index: int = 0,
        period_s: float = 0.5,
        counters: Counter | None = None,
    ):
        self.role, self.index, self.period_s = role, index, period_s
        self.counters = counters if counters is not None else Counter()
        self.state = "starting"
        self._token = session.liveliness().declare_token(keys.alive(role, index))
        self._pub = session.declare_publisher(keys.heartbeat(role, index))
        self._seq = 0
        self._last = 0.0
        self.beat(force=True)

    def beat(self, state: str | None = None, force: bool = False) -> None:
        if state is not None and state != self.state:
            self.state, force = state, True
        now = time.monotonic()
        if not force and now - self._last < self.period_s:
            return
        self._last = now
        self._seq += 1
        hb = Heartbeat(
            seq=self._seq,
            role=self.role,
            index=self.index,
            pid=os.getpid(),
            state=self.state,
            period_s=self.period_s,
            # dict() copies in one C call: other threads' counts cannot change it mid-copy
            counters={**{k: int(v) for k, v in dict(self.counters).items()}, **process_usage()},
        )
        self._pub.put(encode(hb))

    def close(self, state: str = "stopped") -> None:
        self.beat(state=state, force=True)
        self._token.undeclare()
        self._pub.undeclare()


@dataclass
class PeerStatus:
    role: str
    index: int
    token: bool = False
    last_beat: float | None = None  # monotonic time of the last heartbeat
    heartbeat: Heartbeat | None = None
    ever_seen: bool = False
    lost_at: float | None = None
    history: list[str] = field(default_factory=list)

    @property
    def name(self) -> str:
        return f"{self.role}/{self.index}"


class LivenessMonitor:
    """Watches the tokens and heartbeats of a job's processes.

    :meth:`status` reports each peer as ``alive``, ``hung`` (token alive, no heartbeat for
    ``hang_after_s``), ``dead`` (token gone after it was seen) or ``stopped`` (said so in its
    last heartbeat before its token went away)."""

    def __init__(self, session: zenoh.Session, keys: Keys, hang_after_s: float = 3.0):
        self.keys = keys
        self.hang_after_s = hang_after_s
        self.peers: dict[str, PeerStatus] = {}
        self.counters: Counter = Counter()
        self._lock = threading.Lock()
        self._prefix = f"{keys.root}/alive/"
        self._live = session.liveliness().declare_subscriber(
            f"{keys.root}/alive/**", self._on_token, history=True
        )
        self._beats = Inbox(session, f"{keys.root}/heartbeat/**", Heartbeat, self.counters)

    def _peer(self, role: str, index: int) -> PeerStatus:
        name = f"{role}/{index}"
        if name not in self.peers:
            self.peers[name] = PeerStatus(role, index)
        return self.peers[name]

    def _on_token(self, sample: zenoh.Sample) -> None:
        rest = str(sample.key_expr)[len(self._prefix) :]
        try:
            role, idx = rest.rsplit("/", 1)
            index = int(idx)
        except ValueError:
            self.counters["dropped.alive"] += 1
            return
        with self._lock:
            p = self._peer(role, index)
            if sample.kind == zenoh.SampleKind.PUT:
                p.token, p.ever_seen, p.lost_at = True, True, None
                p.history.append("token")
            else:
                p.token, p.lost_at = False, time.monotonic()
                p.history.append("token lost")

    def forget(self, name: str) -> None:
        """Drop what is known of a peer (before it is restarted under the same name)."""
        with self._lock:
            self.peers.pop(name, None)

    def poll(self) -> None:
        for hb in self._beats.drain():
            with self._lock:
                p = self._peer(hb.role, hb.index)
                p.last_beat, p.heartbeat = time.monotonic(), hb

    def state(self, name: str) -> str:
        self.poll()
        with self._lock:
            p = self.peers.get(name)
            if p is None or not p.ever_seen:
                return "unknown"
            if not p.token:
                stopped = p.heartbeat is not None and p.heartbeat.state in ("stopped", "done")
                return "stopped" if stopped else "dead"
            if p.last_beat is None:
                return "starting"
            # a heartbeat's own period counts up to MAX_PERIOD_S: a process (or a forged
            # heartbeat) that claims beats hours apart cannot hide a hang that long
            period = min(p.heartbeat.period_s, MAX_PERIOD_S) if p.heartbeat else 0.5
            if time.monotonic() - p.last_beat > max(self.hang_after_s, 4 * period):
                return "hung"
            return "alive"

    def status(self) -> dict[str, str]:
        return {name: self.state(name) for name in list(self.peers)}

    def heartbeat(self, name: str) -> Heartbeat | None:
        self.poll()
        p = self.peers.get(name)
        return p.heartbeat if p else None

    def close(self) -> None:
        self._live.undeclare()
        self._beats.close()


DIE_WITH_PARENT = "HILSERVE_DIE_WITH_PARENT"
"""Set (to the runner's pid) in the environment of every process the runner starts: the
process asks the kernel for a SIGTERM when the runner's thread that started it ends
(:func:`die_with_parent`), so no job process outlives its supervisor."""


def die_with_parent() -> None:
    """Linux: SIGTERM this process when its parent goes (``PR_SET_PDEATHSIG``), if the
    runner asked for it; exit at once if the parent is gone already."""
    expected = os.environ.get(DIE_WITH_PARENT)
    if not expected or not sys.platform.startswith("linux"):
        return
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(1, signal.SIGTERM, 0, 0, 0)  # PR_SET_PDEATHSIG
    if os.getppid() != int(expected):  # it died before the request was made
        os.kill(os.getpid(), signal.SIGTERM)
