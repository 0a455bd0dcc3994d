"""The learner core: the one place that routes transitions, schedules updates and keeps the
state a checkpoint must restore."""

import numpy as np
import torch

from learners.config import JobConfig
from learners.core import LearnerCore
from robot_io.transitions import Transitions


def _cfg(demos, **kw):
    learner = {"hidden": (32, 32), "batch_size": 32, "pretrain_steps": 20, "learning_starts": 8,
               "actor_warmup_steps": 16}  # fmt: skip
    return JobConfig(task="lift", datasets=[str(demos)], steps=500, learner=learner, **kw)


def _tr(n, human_every=0, seed=0):
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((n, 42)).astype(np.float32)
    human = np.array([human_every and i % human_every == 0 for i in range(n)], np.float32)
    return Transitions(
        obs=obs, action=rng.uniform(-1, 1, (n, 7)).astype(np.float32),
        reward=np.zeros(n, np.float32), next_obs=obs + 0.01, done=np.zeros(n, np.float32),
        is_intervention=human, episode_index=np.zeros(n, np.int64),
    )  # fmt: skip


def test_every_transition_goes_online_and_a_humans_also_offline(tmp_path, lift_demos):
    core = LearnerCore(_cfg(lift_demos), tmp_path)
    n_demo = len(core.offline)
    core.add(_tr(12, human_every=3))
    assert core.transitions == len(core.online) == 12
    assert len(core.offline) == n_demo + 4 and core.counters["interventions"] == 4
    assert core.offline.storage[n_demo : n_demo + 4, core.offline.layout.is_intervention].all()


def test_updates_follow_the_data_and_the_actor_waits_for_its_warmup(tmp_path, lift_demos):
    core = LearnerCore(_cfg(lift_demos), tmp_path)
    core.pretrain()
    core.add(_tr(10))
    assert core.due() == 10 - 8 + 1
    before = [p.detach().clone() for p in core.actor.parameters()]
    while core.due():
        core.update()
    assert all(torch.equal(a, b) for a, b in zip(before, core.actor.parameters(), strict=True))
    core.add(_tr(10, seed=1))  # 20 transitions: past the 16-step warm-up
    while core.due():
        core.update()
    assert core.updates == 13
    assert any(not torch.equal(a, b) for a, b in zip(before, core.actor.parameters(), strict=True))


def test_a_resumed_core_holds_what_the_checkpoint_held(tmp_path, lift_demos):
    core = LearnerCore(_cfg(lift_demos), tmp_path)
    core.pretrain()
    core.add(_tr(30, human_every=5))
    while core.due():
        core.update()
    core.record_eval({"step": 30, "success_rate": 0.5, "mean_length": 40.0, "episodes": 2},
                     actor=core.actor)  # fmt: skip
    core.checkpoint({"version": 7})
    again = LearnerCore(_cfg(lift_demos), tmp_path)
    assert again.resumed_from is not None and again.extra_state == {"version": 7}
    assert (again.transitions, again.updates, again.pretrained) == (30, 23, True)
    assert len(again.online) == 30 and len(again.offline) == len(core.offline)
    assert again.evals == core.evals and again.best.best["success_rate"] == 0.5
    assert again.counters["interventions"] == core.counters["interventions"] == 6
    for a, b in zip(core.actor.parameters(), again.actor.parameters(), strict=True):
        assert torch.equal(a, b)
    torch.testing.assert_close(again.online.storage[:30], core.online.storage[:30])
