"""Teleop over real zenoh: one controller at a time, hand-back on silence, and human actions
recorded as interventions by a real actor driving a real robot."""

from __future__ import annotations

import threading
import time
from collections import Counter

import numpy as np

from learners.actor import Actor
from learners.config import JobConfig
from robot_io.link import Inbox, Keys
from robot_io.messages import TeleopCommand, TeleopStatus, TransitionBatch, encode
from robot_io.robot import RobotServer
from robot_io.tasks import make_env
from robot_io.teleop import TeleopArbiter

UP = [0.0, 0.0, 0.5, 0.0, 0.0, 0.0, -1.0]


def settle(arb, until, timeout=5.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        arb.poll()
        if until():
            return
        time.sleep(0.01)
    raise AssertionError("timed out")


def test_one_controller_at_a_time_and_silence_hands_back(link):
    keys = Keys("tele")
    counters = Counter()
    arb = TeleopArbiter(link(), keys, 0, 7, counters, hold_timeout_s=0.3, release_after_s=1.0)
    status = Inbox(link(), keys.teleop_status(0), TeleopStatus)
    client = link()
    pub = client.declare_publisher(keys.teleop(0))
    time.sleep(0.3)

    def send(who, **kw):
        pub.put(encode(TeleopCommand(client=who, action=UP, **kw)))

    send("alice", intervene=True)
    settle(arb, lambda: arb.human_action() is not None)
    assert arb.controller == "alice" and counters["teleop.takeovers"] == 1
    np.testing.assert_array_equal(arb.human_action(), np.float32(UP))

    send("bob", intervene=True)  # alice still holds it: refused, with the reason
    settle(arb, lambda: counters["teleop.refused"] == 1)
    assert arb.controller == "alice"
    refusals = []
    t0 = time.monotonic()
    while not refusals and time.monotonic() - t0 < 5:
        refusals = [m for m in status.drain() if m.refused]
        time.sleep(0.02)
    assert refusals[0].refused_client == "bob" and "alice" in refusals[0].refused
    assert "takeover" in refusals[0].refused

    # alice goes silent mid-intervention: control returns to the policy within the timeout
    t_last = time.monotonic()
    send("alice", intervene=True)
    settle(arb, lambda: arb.human_action() is None)
    assert 0.3 <= time.monotonic() - t_last < 0.3 + 0.7  # at the hold timeout, not before
    assert counters["teleop.timeouts"] == 1

    send("bob", intervene=True, takeover=True)  # an explicit takeover is allowed
    settle(arb, lambda: arb.controller == "bob")
    assert counters["teleop.forced_takeovers"] == 1
    pub.put(b"not a command")
    settle(arb, lambda: counters["dropped.teleop_command"] == 1)
    arb.close()
    status.close()


def test_human_actions_become_intervention_transitions_in_both_buffers(link, lift_demos, tmp_path):
    keys = Keys("human")
    env = make_env("lift")
    server = RobotServer(link(), keys, env)
    stop = threading.Event()
    rth = threading.Thread(target=server.run, args=(stop,), daemon=True)
    rth.start()
    sink = Inbox(link(), keys.transitions, TransitionBatch)
    cfg = JobConfig(steps=1000, eval={"episodes": 0, "final_episodes": 0},
                    actor={"wait_for_policy": False, "batch_size": 8, "final_sync_timeout_s": 0.1,
                           "teleop_hold_timeout_s": 0.5})  # fmt: skip
    actor = Actor(link(), keys, cfg)
    human = link()
    pub = human.declare_publisher(keys.teleop(0))
    holding = threading.Event()
    holding.set()

    def press_and_hold():  # a person holding "up" at 50 Hz, then letting go
        while holding.is_set():
            pub.put(encode(TeleopCommand(client="pat", action=UP, intervene=True)))
            time.sleep(0.02)

    time.sleep(0.3)
    th = threading.Thread(target=press_and_hold, daemon=True)
    th.start()
    row = actor.episode(0, seed=1, train=True)
    holding.clear()
    th.join()
    time.sleep(0.6)  # > the hold timeout: control is back with the policy
    row2 = actor.episode(1, seed=2, train=True)
    actor.flush()
    time.sleep(0.5)
    batches = sink.drain()
    inter = [
        (b.action[i], b.episode[i]) for b in batches for i in range(b.n) if b.is_intervention[i]
    ]
    assert row["interventions"] > 0 and row["takeovers"] == 1
    assert len(inter) == row["interventions"]
    # the human's action as executed: through the safety layer, which stops the climb at the
    # workspace ceiling (z <= 1.20 m) but leaves the other dimensions alone
    acts = np.asarray([a for a, _ in inter])
    np.testing.assert_array_equal(acts[:10], np.float32([UP] * 10))
    np.testing.assert_array_equal(
        acts[:, [0, 1, 3, 4, 5, 6]], np.float32([UP] * len(acts))[:, [0, 1, 3, 4, 5, 6]]
    )
    assert (acts[:, 2] <= 0.5).all() and (acts[:, 2] >= 0).all()
    assert actor.counters["safety.workspace_clips"] > 0
    assert row2["interventions"] == 0  # let go: the policy drives again
    from learners.learner import Learner

    job = JobConfig(datasets=[str(lift_demos)], steps=1000, learner={"hidden": (32, 32)})
    learner = Learner(link(), Keys("human-l"), job, tmp_path)
    n0 = len(learner.core.offline)
    for b in batches:
        learner.ingest(b)
    assert len(learner.core.online) == sum(b.n for b in batches)
    assert len(learner.core.offline) == n0 + len(inter)  # interventions also join the demos
    learner.close()
    actor.close()
    stop.set()
    rth.join(5)
    server.close()
    sink.close()
    env.close()
