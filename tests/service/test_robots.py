"""Several robots in one job, over real zenoh: robots started by the runner, one killed with
``kill -9`` and restarted, one joining late from "another machine" (its own processes, the
job's credentials), and the counters of all of them adding up in the learner and the log."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter

from learners.learner import per_actor
from robot_io.logs import LogFiles, job_record
from service.robots import RobotBook
from service.runner import JobRunner
from tests.service.test_run import small_spec, start
from tests.waiting import wait_for


def join(runner: JobRunner, i: int, logs) -> list[subprocess.Popen]:
    """Robot ``i`` and its actor, started as a user on another machine starts them: the
    job's spec and the credentials of users robot-<i> and actor-<i>, the router's address."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    common = ["--job", runner.job, "--connect", runner.endpoint]
    base = [sys.executable, "-m", "service.cli"]
    creds = runner.auth.dir
    robot = [*base, "robot", *common, "--task", runner.spec.task, "--index", str(i),
             "--credentials", str(creds / f"robot-{i}.json")]  # fmt: skip
    actor = [*base, "actor", *common, "--spec", str(runner.dir / "job.json"), "--index", str(i),
             "--credentials", str(creds / f"actor-{i}.json")]  # fmt: skip
    # the actor first and its robot past the actor's step timeout later: the first reset
    # waits for a robot that is still starting (robot_wait_s), as on a machine that starts both
    started = subprocess.Popen(actor, stdout=logs, stderr=subprocess.STDOUT, env=env)
    time.sleep(runner.spec.actor.step_timeout_s + 1)
    return [subprocess.Popen(robot, stdout=logs, stderr=subprocess.STDOUT, env=env), started]


def sent(runner: JobRunner, name: str) -> int:
    return (runner.last_heartbeats.get(name) or {}).get("counters", {}).get("transitions_sent", 0)


def test_three_robots_one_killed_and_restarted_one_joining_late(lift_demos, tmp_path):
    steps = 900
    spec = small_spec(lift_demos, steps, num_actors=3, local_robots=2, cpu_placement="none")
    spec = spec.model_copy(update={"eval": spec.eval.model_copy(update={"final_episodes": 3})})
    runner = JobRunner("robots3", spec, tmp_path / "run", progress=False, max_restarts=2)
    th, out = start(runner)
    wait_for(lambda: sent(runner, "actor/1") > 0, 240, "robot 1's first transitions")
    os.kill(runner.procs["actor/1"].pid, signal.SIGKILL)  # mid-job, no goodbye
    with open(tmp_path / "remote.log", "wb") as logs:
        remote = join(runner, 2, logs)
        try:
            th.join(600)
        finally:
            for p in remote:
                p.send_signal(signal.SIGTERM)
                p.wait(30)
    result = out["result"]
    assert result.ok, result.reason
    s = result.summary
    events = [(e["event"], e.get("process"), e.get("robot")) for e in s["events"]]
    assert ("restarted", "actor/1", None) in events
    assert ("robot joined", None, 2) in events
    assert {r for e, _, r in events if e == "robot done"} == {0, 1, 2}
    assert remote[1].returncode == 0  # the remote actor finished its share and said so

    # the learner's account: every robot fed it, none lost, the sums add up
    learner = Counter(s["heartbeats"]["learner/0"]["counters"])
    acct = per_actor(learner)
    assert set(acct) == {0, 1, 2}
    assert all(a["transitions"] > 0 and a["lost"] == 0 for a in acct.values()), acct
    assert sum(a["transitions"] for a in acct.values()) == learner["transitions"]
    assert learner["transitions"] >= steps and learner["lost"] == 0 == s["lost_transitions"]
    assert all(a["lag_min"] >= 0 and a["lag_max"] >= a["lag_mean"] for a in acct.values())
    # the restarted actor went on from its numbering: nothing twice in the buffers
    hb1 = s["heartbeats"]["actor/1"]["counters"]
    assert hb1.get("resumed_at", 0) > 0 and acct[1]["transitions"] == hb1["transitions_sent"]

    # the MCAP log holds each robot's transitions, as the learner counted them
    record = job_record(LogFiles(s["mcap"]))
    logged: Counter = Counter()
    for b in record.batches:
        logged[b.actor] += b.n
    assert {i: logged[i] for i in acct} == {i: a["transitions"] for i, a in acct.items()}

    # per robot in the result and robots.json; the final evaluation once, over every robot
    rows = {r["robot"]: r for r in json.loads((tmp_path / "run" / "robots.json").read_text())}
    assert [rows[i]["where"] for i in range(3)] == ["local", "local", "remote"]
    assert rows[1]["restarts"] == 1 and rows[0]["restarts"] == 0
    assert sum(r["steps"] for r in rows.values()) == s["env_steps"] >= steps
    final = s["final_eval"]
    assert final["final"] and final["episodes"] == 3 and final["robots"] == [0, 1, 2]
    assert sum(1 for e in s["evals"] if e.get("final")) == 1


def test_a_robot_whose_restarts_are_spent_leaves_and_the_job_goes_on():
    events = []
    book = RobotBook(3, 2, lambda what, **info: events.append((what, info.get("robot"))))
    for i in book.local():
        book.set(i, "running")
    book.set(1, "left", reason="actor/1 exited with code -9")
    assert book.in_state("running") == {0} and ("robot left", 1) in events
    # a remote robot joins when its actor's token shows, and leaves when it goes
    states = {"actor/2": ("alive", "running"), "robot/2": ("alive", "running")}
    book.watch_remote(lambda name: states.get(name, ("unknown", None)))
    assert book[2].state == "running" and ("robot joined", 2) in events
    states["actor/2"] = ("stopped", "done")
    book.watch_remote(lambda name: states.get(name, ("unknown", None)))
    assert book[2].state == "done"


def test_the_runner_starts_only_the_robots_the_job_keeps_here(tmp_path):
    from learners.config import JobConfig
    from service.roles import role_commands

    spec = JobConfig(num_actors=3, local_robots=1, interventions="scripted")
    cmds = role_commands("j", tmp_path / "job.json", spec, "tcp/127.0.0.1:7447", tmp_path)
    assert set(cmds) == {"recorder/0", "learner/0", "robot/0", "human/0", "actor/0"}
    cmds = role_commands("j", tmp_path / "job.json", JobConfig(num_actors=3), "tcp/x:1", tmp_path)
    assert {n for n in cmds if n.startswith("actor/")} == {"actor/0", "actor/1", "actor/2"}


def test_a_free_remote_robot_is_claimed_once_and_the_line_shows_a_robot():
    from service.robots import robot_line

    book = RobotBook(4, 1, lambda what, **info: None)
    assert [book.claim(), book.claim(), book.claim(), book.claim()] == [1, 2, 3, None]
    book.set(2, "running")
    book.set(2, "left", reason="actor dead")
    book[2].claimed_at -= 1_000  # the claim's hold is over: a robot that left is free again
    assert book.claim() == 2
    line = robot_line(book.rows({2: {"transitions": 40, "lag_mean": 1.5, "lag_max": 3}})[2])
    assert line.startswith("robot 2 (remote) left:") and "lag 1.5 (max 3)" in line
