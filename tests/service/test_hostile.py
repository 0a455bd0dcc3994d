"""Every receiver survives schema-valid hostile messages: hypothesis-generated messages of
each key's own type (and a few thousand bytes of garbage) on every key of a live job, each
from the user who may put there, and the job still finishes, its counters saying what was
dropped."""

from __future__ import annotations

import json
import random
import time
import warnings
from collections import Counter

from hypothesis import strategies as st
from hypothesis.errors import NonInteractiveExampleWarning

from robot_io.link import Keys, open_session
from robot_io.messages import (
    ActionCommand,
    Heartbeat,
    Metrics,
    Observation,
    PolicyWeights,
    TeleopCommand,
    TransitionBatch,
    encode,
)
from service.runner import JobRunner
from tests.service.test_run import actor_sent, small_spec, start
from tests.waiting import wait_for

# The strategies are drawn outside @given (``example()``): the live job is the test.
VALUES = st.dictionaries(
    st.sampled_from(
        [
            "role",
            "kind",
            "step",
            "time",
            "success_rate",
            "policy_version",
            "episodes",
            "mean_length",
            "index",
            "x",
        ]
    ),
    st.one_of(
        st.integers(-(2**62), 2**62),
        st.floats(allow_nan=False),
        st.booleans(),
        st.text(max_size=8),
        st.none(),
    ),
    max_size=8,
)
FLOATS = st.lists(st.floats(-1e6, 1e6), max_size=50)


def strategies(keys: Keys) -> dict[str, list[tuple[str, st.SearchStrategy]]]:
    """By user: (key, strategy of that key's message type)."""
    ints = st.integers(-(2**40), 2**40)
    metrics = st.builds(Metrics, role=st.text(max_size=8), row=st.sampled_from(["eval", "episode",
                        "train", "x"]), step=ints, index=ints, values=VALUES)  # fmt: skip
    beats = st.builds(Heartbeat, role=st.text(max_size=8), pid=ints, state=st.text(max_size=8),
                      period_s=st.floats(0, 1e12), counters=st.dictionaries(st.text(max_size=8), ints))  # fmt: skip
    batch = st.integers(0, 3).flatmap(lambda n: st.builds(
        TransitionBatch, actor=st.integers(-2, 3), first=ints, obs=st.lists(FLOATS, min_size=n, max_size=n),
        action=st.lists(FLOATS, min_size=n, max_size=n), reward=st.lists(st.floats(allow_nan=False), min_size=n, max_size=n),
        next_obs=st.lists(FLOATS, min_size=n, max_size=n), terminated=st.lists(st.booleans(), min_size=n, max_size=n),
        truncated=st.lists(st.booleans(), min_size=n, max_size=n), is_intervention=st.lists(st.booleans(), min_size=n, max_size=n),
        policy_version=st.lists(ints, min_size=n, max_size=n), episode=st.lists(ints, min_size=n, max_size=n),
        step=st.lists(ints, min_size=n, max_size=n)))  # fmt: skip
    return {
        "robot-0": [(keys.obs(0), st.builds(Observation, episode=ints, step=ints, obs=FLOATS)),
                    (keys.heartbeat("robot", 0), beats)],
        "actor-0": [(keys.cmd(0), st.builds(ActionCommand, episode=ints, step=ints, action=FLOATS)),
                    (keys.transitions_of(0), batch), (keys.metrics("actor", 0), metrics),
                    (keys.heartbeat("actor", 0), beats)],
        "learner": [(keys.policy, st.builds(PolicyWeights, version=ints, config=st.dictionaries(
                        st.text(max_size=5), ints, max_size=3), data=st.binary(max_size=64))),
                    (keys.metrics("learner", 0), metrics)],
        "teleop": [(keys.teleop(0), st.builds(TeleopCommand, client=st.text(max_size=8),
                    action=FLOATS, intervene=st.booleans()))],
    }  # fmt: skip


def forged(keys: Keys) -> dict[str, list[tuple[str, object]]]:
    """The hand-made ones: rows that name other fields, absurd times and steps, a believable
    looking evaluation of a version nobody published, a batch numbered past the budget."""
    bad_eval = {"success_rate": 1.0, "mean_return": 1.0, "mean_length": 1.0, "episodes": 50,
                "policy_version": 10**9}  # fmt: skip
    return {
        "actor-0": [
            (keys.metrics("actor", 0), Metrics(role="learner", row="eval", step=5, values=bad_eval)),
            (keys.metrics("actor", 0), Metrics(role="actor", row="episode", step=5,
                                            values={"role": "x", "kind": "y", "time": 9e18})),
            (keys.metrics("actor", 0), Metrics(role="actor", row="episode", step=10**18, values={})),
            (keys.metrics("actor", 0), Metrics(role="actor", row="eval", step=5,
                                            values={**bad_eval, "success_rate": 7.0})),
            (keys.heartbeat("actor", 0), Heartbeat(role="actor", pid=1, state="running",
                                                   period_s=1e9)),
            # under another actor's name, on its own key: refused by the key it came on
            (keys.transitions_of(0), TransitionBatch(actor=1, first=0, obs=[[0.0] * 42],
                action=[[0.0] * 7], reward=[0.0], next_obs=[[0.0] * 42], terminated=[False],
                truncated=[False], is_intervention=[False], policy_version=[1], episode=[0],
                step=[1])),
            (keys.metrics("actor", 0), Metrics(role="actor", index=1, row="episode", step=5,
                                               values={})),
            (keys.transitions_of(0), TransitionBatch(first=10**9, obs=[[0.0] * 42], action=[[0.0] * 7],
                reward=[0.0], next_obs=[[0.0] * 42], terminated=[False], truncated=[False],
                is_intervention=[False], policy_version=[1], episode=[0], step=[1])),
        ],
    }  # fmt: skip


