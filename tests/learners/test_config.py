"""The one job configuration: every level refuses unknown keys by their path, options set
fields over a file, and the document survives a round trip."""

import json

import pytest

from learners.config import ConfigError, JobConfig, parse_config


def test_defaults_and_a_round_trip(tmp_path):
    cfg = JobConfig(steps=500, seed=4, eval={"every": 100}, learner={"utd_ratio": 2})
    assert cfg.learner.algo == "sac" and cfg.learner.utd_ratio == 2
    assert cfg.eval.every == 100 and cfg.eval.final_episodes == 50
    cfg.save(tmp_path / "job.json")
    assert JobConfig.load(tmp_path / "job.json") == cfg
    assert JobConfig(learner={"algo": "bc"}).learner.algo == "bc"


@pytest.mark.parametrize(
    "doc, named",
    [
        ({"learner": {"hiden": [8]}}, "learner.hiden: unknown key"),
        ({"learner": {"algo": "bc", "utd_ratio": 2}}, "learner.utd_ratio: unknown key"),
        ({"actor": {"batchsize": 8}}, "actor.batchsize: unknown key"),
        ({"actor": {"safety": {"max": 1}}}, "actor.safety.max: unknown key"),
        ({"human": {"budgett": 1}}, "human.budgett: unknown key"),
        ({"eval": {"evry": 1}}, "eval.evry: unknown key"),
        ({"learning_starts": 5}, "learning_starts: unknown key"),
        ({"pacing": "fast"}, "pacing:"),
        ({"task": "nope"}, "unknown task 'nope'"),
        ({"learner": {"algo": "ppo", "clip_rnage": 0.1}}, "learner.clip_rnage: unknown key"),
        ({"learner": {"algo": "ppo", "n_steps": 1}}, "learner.n_steps: Input should be greater"),
        ({"learner": {"algo": "ppo", "rollout_wait": "never"}}, "learner.rollout_wait:"),
        ({"learner": {"algo": "ppo"}, "num_actors": 2}, "num_actors: Value error, ppo's envs"),
        ({"learner": {"algo": "ppo", "n_envs": 2}}, "num_actors: Value error, ppo's envs"),
        ({"learner": {"algo": "ppo"}, "interventions": "scripted"}, "interventions: Value error"),
        ({"learner": {"algo": "ppo"}, "datasets": ["d"]}, "datasets: Value error, ppo uses demos"),
        (
            {"learner": {"algo": "ppo", "bc_init_steps": 10}},
            "datasets: Value error, learner.bc_init",
        ),
        (
            {"learner": {"algo": "ppo", "demo_bc_coef": 1.0}},
            "datasets: Value error, learner.bc_init_steps and learner.demo_bc_coef need demos",
        ),
        ({"learner": {"algo": "ppo"}, "warm_start": ["j"]}, "warm_start: Value error, ppo learns"),
        ({"learner": {"algo": "a2c"}, "pacing": "realtime"}, "pacing: Value error, a realtime"),
        ({"learner": {"algo": "reinforce"}}, "learner:"),
        ({"learner": {"algo": "a2c", "n_steps": 1}}, "learner.n_steps: Input should be greater"),
        ({"learner": {"algo": "a2c", "epochs": 2}}, "learner.epochs: unknown key"),
        ({"task": "CartPole-v1"}, "task 'CartPole-v1' has discrete actions"),
        ({"task": "panda_pick_cube", "interventions": "scripted"}, "interventions: Value error"),
        ({"eval": {"episodes": 100_000}}, "eval.episodes:"),
        ({"checkpoint_every": 1}, "checkpoint_every:"),
        ({"num_actors": 0}, "num_actors:"),
        (
            {"task": "gym:Pendulum-v1", "learner": {"gripper_critic": True}},
            "learner: Value error, gripper_critic: task 'gym:Pendulum-v1' has no gripper",
        ),
        (
            {"learner": {"grasp_penalty": -0.05}},
            "learner: Value error, grasp_penalty: it is the grasp critic's",
        ),
        (
            {
                "task": "panda_pick_cube",
                "learner": {"gripper_critic": True, "grasp_penalty": -0.05},
            },
            "learner: Value error, grasp_penalty: task 'panda_pick_cube' does not say",
        ),
        ({"learner": {"grasp_penalty": 0.05}}, "learner.grasp_penalty: Input should be less"),
        ({"num_actors": 9}, "num_actors: Input should be less than or equal to 8"),
        ({"num_actors": 2, "local_robots": 3}, "local_robots: Value error, 3 is more than"),
    ],
)
def test_a_bad_key_or_value_is_refused_by_its_path(tmp_path, doc, named):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ConfigError) as e:
        parse_config(path)
    assert named in str(e.value) and str(path) in str(e.value)


