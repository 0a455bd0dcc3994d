"""The zenoh link: key expressions, sessions, typed inboxes, heartbeats and liveness.

Rules this module enforces (facts measured on eclipse-zenoh 1.10, see docs/architecture.md):

- sessions are opened in the process that uses them (never fork after one is open);
- zenoh callbacks only decode and enqueue; every zenoh call (put, reply, get) happens in the
  process's own threads;
- liveliness tokens survive a hung Python loop, so each process also sends heartbeats from
  its main loop, and :class:`LivenessMonitor` reports a process whose token is alive but
  whose heartbeats stopped as ``hung``.
"""

from __future__ import annotations

import json
import os
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import zenoh

from robot_io.messages import DecodeError, Message, decode

ZENOH_RUNTIME = "(rx: (worker_threads: 1))"
"""zenoh's thread pools for every hilserve process, unless ``ZENOH_RUNTIME`` is set already:
one receive worker instead of zenoh's default two. The callbacks that run there need the GIL
anyway, and a second worker only added wake-ups: 7.6 against 9.0 context switches per env
step in the robot, 9.3 against 11.1 in the actor (the 2026-12-16 run of `benchmarks.link`,
docs/BENCHMARKS.md). zenoh reads the variable once per process, when its first pool starts
(the first session opened), not at import."""
os.environ.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME)

DEFAULT_PORT = 7447
M = TypeVar("M", bound=Message)


class Keys:
    """Key expressions of one job (see ../shared/DESIGN.md)."""

    def __init__(self, job: str):
        if not job or any(c in job for c in "/*$?#"):
            raise ValueError(f"invalid job name {job!r}: no '/', '*', '$', '?' or '#'")
        self.job = job
        self.root = f"hil/{job}"

    def obs(self, i: int = 0) -> str:
        return f"{self.root}/robot/{i}/obs"

    def cmd(self, i: int = 0) -> str:
        return f"{self.root}/robot/{i}/cmd"

    def reset(self, i: int = 0) -> str:
        return f"{self.root}/robot/{i}/reset"

    def camera(self, i: int = 0) -> str:
        return f"{self.root}/robot/{i}/camera"

    def teleop(self, i: int = 0) -> str:
        return f"{self.root}/teleop/{i}"

    def teleop_status(self, i: int = 0) -> str:
        return f"{self.root}/teleop/{i}/status"

    def transitions_of(self, i: int) -> str:
        """Actor ``i``'s transition batches (the link's rules let only actor ``i`` put here,
        and the learner drops a batch whose ``actor`` is not its key's)."""
        return f"{self.root}/transitions/{i}"

    @property
    def transitions(self) -> str:
        """Every actor's transition batches (what the learner subscribes)."""
        return f"{self.root}/transitions/*"

    @property
    def policy(self) -> str:
        return f"{self.root}/policy"

    def metrics(self, role: str, i: int | None = None) -> str:
        """Process ``i`` of ``role``'s metrics rows; None: every process's of the role."""
        return f"{self.root}/metrics/{role}/{'*' if i is None else i}"

    def heartbeat(self, role: str, i: int = 0) -> str:
        return f"{self.root}/heartbeat/{role}/{i}"

    def alive(self, role: str, i: int = 0) -> str:
        return f"{self.root}/alive/{role}/{i}"

    @property
    def all(self) -> str:
        return f"{self.root}/**"


@dataclass(frozen=True)
class Credentials:
    """What one process presents to the job's router (and peers): its user and password;
    for a peer, also the job's dictionary and rules to check the peers that reach it."""

    user: str
    password: str
    dictionary_file: str | None = None
    acl: dict | None = None

    @classmethod
    def load(cls, path: str | Path) -> Credentials:
        d = json.loads(Path(path).read_text())
        return cls(d["user"], d["password"], d.get("dictionary_file"), d.get("acl"))

    def client(self) -> Credentials:
        """The user and password alone (what a remote client needs)."""
        return Credentials(self.user, self.password)

    def to_dict(self) -> dict:
        d = {"user": self.user, "password": self.password}
        if self.dictionary_file is not None:
            d |= {"dictionary_file": self.dictionary_file, "acl": self.acl}
        return d


