"""Evaluation, written once: the summary, the schedule, the in-process episodes."""

import pytest

from learners.evaluation import (
    Episode,
    EvalSchedule,
    evaluate,
    steps_to_threshold,
    summarize,
)
from robot_io.tasks import make_env


def test_summary_of_episodes():
    res = summarize([Episode(1.0, 40, True), Episode(0.0, 100, False), Episode(1.0, 60, True)], 20)
    assert res.success_rate == pytest.approx(2 / 3) and res.episodes == 3
    assert res.mean_length == pytest.approx(200 / 3) and res.cycle_time_s == pytest.approx(2.5)
    assert summarize([Episode(0.0, 100, False)], 20).cycle_time_s is None


def test_schedule_is_due_at_or_past_each_multiple_once_and_never_at_the_end():
    s = EvalSchedule(every=100, episodes=5, steps=350)
    assert s.at_start
    hits = [t for t in range(0, 400, 7) if s.due(t)]  # checked every 7 steps, as at episode ends
    assert hits == [105, 203, 301]
    s = EvalSchedule(every=100, episodes=5, steps=1000)
    assert s.due(250) and not s.due(290) and s.due(300)  # a jump past two multiples: one eval
    assert not EvalSchedule(every=0, episodes=5, steps=100).due(50)
    assert not EvalSchedule(every=10, episodes=0, steps=100).at_start


def test_evaluate_is_deterministic(lift_env):
    from learners.networks import TanhGaussianActor

    actor = TanhGaussianActor(42, 7, (32,))
    a, b = evaluate(actor, lift_env, 2), evaluate(actor, lift_env, 2)
    assert a == b and a.episodes == 2


def test_steps_to_threshold():
    evals = [
        {"step": 0, "success_rate": 0.1},
        {"step": 10, "success_rate": 0.95},
        {"step": 20, "success_rate": 0.5},
    ]
    assert steps_to_threshold(evals, 0.9) == 10
    assert steps_to_threshold(evals, 0.99) is None


def test_scripted_policy_cycle_time_is_reported():
    env = make_env("lift")
    from demos.experts import make_expert

    class ExpertActor:
        def __init__(self):
            self.expert = make_expert(env)

        def act(self, obs):
            if env.t == 0:
                self.expert.reset()
            return self.expert.act(obs)

    res = evaluate(ExpertActor(), env, 2)
    assert res.success_rate == 1.0 and 0.5 < res.cycle_time_s < 5.0


def test_a_metrics_row_keeps_its_own_kind_step_and_time_whatever_its_values_say(tmp_path):
    from learners.metrics import MetricsLog, read_metrics

    log = MetricsLog(tmp_path / "m.jsonl")
    log.write("episode", 5, kind="eval", step=10**18, time=9e18, success=1.0)
    log.close()
    (row,) = read_metrics(tmp_path / "m.jsonl")
    assert (row["kind"], row["step"], row["success"]) == ("episode", 5, 1.0)
    assert row["time"] < 9e18
