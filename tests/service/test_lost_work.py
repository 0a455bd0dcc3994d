"""No recorded work is lost: a job whose learner is killed (``kill -9``) three times at
random points, with a simulated human intervening, ends with exactly the log's transitions,
interventions included, in its replay buffers."""

from __future__ import annotations

import os
import random
import signal
import time

import numpy as np
import torch

from demos.export import read_log_transitions
from learners.checkpoint import latest_checkpoint, load_checkpoint
from service.runner import JobRunner
from tests.service.test_run import actor_sent, small_spec, start
from tests.waiting import wait_for


def buffer_rows(storage: torch.Tensor) -> np.ndarray:
    """A buffer's rows in a canonical order (the order of arrival differs across refills)."""
    a = storage.numpy()
    return a[np.lexsort(a.T[::-1])]


def log_rows(tr, width: int) -> np.ndarray:
    n = len(tr)
    rows = np.empty((n, width), np.float32)
    o, a = tr.obs.shape[1], tr.action.shape[1]
    rows[:, :o], rows[:, o : o + a] = tr.obs, tr.action
    rows[:, o + a], rows[:, o + a + 1 : 2 * o + a + 1] = tr.reward, tr.next_obs
    rows[:, 2 * o + a + 1], rows[:, 2 * o + a + 2] = tr.terminated, tr.is_intervention
    return rows[np.lexsort(rows.T[::-1])]


def restarted(runner) -> int:
    """Restarts done (the new process up), not just begun."""
    return sum(e["event"] == "restarted" for e in runner.events)


def test_a_killed_learner_loses_no_recorded_transition(lift_demos, tmp_path):
    steps = 900
    spec = small_spec(lift_demos, steps, interventions="scripted", checkpoint_every=150,
                      human={"patience": 8, "budget_decay": 1.0})  # fmt: skip
    runner = JobRunner("lost", spec, tmp_path / "run", progress=False, max_restarts=5)
    th, out = start(runner)
    rng = random.Random(7)
    for kills, threshold in enumerate(sorted(rng.sample(range(100, steps - 150), 3)), 1):
        wait_for(lambda t=threshold: actor_sent(runner) >= t, 400, f"{threshold} transitions")
        time.sleep(rng.uniform(0.0, 1.0))
        os.kill(runner.procs["learner/0"].pid, signal.SIGKILL)
        wait_for(lambda k=kills: restarted(runner) >= k, 120, "the learner's restart")
    th.join(900)
    result = out["result"]
    assert result.ok, result.reason
    assert runner.restarts == 3
    hb = result.summary["heartbeats"]["learner/0"]["counters"]
    assert hb["refilled"] > 0  # the last learner took transitions from the log

    core = load_checkpoint(latest_checkpoint(tmp_path / "run" / "checkpoints"), ("core",))["core"]
    log = read_log_transitions(result.summary["mcap"])
    assert len(log) == steps  # the actor's every transition is in the log ...
    online = core["online"]["storage"]
    assert len(online) == len(log) and core["transitions"] == steps  # ... and in the buffer
    width = online.shape[1]
    np.testing.assert_array_equal(buffer_rows(online), log_rows(log, width))
    human = int(log.is_intervention.sum())
    assert human > 0
    offline = core["offline"]["storage"]
    demos = len(offline) - human
    flagged = offline[demos:]
    assert bool(flagged[:, -1].all()) and core["counters"]["interventions"] == human
    assert hb["lost"] == 0
