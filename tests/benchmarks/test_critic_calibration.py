"""The critic-calibration diagnostic: its discounted returns by hand, and a tiny real run."""

import json

import numpy as np

from benchmarks import critic_calibration as cc
from demos.dataset import record_demos


def test_returns_restart_at_each_episode_and_discount_a_success():
    rewards = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0])
    episode = np.array([0, 0, 0, 1, 1, 2, 2])
    # the diagnostic's G: learners.onpolicy.core.demo_returns, nothing bootstrapped at the ends
    g = cc.demo_returns(rewards, np.zeros(len(rewards)), episode, 0.5)
    # episode 0 succeeds at its third step, episode 1 fails, episode 2 succeeds at its second
    np.testing.assert_allclose(g, [0.25, 0.5, 1.0, 0.0, 0.0, 0.5, 1.0])


def test_a_tiny_run_writes_one_row_per_checkpoint_and_a_png(tmp_path):
    demos = tmp_path / "demos"
    record_demos("lift", 2, demos, noise=0.1, seed=0, overwrite=True)
    out = tmp_path / "calib"
    cc.main(["--task", "lift", "--demos", str(demos), "--steps", "400", "--every", "200",
             "--episodes", "1", "--out", str(out), "--learner", '{"pretrain_steps": 20}'])  # fmt: skip
    rows = [json.loads(line) for line in (out / "calibration.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [0, 200, 400]
    assert "train" not in rows[0] and rows[1]["train"]["episodes"] >= 1
    demo = rows[-1]["demos"]
    # the demos all succeed: every return is positive and none exceeds 1
    assert demo["success_rate"] == 1.0 and 0 < demo["g"] <= 1
    assert demo["bias_failure"] is None and demo["bc_mse"] >= 0
    # the step-0 row compares the pre-trained actor with itself
    assert rows[0]["greedy"]["drift"] == 0.0 and rows[0]["demos"]["drift"] == 0.0
    # 400 env steps are inside the critic warm-up (1,500): the actor is still the pre-trained one
    assert all(r["greedy"]["drift_start"] == 0.0 and r["demos"]["drift"] == 0.0 for r in rows)
    assert (out / "calibration.png").stat().st_size > 10_000
    # each failed greedy episode is counted once, at a phase of lift's scripted expert
    for r in rows:
        g = r["greedy"]
        assert sum(g["failed_at"].values()) == round(1 - g["success_rate"])
        assert set(g["failed_at"]) <= {"approach", "descend", "grasp", "lift"}
