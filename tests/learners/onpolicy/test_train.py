"""The configs, the trainer's records, every variant's short run, and PPO learning CartPole."""

from __future__ import annotations

import json

import pytest
from pydantic import ValidationError

from learners.metrics import read_metrics
from learners.onpolicy import ONPOLICY_ALGOS, ONPOLICY_CONFIGS, PPOConfig, QACConfig
from learners.onpolicy.configs import KondaACConfig, TDLambdaACConfig
from learners.onpolicy.envs import GYM_TASKS, gym_task, make_env
from learners.onpolicy.train import LEARNERS, train


def test_every_config_has_its_algo_tag_refuses_unknown_keys_and_documents_each_field():
    assert ONPOLICY_ALGOS == ("ppo", "a2c", "reinforce", "qac", "td_lambda_ac", "konda_ac")
    assert set(LEARNERS) == set(ONPOLICY_ALGOS)
    for cls in ONPOLICY_CONFIGS:
        cfg = cls()
        assert cls.model_validate(cfg.model_dump(mode="json")) == cfg
        with pytest.raises(ValidationError):
            cls(hiden=(3,))
        undocumented = [n for n, f in cls.model_fields.items() if not f.description]
        assert undocumented == [], cls.__name__


def test_the_gym_tasks_match_gymnasium():
    for env_id, task in GYM_TASKS.items():
        if env_id == "LunarLander-v3":
            pytest.importorskip("Box2D")
        env = make_env(env_id)
        assert env.observation_space.shape == (task.obs_dim,)
        assert env.action_space.n == task.action_dim
        assert env.spec.max_episode_steps == task.max_episode_steps
        env.close()
    with pytest.raises(KeyError, match="known"):
        gym_task("Pong-v5")


@pytest.mark.parametrize(
    "cfg",
    [c() for c in ONPOLICY_CONFIGS]
    + [QACConfig(form="step")]
    + [QACConfig(form="step", n_envs=4), TDLambdaACConfig(n_envs=4), KondaACConfig(n_envs=4)],
    ids=lambda c: f"{c.algo}-{getattr(c, 'form', '')}-{c.schedule().n_envs}envs",
)
def test_every_variant_trains_a_few_hundred_steps_and_logs_its_statistics(cfg, tmp_path):
    s = train(cfg, "CartPole-v1", 300, seed=1, out_dir=tmp_path, eval_every=0, final_episodes=2,
              log_every=100)  # fmt: skip
    assert s["env_steps"] >= 300 and s["updates"] >= 1
    rows = read_metrics(tmp_path / "metrics.jsonl")
    train_rows = [r for r in rows if r["kind"] == "train"]
    for k in ("entropy", "approx_kl", "clip_fraction", "value_loss", "explained_variance",
              "return_p10", "return_p50", "return_p90"):  # fmt: skip
        assert k in train_rows[-1], k
    (final,) = [r for r in rows if r["kind"] == "eval"]
    assert {"greedy_mean", "greedy_std", "sampled_mean", "sampled_std"} <= set(final)
    assert json.loads((tmp_path / "summary.json").read_text())["env_steps"] == s["env_steps"]


def test_the_per_episode_q_actor_critic_refuses_several_envs():
    with pytest.raises(ValidationError, match="form step"):
        QACConfig(n_envs=2)


def test_ppo_learns_cartpole_within_30k_env_steps():
    s = train(PPOConfig(), "CartPole-v1", 30_000, seed=0, eval_every=0, final_episodes=20)
    assert s["final"]["greedy_mean"] >= 150, s["final"]
