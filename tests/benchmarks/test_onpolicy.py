"""The on-policy study's harness (:mod:`benchmarks.onpolicy`): a finished run is read back,
not rerun, unless its budget differs."""

from __future__ import annotations

import json

from benchmarks.onpolicy import _finished, _run


def _job(tmp_path, steps: int) -> dict:
    return {"env": "CartPole-v1", "name": "ppo", "seed": 0, "steps": steps,
            "eval_every": steps, "eval_episodes": 2, "final_episodes": 2,
            "dir": str(tmp_path / "CartPole-v1" / "ppo_s0")}  # fmt: skip


def test_a_finished_run_is_read_back_and_a_new_budget_runs_again(tmp_path):
    first = _run(_job(tmp_path, 512))
    stored = json.loads((tmp_path / "CartPole-v1" / "ppo_s0" / "result.json").read_text())
    assert stored["budget"] == 512 and stored["wall_s"] == first["wall_s"]
    assert first["final"]["greedy_mean"] > 0

    again = _run(_job(tmp_path, 512))
    assert again == stored  # read back: the same wall-clock, nothing trained
    assert _finished(_job(tmp_path, 512)) == stored and _finished(_job(tmp_path, 256)) is None

    other = _run(_job(tmp_path, 1024))
    assert other["budget"] == 1024 and other["wall_s"] != first["wall_s"]
    assert other["env_steps"] >= 1024


def test_the_per_step_variants_run_several_streams_beyond_cartpole_only():
    """The study's single stream where its rows were measured (CartPole), 8 envs where one
    would not fit the budget; the per-episode Q actor-critic keeps its one env everywhere."""
    from benchmarks.onpolicy import PER_STEP, method_config

    for name in PER_STEP:
        assert method_config(name, "CartPole-v1").schedule().n_envs == 1
        assert method_config(name, "Acrobot-v1").schedule().n_envs == 8
    assert method_config("qac per step", "LunarLander-v3").actor_lr == 1e-4  # its own override
    assert method_config("qac per episode", "Acrobot-v1").schedule().n_envs == 1


def test_a_run_kept_in_the_record_is_read_back_by_a_fresh_clone(tmp_path):
    """The record (in the repository) outlives the run directories: a job whose directory
    is gone is read back from it, not rerun."""
    job = _job(tmp_path / "a", 512) | {"record": str(tmp_path / "record")}
    first = _run(job)
    kept = tmp_path / "record" / "CartPole-v1" / "ppo_s0.json"
    assert json.loads(kept.read_text()) == first
    fresh = job | {"dir": str(tmp_path / "b" / "CartPole-v1" / "ppo_s0")}
    assert _run(fresh) == first and not (tmp_path / "b").exists()
