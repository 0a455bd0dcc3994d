"""The robot behind a real zenoh link on loopback: resets, lockstep and realtime pacing,
dropped bad input, liveliness and heartbeats of a real process."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from robot_io.client import RobotClient
from robot_io.link import Keys, open_session
from robot_io.liveness import LivenessMonitor
from robot_io.robot import RobotServer
from robot_io.tasks import make_env


@pytest.fixture()
def robot_server(router):
    """A RobotServer on its own session and thread; yields a factory taking the pacing."""
    endpoint, _ = router
    started = []

    def start(pacing="lockstep", job="t", peer=False):
        session = open_session(endpoint, peer=peer)
        env = make_env("lift")
        server = RobotServer(session, Keys(job), env, pacing=pacing)
        stop = threading.Event()
        th = threading.Thread(target=server.run, args=(stop,), daemon=True)
        th.start()
        started.append((session, env, server, stop, th))
        return server

    yield start
    for session, env, server, stop, th in started:
        stop.set()
        th.join(5)
        server.close()
        session.close()
        env.close()


def client(endpoint, counters, job="t", peer=False):
    session = open_session(endpoint, peer=peer)
    return session, RobotClient(session, Keys(job), 0, counters)


@pytest.mark.parametrize("peer", [False, True], ids=["clients", "peers"])
def test_lockstep_reset_and_steps_match_the_simulator(router, robot_server, peer):
    """Also with robot and actor as zenoh peers (direct, beside the router): the same
    steps, the same drops."""
    from collections import Counter

    endpoint, _ = router
    server = robot_server("lockstep", peer=peer)
    counters = Counter()
    session, rc = client(endpoint, counters, peer=peer)
    try:
        o = rc.reset(episode=0, seed=123, timeout=20)
        lift_env = make_env("lift")  # as fresh as the robot's (soft resets keep ~1e-4 m residue)
        ref = lift_env.reset(seed=123)
        np.testing.assert_array_equal(o.obs_array(), ref)
        rng = np.random.default_rng(0)
        for t in range(1, 6):
            a = rng.uniform(-1, 1, 7).astype(np.float32)
            o = rc.step(0, t, a, "policy", 0, timeout=10)
            r = lift_env.step(a)
            assert o.step == t and o.cmd_seq > 0
            np.testing.assert_array_equal(np.asarray(o.action, np.float32), a)
            np.testing.assert_array_equal(o.obs_array(), r.obs)
        # a command for a step that is not the next one is stale: dropped and counted
        pub = session.declare_publisher(Keys("t").cmd(0))
        from robot_io.messages import ActionCommand, encode

        pub.put(encode(ActionCommand(episode=0, step=99, action=[0.0] * 7)))
        pub.put(encode(ActionCommand(episode=7, step=6, action=[0.0] * 7)))
        pub.put(b"{not json")
        pub.put(encode(ActionCommand(episode=0, step=6, action=[float("nan")] * 7)))  # -> null
        pub.put(encode(ActionCommand(episode=0, step=6, action=[0.0] * 3)))  # wrong length
        deadline = time.time() + 5
        while time.time() < deadline and server.counters["dropped"] < 3:
            time.sleep(0.05)
        assert server.counters["stale_cmd"] == 2
        assert server.counters["dropped.action_command"] == 2
        assert server.counters["dropped.bad_action"] == 1
        assert server.counters["steps"] == 5  # none of them moved the arm
        # and the robot still works
        o = rc.step(0, 6, np.zeros(7, np.float32), "policy", 0, timeout=10)
        assert o.step == 6
        pub.undeclare()
    finally:
        rc.close()
        session.close()
        lift_env.close()


def test_peer_sessions_are_only_for_a_router_on_this_machine():
    with pytest.raises(ValueError, match="this machine"):
        open_session("tcp/10.1.2.3:7447", peer=True)


RX_THREADS = """
import os, sys, time
from robot_io.link import open_session
s = open_session(sys.argv[1])
time.sleep(0.3)
task = f"/proc/{os.getpid()}/task"
names = [open(f"{task}/{t}/comm").read().strip() for t in os.listdir(task)]
print(sum(n.startswith("rx-") for n in names))
s.close()
"""


@pytest.mark.parametrize(("preset", "expected"), [(None, 1), ("(rx: (worker_threads: 3))", 3)])
def test_processes_run_one_zenoh_receive_worker_unless_told_otherwise(router, preset, expected):
    endpoint, _ = router
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    if preset:
        env["ZENOH_RUNTIME"] = preset
    out = subprocess.run(
        [sys.executable, "-c", RX_THREADS, endpoint], env=env, capture_output=True, text=True,
        check=True, timeout=60,
    )  # fmt: skip
    assert int(out.stdout.split()[-1]) == expected  # zenoh's own default is 2


def test_channel_inbox_times_out_wakes_on_demand_and_keeps_its_wakes_local(router):
    """The hot keys' inbox: messages in order, a bad payload dropped and counted, a timeout
    that ends a blocked ``recv``, a :meth:`wake` from another thread that ends a long one,
    and wake samples that no other session ever sees."""
    from robot_io.link import ChannelInbox
    from robot_io.messages import Heartbeat, encode

    endpoint, _ = router
    reader, writer = open_session(endpoint, peer=True), open_session(endpoint, peer=True)
    inbox = ChannelInbox(reader, "hil/t/x", Heartbeat)
    seen = []
    spy = writer.declare_subscriber("hil/t/x", lambda s: seen.append(s.payload.to_bytes()))
    try:
        time.sleep(1.0)  # the peers' routes
        t = time.monotonic()
        assert inbox.get(timeout=0.3) is None
        assert 0.3 <= time.monotonic() - t < 5.0
        for seq in (1, 2):
            hb = Heartbeat(seq=seq, role="x", index=0, pid=1, state="s", period_s=1.0)
            writer.put("hil/t/x", encode(hb))
            writer.put("hil/t/x", b"garbage")
        assert [inbox.get(timeout=10).seq for _ in range(2)] == [1, 2]
        assert inbox.counters["dropped.heartbeat"] == 1  # the one between them
        time.sleep(0.5)
        assert inbox.drain() == [] and inbox.counters["dropped.heartbeat"] == 2
        wakes = inbox.counters["wakes"]

        def wake_once_blocked():  # a wake() before the reader blocks needs no wake sample
            until = time.monotonic() + 30
            while not inbox._blocked and time.monotonic() < until:
                time.sleep(0.01)
            inbox.wake()

        threading.Thread(target=wake_once_blocked).start()
        t = time.monotonic()
        assert inbox.get(timeout=60) is None
        assert time.monotonic() - t < 30  # woken, not timed out
        assert inbox.counters["wakes"] == wakes + 1  # a wake sample ended the blocked recv
        time.sleep(0.5)
        assert b"" not in seen and len(seen) == 4  # the writer's own puts only
        # closed from another thread while its reader waits: the reader gets None
        got = []
        reader_th = threading.Thread(target=lambda: got.append(inbox.get(timeout=60)))
        reader_th.start()
        time.sleep(0.3)
        inbox.close()
        reader_th.join(10)
        assert got == [None]
    finally:
        spy.undeclare()
        inbox.close()
        reader.close()
        writer.close()


@pytest.mark.parametrize("kind", [None, "callback", "polling"])
def test_the_hot_keys_inbox_is_a_channel_unless_told_otherwise(router, monkeypatch, kind):
    from robot_io.link import HOT_INBOX, ChannelInbox, Inbox, hot_inbox
    from robot_io.messages import Observation

    endpoint, _ = router
    if kind is not None:
        monkeypatch.setenv(HOT_INBOX, kind)
    session = open_session(endpoint)
    try:
        if kind == "polling":
            with pytest.raises(ValueError, match=HOT_INBOX):
                hot_inbox(session, "hil/t/robot/0/obs", Observation)
            return
        inbox = hot_inbox(session, "hil/t/robot/0/obs", Observation)
        assert type(inbox) is (Inbox if kind == "callback" else ChannelInbox)
        inbox.wake()
        assert inbox.get(timeout=30) is None and inbox.drain() == []
        inbox.close()
    finally:
        session.close()


def test_malformed_reset_query_gets_an_error_reply(router, robot_server):
    endpoint, _ = router
    server = robot_server("lockstep")
    session = open_session(endpoint)
    try:
        replies = list(session.get(Keys("t").reset(0), payload=b"garbage", timeout=10))
        assert len(replies) == 1 and replies[0].ok is None
        assert "reset_request" in replies[0].err.payload.to_string()
        assert server.counters["dropped.reset_request"] == 1
    finally:
        session.close()


def test_realtime_pacing_holds_the_last_command_at_the_control_rate(router, robot_server):
    from collections import Counter

    endpoint, _ = router
    server = robot_server("realtime")
    session, rc = client(endpoint, Counter())
    try:
        rc.reset(episode=0, seed=1, timeout=20)
        t0 = time.monotonic()
        seen = []
        while time.monotonic() - t0 < 1.0:
            o = rc.obs_in.get(timeout=0.5)
            # step 0 is the published copy of the reset reply: it travels apart from the
            # reply and can land after reset() drained the inbox; it executed no action
            if o is not None and o.step > 0:
                seen.append(o)
        # 20 Hz without any command: the arm steps anyway, holding the zero action
        assert 15 <= len(seen) <= 22, len(seen)
        assert all(o.cmd_seq == -1 and o.action == [0.0] * 7 for o in seen)
        assert [o.step for o in seen] == list(range(seen[0].step, seen[0].step + len(seen)))
        up = [0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0]
        from robot_io.messages import ActionCommand, encode

        rc.cmd_pub.put(encode(ActionCommand(seq=42, episode=0, step=0, action=up)))
        held = []
        while len(held) < 5:
            o = rc.obs_in.get(timeout=1.0)
            assert o is not None
            if o.cmd_seq == 42:
                held.append(o)
        assert all(o.action == up for o in held)  # the command is held step after step
        assert len({o.cmd_applied_ns for o in held}) == 1  # applied once, then held
        # a command that lands mid-period takes over at the next physics substep (2 ms apart),
        # not at the next period: sent 25 ms after an observation (which leaves ~10 ms before
        # the period ends), it would otherwise wait ~35 ms
        down = [0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0]
        rc.obs_in.drain()
        assert rc.obs_in.get(timeout=1.0) is not None
        time.sleep(0.025)
        sent = time.time_ns()
        rc.cmd_pub.put(encode(ActionCommand(seq=43, episode=0, step=0, action=down)))
        o = rc.obs_in.get(timeout=1.0)
        while o is not None and o.cmd_seq != 43:
            o = rc.obs_in.get(timeout=1.0)
        assert o is not None and o.action == down
        assert 0 < (o.cmd_applied_ns - sent) / 1e6 < 20, (o.cmd_applied_ns - sent) / 1e6
        assert server.counters["missed_deadlines"] <= 2
    finally:
        rc.close()
        session.close()


def _spawn_robot(endpoint: str, job: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "service.cli", "robot", "--job", job, "--connect", endpoint]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _wait_state(monitor, name, state, timeout):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if monitor.state(name) == state:
            return time.monotonic() - t0
        time.sleep(0.05)
    raise AssertionError(f"{name} not {state} after {timeout} s: {monitor.state(name)}")


def test_a_hung_process_is_reported_hung_and_a_killed_one_dead(router):
    endpoint, session = router
    monitor = LivenessMonitor(session, Keys("live"), hang_after_s=2.0)
    proc = _spawn_robot(endpoint, "live")
    try:
        _wait_state(monitor, "robot/0", "alive", 120)
        os.kill(proc.pid, signal.SIGSTOP)  # frozen: its token outlives its main loop
        took = _wait_state(monitor, "robot/0", "hung", 10)
        assert took < 4.0
        assert monitor.peers["robot/0"].token  # the token alone would have said alive
        os.kill(proc.pid, signal.SIGCONT)
        _wait_state(monitor, "robot/0", "alive", 10)
        os.kill(proc.pid, signal.SIGKILL)
        took = _wait_state(monitor, "robot/0", "dead", 10)
        assert took < 3.0
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        monitor.close()


def test_the_policy_slot_keeps_the_newest_weights_and_when_they_arrived(router):
    """Weights over a real link: an older version after a newer one is superseded, a
    malformed payload is dropped and counted, and ``take_timed`` gives the time the newest
    arrived (after its publish stamp, before the take)."""
    from collections import Counter

    from robot_io.client import PolicySlot
    from robot_io.messages import PolicyWeights, encode

    endpoint, _ = router
    reader, writer = open_session(endpoint), open_session(endpoint)
    counters = Counter()
    slot = PolicySlot(reader, Keys("t"), counters)
    try:
        time.sleep(0.5)
        assert slot.take(-1) is None and slot.take_timed(-1) is None
        stamps = {}
        for v in (2, 1, 3):
            msg = PolicyWeights(seq=v, version=v, config={}, data=b"w" * 1000)
            stamps[v] = msg.stamp
            writer.put(Keys("t").policy, encode(msg))
            time.sleep(0.2)
        writer.put(Keys("t").policy, b"\x00not weights")
        deadline = time.monotonic() + 10
        while counters["dropped.policy_weights"] < 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        msg, arrived = slot.take_timed(0)
        assert msg.version == 3 and msg.data == b"w" * 1000
        assert stamps[3] <= arrived <= time.time()
        assert counters["policy_superseded"] == 1  # version 1, after 2
        assert counters["dropped.policy_weights"] == 1
        assert slot.take(3) is None  # nothing newer than what the actor holds
    finally:
        slot.close()
        reader.close()
        writer.close()


def _first_take(slot):
    """An ``idle`` for a wait that takes the slot's first weights, and the list that gets
    their (version, time taken)."""
    taken = []

    def idle():
        if (got := slot.take_timed(0)) is not None and not taken:
            taken.append((got[0].version, time.monotonic()))

    return taken, idle


@pytest.mark.parametrize("kind", ["channel", "callback"])
def test_weights_that_arrive_during_a_slow_step_are_swapped_in_before_it_ends(
    router, monkeypatch, kind
):
    """A robot that takes 0.8 s over a step, and weights published 0.2 s into it: the
    slot's arrival wakes the step's wait, ``idle`` takes the weights then, and the step
    still returns its observation (for either kind of inbox on the hot key)."""
    from collections import Counter

    from robot_io.client import PolicySlot
    from robot_io.messages import ActionCommand, Observation, PolicyWeights, decode, encode

    monkeypatch.setenv("HILSERVE_HOT_INBOX", kind)
    endpoint, _ = router
    keys = Keys("t")
    robot = open_session(endpoint)
    session, rc = client(endpoint, Counter())
    slot = PolicySlot(session, keys, rc.counters, on_arrival=rc.wake)
    obs_pub = robot.declare_publisher(keys.obs(0))
    cmds = []

    def on_cmd(sample):  # no zenoh call in here: the stalled robot runs in its own thread
        cmds.append((decode(ActionCommand, sample.payload.to_bytes()), time.monotonic()))

    def stalled_robot():
        while not cmds:
            time.sleep(0.005)
        cmd, _ = cmds[0]
        time.sleep(0.2)
        robot.put(keys.policy, encode(PolicyWeights(seq=1, version=7, config={}, data=b"w")))
        time.sleep(0.6)
        obs_pub.put(encode(Observation(episode=cmd.episode, step=cmd.step, obs=[0.5])))

    sub = robot.declare_subscriber(keys.cmd(0), on_cmd)
    taken, idle = _first_take(slot)

    try:
        time.sleep(0.5)
        th = threading.Thread(target=stalled_robot, daemon=True)
        th.start()
        obs = rc.step(3, 1, np.zeros(7), "policy", 0, timeout=10.0, idle=idle)
        returned = time.monotonic()
        th.join(5)
        assert (obs.episode, obs.step, obs.obs) == (3, 1, [0.5])
        assert taken and taken[0][0] == 7
        sent = cmds[0][1]
        assert taken[0][1] - sent < 0.6  # taken while the robot was still stalled
        assert returned - taken[0][1] > 0.2  # ... well before the observation came
    finally:
        sub.undeclare()
        slot.close()
        rc.close()
        session.close()
        robot.close()


def test_weights_that_arrive_during_a_slow_reset_are_swapped_in_before_it_ends(router):
    """A robot that takes 0.8 s to answer a reset, and weights published 0.2 s into it: the
    slot's arrival wakes the reset's wait for its reply, ``idle`` takes the weights then,
    and the reset still returns the robot's first observation."""
    from collections import Counter

    from robot_io.client import PolicySlot
    from robot_io.messages import Observation, PolicyWeights, ResetRequest, decode, encode

    endpoint, _ = router
    keys = Keys("t")
    robot = open_session(endpoint)
    session, rc = client(endpoint, Counter())
    slot = PolicySlot(session, keys, rc.counters, on_arrival=rc.wake)
    queryable = robot.declare_queryable(keys.reset(0))  # a channel: no zenoh call in a callback
    asked = []

    def slow_robot():
        query = queryable.recv()
        asked.append(time.monotonic())
        req = decode(ResetRequest, query.payload.to_bytes())
        time.sleep(0.2)
        robot.put(keys.policy, encode(PolicyWeights(seq=1, version=5, config={}, data=b"w")))
        time.sleep(0.6)
        query.reply(keys.reset(0), encode(Observation(episode=req.episode, step=0, obs=[0.25])))

    taken, idle = _first_take(slot)

    try:
        time.sleep(0.5)
        th = threading.Thread(target=slow_robot, daemon=True)
        th.start()
        obs = rc.reset(4, 123, timeout=10.0, idle=idle)
        returned = time.monotonic()
        th.join(5)
        assert (obs.episode, obs.step, obs.obs) == (4, 0, [0.25])
        assert taken and taken[0][0] == 5
        assert taken[0][1] - asked[0] < 0.6  # taken while the robot was still resetting
        assert returned - taken[0][1] > 0.2
        assert rc._replies is None  # the reset's queue is gone with it
    finally:
        queryable.undeclare()
        slot.close()
        rc.close()
        session.close()
        robot.close()