def zenoh_config(
    mode: str = "client",
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    creds: Credentials | None = None,
) -> zenoh.Config:
    """A zenoh config with multicast scouting off (jobs on one host must not find each
    other by accident): ``client`` sessions connect to ``connect``; a ``router`` listens.
    With ``creds``, the session authenticates with them (``transport.auth.usrpwd``), and a
    router or peer that holds the job's dictionary and rules checks whoever connects to it
    and enforces the rules (``access_control``; :mod:`robot_io.auth`).

    A ``peer`` stamps what it puts with its zenoh (HLC) timestamp, as the router stamps a
    client's messages: the recorder logs that time. Peers are local to the router's
    machine (:func:`open_session`), so their clocks are the router's."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    if mode == "peer":
        conf.insert_json5("timestamping/enabled", "true")
        # of two peers that learn of each other, only the one with the greater zenoh id dials:
        # when both did, with credentials, a pair sometimes ended with no link between them
        # and the router not relaying either (measured: 5 of 30 robot-actor pairs never
        # matched in 10 s; 0 of 90 with this)
        conf.insert_json5("scouting/gossip/autoconnect_strategy",
                          '{"peer": {"to_router": "always", "to_peer": "greater-zid"}}')  # fmt: skip
    conf.insert_json5("scouting/multicast/enabled", "false")
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if creds is not None:
        usrpwd = {"user": creds.user, "password": creds.password}
        if creds.dictionary_file and mode != "client":
            usrpwd["dictionary_file"] = creds.dictionary_file
        conf.insert_json5("transport/auth/usrpwd", json.dumps(usrpwd))
        if creds.acl is not None and mode != "client":
            conf.insert_json5("access_control", json.dumps(creds.acl))
    return conf


PEER_LISTEN = "tcp/127.0.0.1:0"
"""Where a ``peer`` session listens: loopback, any free port (peers of one machine's job)."""


def is_loopback(endpoint: str) -> bool:
    host = endpoint.split("/", 1)[-1].rsplit(":", 1)[0].strip("[]")
    return host in ("127.0.0.1", "localhost", "::1")


def open_session(
    connect: str | list[str], peer: bool = False, creds: Credentials | None = None
) -> zenoh.Session:
    """A client session connected to the router at ``connect`` (``tcp/HOST:PORT``).

    ``peer``: a peer session instead, connected to the router and listening on loopback, so
    that the job's other peers (a robot and its actor) reach it directly: one hop instead of
    two through the router for the observations and commands (zenoh's gossip, through the
    router, tells each peer where the others listen). Only for a router on this machine."""
    endpoints = [connect] if isinstance(connect, str) else list(connect)
    if peer:
        if not all(is_loopback(e) for e in endpoints):
            raise ValueError(f"peer sessions are for a router on this machine, not {endpoints}")
        conf = zenoh_config("peer", connect=endpoints, listen=[PEER_LISTEN], creds=creds)
        return zenoh.open(conf)
    return zenoh.open(zenoh_config("client", connect=endpoints, creds=creds))


def open_router(
    listen: str = f"tcp/127.0.0.1:{DEFAULT_PORT}", creds: Credentials | None = None
) -> zenoh.Session:
    """A session in router mode: the job's router when no zenohd runs (the embedded
    default); with ``creds`` (the job's router credentials, its dictionary and rules) it
    admits only the job's users, each to its own keys."""
    return zenoh.open(zenoh_config("router", listen=[listen], creds=creds))


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def decode_counted[T: Message](
    cls: type[T], payload: bytes, counters: Counter
) -> tuple[T | None, str | None]:
    """Decode a ``cls`` message, or count it as dropped (``dropped``, ``dropped.<kind>``) and
    return the reason: what every receiver on the link does with a bad payload."""
    try:
        return decode(cls, payload), None
    except DecodeError as e:
        counters["dropped"] += 1
        counters[f"dropped.{cls.kind}"] += 1
        return None, str(e)


class Inbox[M: Message]:
    """A subscriber that decodes ``cls`` messages into a queue; malformed ones are dropped
    and counted in ``counters`` (``dropped``, ``dropped.<reason class>``)."""

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        cls: type[M],
        counters: Counter | None = None,
        check: Callable[[str, M], bool] | None = None,
    ):
        """``check(key, msg)``: whether a decoded message may come on the key it came on
        (e.g. actor 2's batches only on ``transitions/2``); the others are dropped and
        counted (``dropped.<kind>.key``)."""
        self.cls = cls
        self.key = key
        self.check = check
        self.q: queue.Queue[M] = queue.Queue()
        self.counters = counters if counters is not None else Counter()
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _item(self, msg: M):
        """What is queued for a decoded message (subclasses add context, e.g. a time)."""
        return msg

    def _on_sample(self, sample: zenoh.Sample) -> None:
        msg, _ = decode_counted(self.cls, sample.payload.to_bytes(), self.counters)
        if msg is not None and self.check is not None and not self.check(str(sample.key_expr), msg):
            self.counters["dropped"] += 1
            self.counters[f"dropped.{self.cls.kind}.key"] += 1
        elif msg is not None:
            self.q.put(self._item(msg))

    def get(self, timeout: float | None = None) -> M | None:
        try:
            return self.q.get(timeout=timeout)
        except queue.Empty:
            return None

    def wake(self) -> None:
        """End the reader's current (or next) :meth:`get` with None, now."""
        self.q.put(None)

    def drain(self) -> list[M]:
        out = []
        while True:
            try:
                if (msg := self.q.get_nowait()) is not None:
                    out.append(msg)
            except queue.Empty:
                return out

    def close(self) -> None:
        self._sub.undeclare()


