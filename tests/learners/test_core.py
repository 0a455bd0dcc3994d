"""The learner core: the one place that routes transitions, schedules updates and keeps the
state a checkpoint must restore."""

import numpy as np
import torch

from learners.config import JobConfig
from learners.core import LearnerCore
from robot_io.transitions import Transitions


def _cfg(demos, learner=(), **kw):
    learner = {"hidden": (32, 32), "batch_size": 32, "pretrain_steps": 20, "learning_starts": 8,
               "actor_warmup_steps": 16, **dict(learner)}  # fmt: skip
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


def test_n_step_returns_fold_the_demos_and_each_actors_stream(tmp_path, lift_demos):
    plain = LearnerCore(_cfg(lift_demos), tmp_path / "plain")
    core = LearnerCore(_cfg(lift_demos, learner={"n_step": 3}), tmp_path / "n3")
    steps = core.offline.storage[: len(core.offline), core.offline.layout.steps]
    assert len(core.offline) == len(plain.offline)  # every demo row, folded
    assert set(steps.tolist()) == {1.0, 2.0, 3.0}
    assert (plain.offline.storage[: len(plain.offline), plain.offline.layout.steps] == 1).all()
    for actor in (0, 1):  # two actors, the same episode numbers: two streams
        core.add(_tr(5, human_every=2, seed=actor), source=actor)
    assert core.transitions == 10 and len(core.online) == 6  # 2 rows of each wait
    assert core.counters["interventions"] == 4  # rows 0 and 2 of each actor
    rows = core.online.storage[:6]
    first = _tr(5, seed=0)
    np.testing.assert_array_equal(rows[0, core.online.layout.next_obs].numpy(), first.next_obs[2])
