"""``service.runner.build_spec``: the one place a job's configs are put together (for
``hilserve run``, the REST supervisor and the benchmarks)."""

import pytest

from service.runner import JobSpec, build_spec

SHARED = dict(task="lift", steps=500, seed=4, eval_every=100, eval_episodes=3,
              final_eval_episodes=7)  # fmt: skip


def test_learner_and_actor_share_the_task_budget_seed_and_evaluations():
    spec = build_spec("j", demos=["d1"], **SHARED)
    for cfg in (spec.train, spec.actor):
        got = {k: getattr(cfg, k) for k in SHARED}
        assert got == SHARED
    assert spec.train.demos == ["d1"] and spec.actor.eval_at_start
    assert not build_spec("j", **{**SHARED, "eval_episodes": 0}).actor.eval_at_start


def test_overrides_reach_every_config_and_survive_a_round_trip():
    over = {
        "learning_starts": 77,
        "sac": {"hidden": [32, 16]},
        "actor": {"batch_size": 8, "safety": {"max_action": 0.4}, "eval_at_start": False},
        "human": {"budget": 3},
        "publish_every": 10,
        "pacing": "realtime",
    }
    spec = build_spec("j", overrides=over, interventions="scripted", pacing="lockstep", **SHARED)
    assert spec.train.learning_starts == 77 and spec.train.sac.hidden == (32, 16)
    assert spec.actor.batch_size == 8 and spec.actor.safety.max_action == 0.4
    assert not spec.actor.eval_at_start
    assert spec.human.budget == 3 and spec.publish_every == 10
    assert spec.pacing == "realtime" and spec.interventions == "scripted"  # overrides win
    assert JobSpec.from_dict(spec.to_dict()) == spec
    assert over["actor"]["safety"] == {"max_action": 0.4}  # the caller's dict is left alone


@pytest.mark.parametrize(
    "over, named",
    [
        ({"learning_start": 2}, "'learning_start'"),
        ({"sac": {"hiden": [8]}}, "'sac.hiden'"),
        ({"bc": {"stepz": 1}}, "'bc.stepz'"),
        ({"actor": {"batchsize": 8}}, "'actor.batchsize'"),
        ({"actor": {"safety": {"max": 1}}}, "'actor.safety.max'"),
        ({"human": {"budgett": 1}}, "'human.budgett'"),
    ],
)
def test_an_unknown_key_is_refused_by_its_path(over, named):
    with pytest.raises(ValueError, match=f"unknown key {named}"):
        build_spec("j", overrides=over, **SHARED)


@pytest.mark.parametrize(
    "over, field",
    [({"pacing": "fast"}, "pacing"), ({"interventions": "all"}, "interventions"),
     ({"num_actors": 0}, "num_actors"), ({"link": "udp"}, "link")],
)  # fmt: skip
def test_a_bad_job_field_is_refused_by_name(over, field):
    with pytest.raises(ValueError, match=field):
        build_spec("j", overrides=over, **SHARED)


@pytest.mark.parametrize(
    "over", [{"steps": 9}, {"actor": {"seed": 1}}, {"actor": {"task": "stack"}}]
)
def test_the_shared_settings_cannot_be_overridden_for_one_side(over):
    with pytest.raises(ValueError, match="cannot be overridden"):
        build_spec("j", overrides=over, **SHARED)
