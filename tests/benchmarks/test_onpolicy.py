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
