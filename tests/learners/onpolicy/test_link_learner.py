"""The on-policy learner's intake over a real zenoh link: the steps of its current version
fill the rollout, the others are dropped and counted by why, and a full rollout updates and
publishes the next version at once, mid-batch."""

from __future__ import annotations

import numpy as np

from learners.config import JobConfig
from learners.onpolicy.link_learner import OnPolicyLearner
from robot_io.link import Keys
from robot_io.messages import TransitionBatch


def batch(first: int, versions: list[int], human=(), rng=None, sample=True) -> TransitionBatch:
    rng = rng or np.random.default_rng(first)
    n = len(versions)
    obs = rng.standard_normal((n, 42)).astype(np.float32)
    u = rng.standard_normal((n, 7)).astype(np.float32)
    return TransitionBatch(
        first=first, obs=obs.tolist(), action=np.tanh(u).tolist(), reward=[0.5] * n,
        next_obs=(obs + 0.01).tolist(), terminated=[False] * n, truncated=[False] * n,
        is_intervention=[i in human for i in range(n)], policy_version=versions,
        episode=[0] * n, step=list(range(first, first + n)),
        policy_sample=u.tolist() if sample else None,
    )  # fmt: skip


def test_only_the_current_versions_steps_are_trained_on_and_the_rest_counted(link, tmp_path):
    cfg = JobConfig(task="lift", steps=100, checkpoint_every=1_000_000,
                    learner={"algo": "ppo", "n_steps": 8, "epochs": 1, "minibatches": 2,
                             "hidden": [16]})  # fmt: skip
    learner = OnPolicyLearner(link(), Keys("olp"), cfg, tmp_path)
    learner.publish()
    assert learner.version == 1
    learner.ingest(batch(0, [1] * 6, human={2}))  # a human's step is not the policy's
    assert (len(learner.core.rollout), learner.counters["off_policy"]) == (5, 1)
    before = [p.detach().clone() for p in learner.core.actor.parameters()]
    # the rollout fills at this batch's 3rd step: an update and version 2 at once, so the
    # batch's last 3 steps (chosen by version 1) are stale
    learner.ingest(batch(6, [1] * 6))
    c = learner.counters
    assert (learner.version, c["updates"], c["trained"], c["stale"]) == (2, 1, 8, 3)
    assert len(learner.core.rollout) == 0 and c["published"] == 2
    after = learner.core.actor.parameters()
    assert any(not p.equal(q) for p, q in zip(after, before, strict=True))
    learner.ingest(batch(12, [3, 3]))  # a version it never published
    assert c["dropped.transition_batch.version"] == 2
    learner.ingest(batch(14, [2, 2], sample=False))  # no draws: the whole batch is refused
    assert c["dropped.transition_batch.policy_sample"] == 1 and learner.next_index[0] == 14
    learner.ingest(batch(14, [2, 2, 2]))
    assert len(learner.core.rollout) == 3 and c["transitions"] == 17 == learner.transitions
    assert c["lost"] == 0 and c["duplicates"] == 0
    learner.close()


def test_a_rollout_that_stops_growing_is_updated_on_as_it_stands(link, tmp_path):
    """Two robots, one of which sent its share and one that left: after the timeout the
    learner updates on the one share and publishes, so the robot that waits goes on."""
    import threading
    import time

    cfg = JobConfig(task="lift", steps=1000, num_actors=2, checkpoint_every=1_000_000,
                    learner={"algo": "ppo", "n_envs": 2, "n_steps": 8, "epochs": 1,
                             "minibatches": 2, "hidden": [16], "rollout_timeout_s": 0.5})  # fmt: skip
    from robot_io.messages import encode

    keys = Keys("olpt")
    learner, actor = OnPolicyLearner(link(), keys, cfg, tmp_path), link()
    stop = threading.Event()
    thread = threading.Thread(target=learner.run, args=(stop,))
    thread.start()
    try:
        deadline = time.monotonic() + 10
        while learner.version != 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        # actor 0's whole share, over the link; actor 1 sends nothing
        actor.put(keys.transitions_of(0), encode(batch(0, [1] * 8)))
        while learner.transitions < 8 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.2)
        assert (learner.version, learner.counters["short_updates"]) == (1, 0)  # not yet
        while learner.version != 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        c = learner.counters
        assert (learner.version, c["short_updates"], c["updates"], c["trained"]) == (2, 1, 1, 8)
    finally:
        stop.set()
        thread.join(10)
        learner.close()