def test_a_ppo_job_validates_with_the_continuous_defaults_and_survives_a_round_trip(tmp_path):
    cfg = JobConfig(learner={"algo": "ppo", "n_steps": 256, "n_envs": 2}, num_actors=2)
    lc = cfg.learner
    assert (lc.algo, lc.n_steps, lc.n_envs, lc.rollout_wait) == ("ppo", 256, 2, "step")
    # CleanRL's ppo_continuous_action.py, not the CartPole defaults of PPOConfig
    assert (lc.epochs, lc.minibatches, lc.actor_lr, lc.ent_coef) == (10, 32, 3e-4, 0.0)
    cfg.save(tmp_path / "job.json")
    assert JobConfig.load(tmp_path / "job.json") == cfg
    cli = parse_config(None, task="lift", **{"learner.algo": "ppo", "learner.n_steps": 64})
    assert cli.learner.algo == "ppo" and cli.learner.n_steps == 64
    a2c = JobConfig(learner={"algo": "a2c"}).learner  # SB3's A2C
    assert (a2c.n_steps, a2c.optimizer, a2c.actor_lr, a2c.n_envs) == (5, "rmsprop", 7e-4, 1)


def test_options_set_fields_over_the_file(tmp_path):
    path = tmp_path / "cfg.json"
    path.write_text(json.dumps({"steps": 9, "eval": {"episodes": 3}, "learner": {"gamma": 0.9}}))
    cfg = parse_config(path, steps=100, **{"eval.every": 7, "learner.utd_ratio": 4})
    assert (cfg.steps, cfg.eval.every, cfg.eval.episodes) == (100, 7, 3)
    assert (cfg.learner.gamma, cfg.learner.utd_ratio) == (0.9, 4)
    assert parse_config(task="stack").task == "stack"


@pytest.mark.parametrize("text, why", [("[1, 2]", "JSON object"), ("{oops", "not JSON")])
def test_a_file_that_is_not_a_config_is_refused_with_the_reason(tmp_path, text, why):
    path = tmp_path / "cfg.json"
    path.write_text(text)
    with pytest.raises(ConfigError, match=why):
        parse_config(path)
    with pytest.raises(ConfigError, match="No such file"):
        parse_config(tmp_path / "missing.json")


def test_every_nested_object_of_the_schema_lists_its_properties():
    """The OpenAPI request schema of POST /v1/jobs is this model's: no free-form object."""
    schema = JobConfig.model_json_schema()
    objects = [schema, *schema["$defs"].values()]
    for obj in objects:
        assert obj.get("type") == "object" and obj.get("properties"), obj.get("title")
        assert obj.get("additionalProperties") is False, obj.get("title")
        for name, prop in obj["properties"].items():
            assert prop.get("type") != "object" or prop.get("properties"), name
            assert "description" in prop, (obj.get("title"), name)


def test_a_boolean_for_a_number_is_refused_naming_the_field():
    import pytest
    from pydantic import ValidationError

    from learners.config import JobConfig

    for doc, field in (({"actor": {"safety": {"pos_scale": True}}}, "pos_scale"),
                       ({"learner": {"hidden": [True, 3]}}, "hidden"), ({"steps": False}, "steps")):  # fmt: skip
        with pytest.raises(ValidationError, match=field):
            JobConfig.model_validate(doc)
    assert JobConfig.model_validate({"learner": {"hidden": [64, 64]}}).learner.hidden == (64, 64)


def test_a_job_runs_its_robots_here_unless_it_leaves_some_to_other_machines():
    assert JobConfig(num_actors=8).robots_here == 8
    assert JobConfig(num_actors=3, local_robots=1).robots_here == 1
    assert JobConfig(num_actors=3, local_robots=0).robots_here == 0
