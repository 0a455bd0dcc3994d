import json

import numpy as np
import torch

from learners.checkpoint import load_actor
from learners.sac import SACConfig
from learners.trainer import TrainConfig, evaluate, read_metrics, steps_to_threshold, train
from robot_io.tasks import make_env


def test_sac_smoke_run_writes_metrics_checkpoints_plot_and_policy(tmp_path, lift_demos):
    cfg = TrainConfig(
        task="lift",
        demos=[str(lift_demos)],
        steps=300,
        eval_every=150,
        eval_episodes=2,
        final_eval_episodes=2,
        pretrain_steps=50,
        learning_starts=100,
        checkpoint_every=150,
        sac=SACConfig(hidden=(64, 64), batch_size=64, utd_ratio=2),
    )
    summary = train(cfg, tmp_path, progress=False)
    rows = read_metrics(tmp_path / "metrics.jsonl")
    evals = [r for r in rows if r["kind"] == "eval"]
    assert [e["step"] for e in evals] == [0, 150, 300]
    assert all(0.0 <= e["success_rate"] <= 1.0 and e["episodes"] == 2 for e in evals)
    train_rows = [r for r in rows if r["kind"] == "train"]
    assert train_rows and all(np.isfinite(r["critic_loss"]) for r in train_rows)
    assert any(r["kind"] == "episode" for r in rows)
    assert (tmp_path / "learning_curve.png").stat().st_size > 1000
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == [
        "latest",
        "step_0000150",
        "step_0000300",
    ]
    assert (
        json.loads((tmp_path / "summary.json").read_text())["final_eval"] == summary["final_eval"]
    )
    actor, meta = load_actor(tmp_path / "policy")
    assert meta["task"]["name"] == "lift" and actor.obs_dim == 42
    # standardised by the demos' stats (TrainConfig.obs_norm), carried in the export
    from learners.networks import obs_stats
    from learners.trainer import load_demos

    loc, scale = obs_stats(load_demos([str(lift_demos)], "lift", "sparse").obs)
    assert torch.equal(actor.obs_norm.loc, loc) and torch.equal(actor.obs_norm.scale, scale)
    # policy_best/: the actor of the best evaluation, with the score that chose it
    _, best = load_actor(tmp_path / "policy_best")
    top = max(evals, key=lambda e: (e["success_rate"], -e["mean_length"]))
    assert (
        best["selected_by"]["success_rate"]
        == top["success_rate"]
        == summary["best_eval"]["success_rate"]
    )
    assert best["selected_by"]["step"] == top["step"]


def test_bc_learns_the_demos(tmp_path, lift_demos):
    cfg = TrainConfig(
        task="lift",
        algo="bc",
        demos=[str(lift_demos)],
        steps=400,
        eval_every=0,
        final_eval_episodes=2,
    )
    cfg.bc.steps = 400
    train(cfg, tmp_path, progress=False)
    losses = [
        r["bc_loss"] for r in read_metrics(tmp_path / "metrics.jsonl") if r["kind"] == "train"
    ]
    assert losses[-1] < 0.5
    assert (tmp_path / "policy" / "actor.safetensors").exists()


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


def test_success_bonus_lands_on_the_successful_demo_steps_only(lift_demos):
    from learners.trainer import load_demos

    plain = load_demos([str(lift_demos)], "lift", "sparse")
    bonus = load_demos([str(lift_demos)], "lift", "sparse", success_bonus=5.0)
    done = plain.done.astype(bool)
    assert done.any() and (~done).any()
    np.testing.assert_allclose(bonus.reward[done], plain.reward[done] + 5.0)
    np.testing.assert_array_equal(bonus.reward[~done], plain.reward[~done])


def test_curves_align_link_evaluations_by_order_and_others_by_step(tmp_path):
    """Over the link each seed evaluates a few steps past each eval_every: the k-th
    evaluations are one point, at their median step. Runs with different evaluation
    counts keep exact steps, NaN where a run has none. The plot is a real PNG."""
    from learners.plots import align_evals, plot_curves

    a = [{"step": s, "success_rate": r} for s, r in ((0, 0.9), (5019, 0.8), (10078, 1.0))]
    b = [{"step": s, "success_rate": r} for s, r in ((0, 0.7), (5031, 0.6), (10028, 0.9))]
    steps, grid = align_evals([a, b])
    assert steps == [0.0, 5025.0, 10053.0]
    assert grid.tolist() == [[0.9, 0.8, 1.0], [0.7, 0.6, 0.9]]
    steps, grid = align_evals([a, b[:2]])
    assert steps == [0, 5019, 5031, 10078]
    assert np.isnan(grid[1, 1]) and grid[1, 2] == 0.6 and np.isnan(grid[1, 3])
    paths = []
    for i, run in enumerate((a, b)):
        p = tmp_path / f"m{i}.jsonl"
        p.write_text("".join(json.dumps({"kind": "eval", **e}) + "\n" for e in run))
        paths.append(p)
    out = plot_curves({"link": paths}, tmp_path / "c.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
