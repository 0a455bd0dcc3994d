"""The learner process loop over a real zenoh link: intake accounting, weights, resume."""

from __future__ import annotations

import threading
import time

import numpy as np
import torch
from zenoh import CongestionControl

from learners.checkpoint import load_actor
from learners.config import JobConfig
from learners.inference import load_policy
from learners.learner import Learner
from robot_io.link import Inbox, Keys
from robot_io.messages import Metrics, PolicyWeights, TransitionBatch, encode, floats
from tests.waiting import wait_for


def cfg(demos):
    return JobConfig(
        task="lift", datasets=[str(demos)], steps=2_000, publish_every=10,
        checkpoint_every=1_000_000,
        learner={"hidden": (32, 32), "batch_size": 32, "pretrain_steps": 30,
                 "learning_starts": 16, "actor_warmup_steps": 40},
    )  # fmt: skip


def batch(first: int, n: int, rng) -> TransitionBatch:
    obs = rng.standard_normal((n, 42)).astype(np.float32)
    return TransitionBatch(
        first=first, obs=obs.tolist(), action=rng.uniform(-1, 1, (n, 7)).astype(np.float32).tolist(),
        reward=[0.0] * n, next_obs=(obs + 0.01).tolist(), terminated=[False] * n,
        truncated=[False] * n, is_intervention=[i % 4 == 0 for i in range(n)],
        policy_version=[1] * n, episode=[0] * n, step=list(range(first, first + n)),
    )  # fmt: skip


def run_learner(learner):
    stop = threading.Event()
    th = threading.Thread(target=learner.run, args=(stop,), daemon=True)
    th.start()
    return stop, th


def test_intake_counts_gaps_and_duplicates_and_trains_at_the_utd_ratio(link, lift_demos, tmp_path):
    learner = Learner(link(), Keys("lp"), cfg(lift_demos), tmp_path)
    rng = np.random.default_rng(0)
    n_demo = len(learner.core.offline)
    learner.ingest(batch(0, 20, rng))
    learner.ingest(batch(20, 10, rng))
    learner.ingest(batch(35, 5, rng))  # 30..34 never arrived
    learner.ingest(batch(38, 4, rng))  # 38, 39 are repeats: only 40, 41 are new
    assert learner.counters["lost"] == 5
    assert learner.counters["duplicates"] == 2
    assert learner.transitions == len(learner.core.online) == 37
    # interventions (every 4th row of each batch) also go offline: 5 + 3 + 2 + 0 (the repeat
    # batch's only intervention row, its first, was a duplicate)
    assert len(learner.core.offline) == n_demo + 10
    assert learner.counters["interventions"] == 10
    # one update per transition after learning_starts, and no more
    learner.pretrain()
    assert learner.core.due() == 37 - 16 + 1
    learner.close()


def test_weights_reach_subscribers_and_resume_keeps_the_version(link, lift_demos, tmp_path):
    keys = Keys("resume")
    watcher = link()
    weights = Inbox(watcher, keys.policy, PolicyWeights)
    feeder = link()
    pub = feeder.declare_publisher(
        keys.transitions_of(0), congestion_control=CongestionControl.BLOCK
    )
    learner = Learner(link(), keys, cfg(lift_demos), tmp_path)
    stop, th = run_learner(learner)
    first = weights.get(timeout=60)
    assert first is not None and first.version == 1 and first.transitions_seen == 0
    wait_for(
        lambda: pub.matching_status.matching, what="the learner's subscription"
    )  # the learner's subscription reached the feeder
    rng = np.random.default_rng(1)
    for k in range(6):
        pub.put(encode(batch(10 * k, 10, rng)))
    wait_for(lambda: learner.transitions == 60, 60, "60 transitions")
    assert learner.counters["lost"] == 0
    wait_for(lambda: learner.updates == 60 - 16 + 1 and learner.core.due() == 0, 60, "45 updates")
    time.sleep(0.3)  # idle with unpublished updates -> it publishes
    stop.set()
    th.join(30)
    learner.finish()
    version = learner.version
    before = {k: v.clone() for k, v in learner.sac.actor.state_dict().items()}
    learner.close()
    msgs = weights.drain()
    assert msgs[-1].version == version and msgs[-1].transitions_seen == 60
    assert [m.version for m in msgs] == sorted(m.version for m in msgs)

    again = Learner(link(), keys, cfg(lift_demos), tmp_path)
    assert again.core.resumed_from is not None
    assert (again.version, again.updates, again.transitions) == (version, 45, 60)
    stop, th = run_learner(again)
    msg = weights.get(timeout=60)
    stop.set()
    th.join(30)
    again.close()
    assert msg.version == version  # the same weights under the same version
    actor = load_policy(msg)
    for k, v in actor.state_dict().items():
        assert np.array_equal(v.numpy(), before[k].numpy()), k
    pub.undeclare()
    weights.close()
    # the actor ships its transitions as lists of exact floats
    assert floats(np.float32([0.1]))[0] == float(np.float32(0.1))


