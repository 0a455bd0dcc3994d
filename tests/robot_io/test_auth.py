"""A job's router with the job's credentials and rules (zenoh's usrpwd + access_control): a
session without them cannot connect; with another role's, its puts on the robot's commands,
the teleop key, the transitions or the weights are dropped; each role's own traffic flows."""

from __future__ import annotations

import time
from collections import Counter

import pytest

from robot_io.auth import JobAuth, grants, users
from robot_io.link import Credentials, Keys, free_port, open_router, open_session
from tests.waiting import wait_for


@pytest.fixture()
def job_router(tmp_path):
    auth = JobAuth(tmp_path / "credentials", "secure", num_robots=1)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(endpoint, creds=auth.router())
    sessions = []

    def session(user: str, peer: bool = False):
        creds = auth.credentials(user)
        s = open_session(endpoint, peer=peer, creds=creds if peer else creds.client())
        sessions.append(s)
        return s

    yield endpoint, auth, session
    for s in sessions:
        s.close()
    router.close()


def test_no_credentials_or_wrong_ones_cannot_connect(job_router):
    endpoint, auth, _ = job_router
    for creds in (None, Credentials("robot-0", "wrong"), Credentials("intruder", "x")):
        with pytest.raises(Exception, match="Unable to connect"):
            open_session(endpoint, creds=creds)
    files = sorted(p.name for p in auth.dir.iterdir())
    assert "users.json" in files and "robot-0.json" in files
    assert all((auth.dir / f).stat().st_mode & 0o077 == 0 for f in files)  # 0600 each


@pytest.mark.parametrize("peer", [False, True])
def test_each_role_puts_only_on_its_own_keys(job_router, peer):
    _, _, session = job_router
    keys = Keys("secure")
    got: Counter = Counter()
    robot, actor, learner = session("robot-0", peer), session("actor-0", peer), session("learner")
    human, teleop = session("human-0"), session("teleop")

    def count(tag):
        return lambda s: got.update([tag])

    robot.declare_subscriber(keys.cmd(0), count("cmd"))
    actor.declare_subscriber(keys.teleop(0), count("teleop"))
    actor.declare_subscriber(keys.policy, count("policy"))
    learner.declare_subscriber(keys.transitions, count("transitions"))
    robot.declare_queryable(keys.reset(0), lambda q: (q.reply(q.key_expr, b"obs"), q.drop()))
    own = [(actor, keys.cmd(0)), (actor, keys.transitions_of(0)), (learner, keys.policy),
           (human, keys.teleop(0)), (teleop, keys.teleop(0))]  # fmt: skip
    pubs = [s.declare_publisher(k) for s, k in own]
    reset = actor.declare_querier(keys.reset(0), timeout=5)

    # each sender knows of its receiver before it sends (a loaded machine's peers take a
    # while to exchange their declarations; a fixed sleep was sometimes too short)
    def matching():  # matching_status is a snapshot: read it afresh
        return [x.matching_status.matching for x in (*pubs, reset)]

    wait_for(lambda: all(matching()), 20, lambda: f"every receiver (matching: {matching()})")
    # their own: each arrives
    for pub in pubs:
        pub.put(b"ok")
    assert [r.ok is not None for r in reset.get()] == [True]
    # another role's: dropped at the router
    for s in (human, learner, teleop):
        s.put(keys.cmd(0), b"forged")
    for s in (human, teleop, robot):
        s.put(keys.transitions, b"forged")
    for s in (human, teleop):
        s.put(keys.policy, b"forged")
    learner.put(keys.teleop(0), b"forged")
    time.sleep(1.0)
    assert got == {"cmd": 1, "transitions": 1, "policy": 1, "teleop": 2}, got


def test_a_robot_and_its_actor_as_peers_with_credentials_find_each_other_every_time(tmp_path):
    """Two peers that learn of each other through the router both used to dial: with
    credentials, about one pair in five then had no link and no relay, for good."""
    auth = JobAuth(tmp_path / "credentials", "secure", num_robots=1)
    keys = Keys("secure")
    for attempt in range(8):
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        router = open_router(endpoint, creds=auth.router())
        robot = open_session(endpoint, peer=True, creds=auth.credentials("robot-0"))
        actor = open_session(endpoint, peer=True, creds=auth.credentials("actor-0"))
        try:
            robot.declare_subscriber(keys.cmd(0), lambda s: None)
            pub = actor.declare_publisher(keys.cmd(0))
            wait_for(lambda p=pub: p.matching_status.matching, 10, f"pair {attempt} to match")
            assert len(list(actor.info.peers_zid())) == 1  # the direct link, not a relay
        finally:
            for s in (actor, robot, router):
                s.close()


def test_every_user_has_grants_and_the_rules_deny_by_default(job_router):
    _, auth, _ = job_router
    assert auth.acl["default_permission"] == "deny"
    keys = Keys("secure")
    for user in users(1):
        send, _ = grants(keys, user)
        assert send, user
    assert keys.cmd(0) in grants(keys, "actor-0")[0]["put"]
    assert keys.cmd(0) not in grants(keys, "human-0")[0].get("put", [])


@pytest.mark.parametrize("peer", [False, True])
def test_a_declared_publishers_stream_keeps_flowing_to_wildcard_subscribers(job_router, peer):
    """zenoh's publishers send only while they know of a subscriber: the rules must let the
    job's declarations (the recorder's ``hil/<job>/**``, the runner's heartbeat/**) reach
    every user, or a stream stops after its first message."""
    _, _, session = job_router
    keys = Keys("secure")
    got: Counter = Counter()
    recorder = session("recorder")
    recorder.declare_subscriber(keys.all, lambda s: got.update([str(s.key_expr)]))
    robot = session("robot-0", peer)
    pub = robot.declare_publisher(keys.heartbeat("robot", 0))
    obs = robot.declare_publisher(keys.obs(0))
    time.sleep(0.5)
    for _ in range(20):
        pub.put(b"beat")
        obs.put(b"obs")
        time.sleep(0.05)
    time.sleep(0.5)
    assert got[keys.heartbeat("robot", 0)] == 20 and got[keys.obs(0)] == 20, got