def key_index(key: str) -> int | None:
    """The process index a key ends with (``.../transitions/2`` -> 2), None for none."""
    last = key.rsplit("/", 1)[-1]
    return int(last) if last.isdigit() else None


def from_actor_key(key: str, batch) -> bool:
    """A transition batch's ``actor`` is the one its key names."""
    return key_index(key) == batch.actor


def from_index_key(key: str, msg) -> bool:
    """A metrics row's ``index`` is the process its key names."""
    return key_index(key) == msg.index


WAKE = b"hilserve/wake"
"""The attachment of the session-local samples that wake a :class:`ChannelInbox`'s reader."""


class ChannelInbox[M: Message]:
    """A subscriber for a hot key: zenoh's receive worker pushes each sample into a channel
    (no Python callback, no GIL, no hand-off through a queue), and the reader's own thread,
    blocked in the channel's ``recv`` without the GIL, wakes once and decodes it.

    zenoh-python's ``recv`` takes no timeout, so a waker thread ends a blocked ``recv`` when
    the reader's deadline passes, or at once on :meth:`wake` (safe from a zenoh callback: it
    only sets an event): it puts a sample with the :data:`WAKE` attachment on the key, for
    this session only (``Locality.SESSION_LOCAL``: it never crosses the link and is never
    recorded). The waker sleeps until the reader's deadline, at most ``tick_s`` at a time; a
    reader whose deadline is nearer than that kicks it awake, so short timeouts cost a
    wake-up each and suit this class less than :class:`Inbox`.

    Malformed payloads are dropped and counted as in :class:`Inbox`; a wake sample that
    comes from elsewhere only wakes the reader."""

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        cls: type[M],
        counters: Counter | None = None,
        capacity: int = 4096,
        tick_s: float = 0.05,
    ):
        self.cls, self.key, self.tick_s = cls, key, tick_s
        self.counters = counters if counters is not None else Counter()
        self.counters["wakes"] += 0  # the waker thread adds no key to a dict being copied
        self._session = session
        self._sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(capacity))
        self._blocked = False  # the reader is in recv(), its deadline in _deadline
        self._deadline: float | None = None
        self._poked = False
        self._in_get = False
        self._waits = 0  # how many times the reader blocked
        self._closing = False
        self._kick = threading.Event()
        self._waker = threading.Thread(target=self._wake_loop, name=f"waker:{key}", daemon=True)
        self._waker.start()

    def wake(self) -> None:
        """End the reader's current (or next) :meth:`get` with None, now."""
        self._poked = True
        self._kick.set()

    def _wake_loop(self) -> None:
        woken = -1  # the blocked recv() last woken, by its number
        while not self._closing:
            pending = self._blocked and self._waits != woken
            deadline = self._deadline if pending else None
            wait = self.tick_s
            if deadline is not None:
                wait = min(wait, max(deadline - time.monotonic(), 0))
            if self._kick.wait(wait):
                self._kick.clear()
            if self._closing:
                return
            if not self._blocked or self._waits == woken:
                continue
            if self._poked or (self._deadline is not None and time.monotonic() >= self._deadline):
                woken = self._waits
                self._put_wake()

    def _put_wake(self) -> None:
        self.counters["wakes"] += 1  # first: the woken reader may read the counters at once
        self._session.put(
            self.key, b"", attachment=WAKE, allowed_destination=zenoh.Locality.SESSION_LOCAL
        )

    def _decode(self, sample: zenoh.Sample) -> M | None:
        att = sample.attachment
        if att is not None and att.to_bytes() == WAKE:
            return None
        msg, _ = decode_counted(self.cls, sample.payload.to_bytes(), self.counters)
        return msg

    def get(self, timeout: float | None = None) -> M | None:
        """The next message, or None once ``timeout`` seconds passed or :meth:`wake` was
        called."""
        self._in_get = True
        try:
            return self._get(None if timeout is None else time.monotonic() + timeout)
        finally:
            self._in_get = False

    def _get(self, deadline: float | None) -> M | None:
        while True:
            if self._closing:
                return None
            if self._poked:
                self._poked = False
                return None
            sample = self._sub.try_recv()
            if sample is None:
                if deadline is not None and time.monotonic() >= deadline:
                    return None
                self._deadline = deadline
                self._waits += 1
                self._blocked = True  # before the checks below: the waker reads it
                try:
                    if self._poked:  # a wake() since the check above, maybe unseen
                        continue  # by the waker: the loop's top returns None
                    if deadline is not None and deadline - time.monotonic() < self.tick_s:
                        self._kick.set()  # the waker may sleep a whole tick_s
                    sample = self._sub.recv()
                finally:
                    self._blocked = False
            if (msg := self._decode(sample)) is not None:
                return msg

    def drain(self) -> list[M]:
        out = []
        while (sample := self._sub.try_recv()) is not None:
            if (msg := self._decode(sample)) is not None:
                out.append(msg)
        return out

    def close(self) -> None:
        """Also from another thread than the reader's: a reader still in :meth:`get` is
        woken (it returns None) before the subscriber goes. A second call does nothing."""
        if self._closing:
            return
        self._closing = True
        self._kick.set()
        self._waker.join()
        deadline = time.monotonic() + 5.0
        while self._in_get and time.monotonic() < deadline:
            self._put_wake()
            time.sleep(0.005)
        self._sub.undeclare()


HOT_INBOX = "HILSERVE_HOT_INBOX"
"""An environment variable: ``callback`` gives the hot keys (lockstep commands and
observations) a callback :class:`Inbox` instead of a :class:`ChannelInbox`. For A/B runs
(`benchmarks.link`'s "callback inboxes" row), and as a way back should a channel misbehave."""


def hot_inbox[M: Message](
    session: zenoh.Session, key: str, cls: type[M], counters: Counter | None = None
) -> ChannelInbox[M] | Inbox[M]:
    """The inbox for a key that each lockstep step waits on (see :data:`HOT_INBOX`)."""
    kind = os.environ.get(HOT_INBOX, "channel")
    if kind not in ("channel", "callback"):
        raise ValueError(f"{HOT_INBOX} must be channel or callback, not {kind!r}")
    return (ChannelInbox if kind == "channel" else Inbox)(session, key, cls, counters)