def test_the_best_evaluated_version_is_exported_as_policy_best(link, lift_demos, tmp_path):
    """The actors' evaluations name the version they ran; the learner exports that version's
    weights (not its current ones) when it beats the best so far. Unknown versions are
    skipped."""
    keys = Keys("best")
    learner = Learner(link(), keys, cfg(lift_demos), tmp_path)
    sent = {}
    for _ in range(3):  # versions 1, 2, 3, each with different weights
        with torch.no_grad():
            for p in learner.sac.actor.parameters():
                p.add_(0.1)
        learner.publish()
        sent[learner.version] = {k: v.clone() for k, v in learner.sac.actor.state_dict().items()}
    actor_side = link()
    pub = actor_side.declare_publisher(keys.metrics("actor", 0))
    wait_for(lambda: pub.matching_status.matching, what="the learner's subscription")
    rows = [(2, 0.6, 40.0), (3, 0.4, 30.0), (99, 1.0, 20.0), (1, 0.6, 45.0)]
    for seq, (version, rate, length) in enumerate(rows, 1):
        values = {"success_rate": rate, "mean_return": rate, "mean_length": length, "episodes": 10}
        msg = Metrics(seq=seq, role="actor", row="eval", step=100 * seq,
                      values={**values, "policy_version": version})  # fmt: skip
        pub.put(encode(msg))
    wait_for(lambda: learner.evals.q.qsize() == len(rows), what="the evaluation rows")
    learner.take_evals()
    actor, meta = load_actor(tmp_path / "policy_best")
    assert meta["selected_by"]["policy_version"] == 2
    assert meta["selected_by"]["success_rate"] == 0.6 and meta["selected_by"]["step"] == 100
    for k, v in actor.state_dict().items():
        assert torch.equal(v, sent[2][k])
    assert learner.counters["best_exports"] == 1
    learner.close()


def test_an_actor_waits_between_episodes_while_the_learner_owes_too_many_updates():
    import threading
    from collections import Counter
    from types import SimpleNamespace

    from learners.actor import Actor
    from learners.config import ActorConfig

    backlogs = iter([5_000, 5_000, 3_000, 900])  # the learner works its debt down

    class Slot:
        def take(self, newer_than):
            return SimpleNamespace(backlog=next(backlogs, 0))

    beats = []
    me = SimpleNamespace(cfg=ActorConfig(max_update_lag=1_000), slot=Slot(), counters=Counter(),
                         presence=SimpleNamespace(beat=lambda state=None: beats.append(state)),
                         maybe_swap=lambda: None)  # fmt: skip
    me.wait_until = lambda *a, **k: Actor.wait_until(me, *a, **k)
    Actor.wait_learner(me, threading.Event())
    assert me.counters["learner_waits"] == 1 and beats[0] == "waiting_learner"
    assert beats[-1] == "running" and next(backlogs, None) is None  # it waited down to 900
    me.slot = SimpleNamespace(take=lambda newer_than: SimpleNamespace(backlog=10**6))
    me.cfg = ActorConfig(max_update_lag=None)  # never waits
    Actor.wait_learner(me, threading.Event())
    assert me.counters["learner_waits"] == 1
