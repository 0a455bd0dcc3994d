"""The MCAP recorder: a kill -9 loses at most the last flush period; rotation keeps every file
readable on its own."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader

from robot_io.link import Keys, open_session
from robot_io.liveness import LivenessMonitor
from robot_io.messages import Observation, decode, encode, floats
from robot_io.recorder import Recorder


def read_truncated(path: Path) -> tuple[list[Observation], dict]:
    """Every message of the complete chunks of a file that has no footer."""
    out, meta, channels = [], {}, {}
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Metadata):
                    meta[rec.name] = rec.metadata
                elif isinstance(rec, Message) and channels[rec.channel_id].endswith("/obs"):
                    out.append(decode(Observation, rec.data))
        except (McapError, EOFError, ValueError, AssertionError):
            pass  # the torn tail
    return out, meta


def test_kill_9_loses_at_most_the_last_flush_period(router, tmp_path):
    endpoint, rsession = router
    keys = Keys("rec")
    monitor = LivenessMonitor(rsession, keys)
    cmd = [sys.executable, "-m", "service.cli", "record", "--job", "rec", "--connect",
           endpoint, "--out", str(tmp_path), "--flush-every-s", "0.5"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    session = open_session(endpoint)
    try:
        t0 = time.monotonic()
        while monitor.state("recorder/0") != "alive":
            assert time.monotonic() - t0 < 120, "recorder did not start"
            time.sleep(0.05)
        pub = session.declare_publisher(keys.obs(0))
        for i in range(300):
            pub.put(encode(Observation(seq=i, episode=0, step=i, obs=[float(i)] * 42)))
            time.sleep(0.002)
        time.sleep(1.5)  # > 2 flush periods: everything above is on disk
        for i in range(300, 310):  # these may be lost with the kill
            pub.put(encode(Observation(seq=i, episode=0, step=i, obs=[float(i)] * 42)))
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        pub.undeclare()
    finally:
        if proc.poll() is None:
            proc.kill()
        session.close()
        monitor.close()
    (path,) = tmp_path.glob("*.mcap")
    with open(path, "rb") as f, pytest.raises(McapError):  # no footer: a seeking reader refuses it
        list(make_reader(f).iter_messages())
    got, meta = read_truncated(path)
    steps = [o.step for o in got]
    assert steps[:300] == list(range(300)), "an early message is missing or out of order"
    assert meta["hilserve"]["job"] == "rec"


def test_rotation_by_size_keeps_every_file_readable(router, tmp_path):
    endpoint, _ = router
    keys = Keys("rot")
    rec_session = open_session(endpoint)
    rec = Recorder(rec_session, keys, tmp_path, {"task": "lift"}, rotate_bytes=20_000,
                   chunk_size=4_000, flush_every_s=0.2)  # fmt: skip
    session = open_session(endpoint)
    # as the robot publishes observations: blocking, so a loaded machine slows the burst
    # instead of dropping from it
    pub = session.declare_publisher(keys.obs(0), congestion_control=zenoh.CongestionControl.BLOCK)
    time.sleep(0.5)
    n = 200
    rng = np.random.default_rng(0)  # incompressible values: ~1 KB per message after zstd
    for i in range(n):
        pub.put(encode(Observation(episode=0, step=i, obs=floats(rng.standard_normal(42)))))
    time.sleep(1.0)
    files = rec.close()
    pub.undeclare()
    session.close()
    rec_session.close()
    assert len(files) > 2
    steps = []
    for f in files:
        with open(f, "rb") as fh:
            reader = make_reader(fh)
            meta = {m.name: m.metadata for m in reader.iter_metadata()}
            assert meta["hilserve"]["task"] == "lift"
            for schema, channel, msg in reader.iter_messages():
                if channel.topic == keys.obs(0):
                    assert schema.name == "hilserve.Observation"
                    steps.append(decode(Observation, msg.data).step)
    assert steps == list(range(n))


def test_log_time_is_when_each_message_entered_the_link(router, tmp_path):
    """Drained only once a second, messages still get their own times: a peer's stamp
    (taken by its put) or the router's (taken on arrival) for a client's message."""
    endpoint, _ = router
    keys = Keys("stamps")
    rec_session = open_session(endpoint, peer=True)
    rec = Recorder(rec_session, keys, tmp_path, drain_every_s=1.0)
    peer, client = open_session(endpoint, peer=True), open_session(endpoint)
    pubs = {0: peer.declare_publisher(keys.obs(0)), 1: client.declare_publisher(keys.obs(1))}
    time.sleep(1.0)
    sent = {}  # (robot, step) -> (ns before put, ns after put)
    for i in range(5):
        for robot, pub in pubs.items():
            t = time.time_ns()
            pub.put(encode(Observation(episode=0, step=i, obs=[0.0] * 42)))
            sent[robot, i] = (t, time.time_ns())
        time.sleep(0.1)
    time.sleep(0.3)
    files = rec.close()
    for p in pubs.values():
        p.undeclare()
    for s in (peer, client, rec_session):
        s.close()
    got, times = {}, []
    with open(files[0], "rb") as fh:
        for _, channel, msg in make_reader(fh).iter_messages(log_time_order=False):
            times.append(msg.log_time)
            if channel.topic.endswith("/obs"):
                robot = int(channel.topic.split("/")[3])
                got[robot, decode(Observation, msg.data).step] = msg
    assert got.keys() == sent.keys()
    for (robot, i), (before, after) in sent.items():
        m = got[robot, i]
        assert m.publish_time == m.log_time
        slack = 1_000_000 if robot == 0 else 50_000_000  # the router stamps on arrival
        assert before <= m.log_time <= after + slack, (robot, i, m.log_time - before)
    assert times == sorted(times)  # written in timestamp order