def test_a_live_job_survives_hostile_schema_valid_messages_on_every_key(lift_demos, tmp_path):
    runner = JobRunner("hostile", small_spec(lift_demos, 400), tmp_path / "run", progress=False)
    th, out = start(runner)
    wait_for(lambda: actor_sent(runner) > 0, 240, "the first transitions")
    keys = Keys("hostile")
    rng = random.Random(0)
    sent: Counter = Counter()
    plan = {u: [(k, s) for k, s in ks] for u, ks in strategies(keys).items()}
    for user, items in plan.items():
        s = open_session(runner.endpoint, creds=runner.auth.credentials(user).client())
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NonInteractiveExampleWarning)
            for key, strategy in items:
                for _ in range(25):
                    s.put(key, encode(strategy.example()))
                    sent[key] += 1
                s.put(key, bytes(rng.getrandbits(8) for _ in range(3000)))  # garbage
        for key, msg in forged(keys).get(user, []):
            s.put(key, encode(msg))
        time.sleep(0.2)
        s.close()
    th.join(600)
    result = out["result"]
    assert result.ok, result.reason
    hb = {k: Counter(v["counters"]) for k, v in result.summary["heartbeats"].items()}
    runner_c = Counter(result.summary["runner_counters"])
    # each receiver dropped what it could not believe, and said so
    assert runner_c["dropped.metrics.step"] >= 1 and runner_c["dropped.metrics.eval"] >= 1
    assert hb["learner/0"]["dropped.transition_batch.numbering"] >= 1
    assert hb["learner/0"]["dropped.transition_batch.key"] >= 1  # another actor's name
    assert runner_c["dropped.metrics.key"] >= 1
    assert hb["learner/0"]["dropped.eval"] >= 1
    assert (
        hb["actor/0"]["dropped.policy_weights.unfit"] + hb["actor/0"]["dropped.policy_weights"] >= 1
    )
    assert hb["robot/0"]["dropped.action_command"] >= 1
    # the job's own record holds none of it
    rows = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert all(r["role"] in ("actor", "learner", "human") for r in rows if "role" in r)
    assert all(r["time"] < time.time() + 60 for r in rows)
    assert all(r["step"] <= 100 * 400 for r in rows)
    evals = result.summary["evals"]
    assert evals and all(0 <= e["success_rate"] <= 1 for e in evals)
    assert all(e.get("policy_version") != 10**9 for e in evals)
    assert hb["learner/0"]["transitions"] == 400 and result.summary["lost_transitions"] == 0


def test_an_evaluation_faster_than_the_learners_heartbeat_is_held_then_judged():
    """An actor's evaluation of the weights the learner has just sent can arrive before the
    learner's next heartbeat says it sent them (a fast env: 2 episodes of Pendulum in 0.3 s):
    the runner's gate holds it until a heartbeat shows that version, and drops (and counts)
    at the job's end only a row whose version the learner never sent."""
    from collections import Counter

    from learners.config import JobConfig
    from robot_io.messages import Metrics
    from service.gate import MAX_HELD_EVALS, MetricsGate

    spec = JobConfig(task="lift", steps=100, eval={"every": 0, "episodes": 0, "final_episodes": 2})
    published, counters = [3], Counter()
    gate = MetricsGate(spec, lambda: published[0], counters)

    def row(version):
        values = {"success_rate": 1.0, "mean_return": 1.0, "mean_length": 10.0, "episodes": 2,
                  "policy_version": version, "final": True, "parts": 1}  # fmt: skip
        return Metrics(role="actor", index=0, row="eval", step=100, values=values)

    assert not gate.accept(row(4)) and not gate.accept(row(99)) and len(gate.held) == 2
    assert gate.accept(row(3)) and counters["dropped"] == 0  # a version it has sent
    published[0] = 4  # the learner's heartbeat caught up
    assert [m.values["policy_version"] for m in gate.release()] == [4]
    assert counters["dropped"] == 0 and len(gate.held) == 1
    assert gate.release(final=True) == [] and gate.held == []
    assert counters["dropped.metrics.eval"] == 1
    for _ in range(MAX_HELD_EVALS + 10):  # a flood of rows of versions never sent
        gate.accept(row(10**6))
    assert len(gate.held) == MAX_HELD_EVALS and counters["dropped.metrics.eval"] == 11
