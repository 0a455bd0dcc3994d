"""Bare zenoh round trip, Python to Python (the floor under the link's per-step cost): an
echo process and this one, 1.5 KB payloads, BLOCK congestion control. Both as clients of a
router session opened here, then both as peers (connected to the router and, through its
gossip, directly to each other). Compares Python callbacks feeding a queue (what
``robot_io.link.Inbox`` does) with zenoh's ``FifoChannel`` handler read by ``recv()``, and
(``spin``) an echo that busy-polls its channel with ``os.sched_yield`` between tries.

With ``--work-ms W`` the echo busy-works W ms before each reply, as the robot's env step
does, and the round trip is reported beyond that work: what waking a process that has
waited W ms costs.

    .venv/bin/python -m benchmarks.zenoh_pingpong [--n 3000] [--work-ms 6 --modes callback,channel,spin]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import queue
import time

import numpy as np
import zenoh

from robot_io.link import free_port, open_router, open_session

BLOCK = zenoh.CongestionControl.BLOCK


def _subscriber(session, key: str, mode: str):
    if mode == "channel":
        sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(64))
        return sub, lambda: sub.recv().payload.to_bytes()
    if mode == "spin":
        sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(64))

        def spin() -> bytes:
            while (sample := sub.try_recv()) is None:
                os.sched_yield()  # sleep(0) or short sleeps lost the whole gain
            return sample.payload.to_bytes()

        return sub, spin
    q: queue.Queue = queue.Queue()
    sub = session.declare_subscriber(key, lambda s: q.put(s.payload.to_bytes()))
    return sub, lambda: q.get(timeout=5)


def _echo(endpoint: str, mode: str, peer: bool = False, work_s: float = 0.0) -> None:
    s = open_session(endpoint, peer=peer)
    pub = s.declare_publisher("pp/b", congestion_control=BLOCK)
    _sub, get = _subscriber(s, "pp/a", mode)
    while (m := get()) != b"stop":
        t = time.perf_counter()
        while time.perf_counter() - t < work_s:  # busy, as an env step is
            pass
        pub.put(m)
    s.close()


def round_trip(mode: str, n: int, peer: bool = False, work_s: float = 0.0) -> dict:
    """Round-trip percentiles beyond the echo's ``work_s``. ``mode`` is the echo's receive
    path; the pinger uses the same, except that a ``spin`` echo faces a ``channel`` pinger
    (the actor side blocks)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(endpoint)
    p = mp.get_context("spawn").Process(target=_echo, args=(endpoint, mode, peer, work_s))
    p.start()
    s = open_session(endpoint, peer=peer)
    pub = s.declare_publisher("pp/a", congestion_control=BLOCK)
    _sub, get = _subscriber(s, "pp/b", "channel" if mode == "spin" else mode)
    time.sleep(2.0)  # the echo process is up and subscribed
    payload, rtts = b"x" * 1500, []
    for _ in range(n):
        t = time.perf_counter()
        pub.put(payload)
        get()
        rtts.append(time.perf_counter() - t - work_s)
    pub.put(b"stop")
    p.join(30)
    s.close()
    router.close()
    a = np.asarray(rtts[100:]) * 1e3  # after warm-up
    return {
        k: float(np.percentile(a, q)) for k, q in (("p50_ms", 50), ("p90_ms", 90), ("p99_ms", 99))
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--n", type=int, default=3000)
    ap.add_argument("--work-ms", type=float, default=0.0, help="echo's busy work per reply")
    ap.add_argument("--modes", default="callback,channel", help="of callback, channel, spin")
    args = ap.parse_args()
    beyond = f" beyond {args.work_ms:g} ms of work" if args.work_ms else ""
    for peer in (False, True):
        for mode in args.modes.split(","):
            r = round_trip(mode, args.n, peer, args.work_ms / 1e3)
            link = "peer-to-peer" if peer else "via router"
            print(
                f"{link:12s} {mode:8s} round trip{beyond}: p50 {r['p50_ms']:.3f} ms, "
                f"p90 {r['p90_ms']:.3f} ms, p99 {r['p99_ms']:.3f} ms",
                flush=True,
            )


if __name__ == "__main__":
    main()
