import json

import numpy as np
import torch

from learners.checkpoint import load_actor
from learners.config import JobConfig
from learners.metrics import read_metrics
from learners.trainer import train


def test_sac_smoke_run_writes_metrics_checkpoints_plot_and_policy(tmp_path, lift_demos):
    cfg = JobConfig(
        task="lift",
        datasets=[str(lift_demos)],
        steps=300,
        eval={"every": 150, "episodes": 2, "final_episodes": 2},
        checkpoint_every=150,
        checkpoints_kept=5,
        learner={
            "hidden": (64, 64), "batch_size": 64, "utd_ratio": 2, "pretrain_steps": 50,
            "learning_starts": 100,
        },
    )  # fmt: skip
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
        "step_00000150",
        "step_00000300",
    ]
    assert JobConfig.load(tmp_path / "job.json") == cfg
    assert (
        json.loads((tmp_path / "summary.json").read_text())["final_eval"] == summary["final_eval"]
    )
    actor, meta = load_actor(tmp_path / "policy")
    assert meta["task"]["name"] == "lift" and actor.obs_dim == 42
    # standardised by the demos' stats (learner.obs_norm), carried in the export
    from learners.core import load_demos
    from learners.networks import obs_stats
    from robot_io.tasks import get_task

    loc, scale = obs_stats(load_demos([str(lift_demos)], get_task("lift"), "sparse").obs)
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
    cfg = JobConfig(
        task="lift",
        learner={"algo": "bc"},
        datasets=[str(lift_demos)],
        steps=400,
        eval={"every": 200, "episodes": 2, "final_episodes": 2},
    )
    summary = train(cfg, tmp_path, progress=False)
    evals = [r for r in read_metrics(tmp_path / "metrics.jsonl") if r["kind"] == "eval"]
    assert [e["step"] for e in evals] == [200, 400] and summary["final_eval"]["step"] == 400
    losses = [
        r["bc_loss"] for r in read_metrics(tmp_path / "metrics.jsonl") if r["kind"] == "train"
    ]
    assert losses[-1] < 0.5
    assert (tmp_path / "policy" / "actor.safetensors").exists()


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


def test_a_grasp_critic_job_trains_evaluates_and_exports_its_hybrid_policy(tmp_path, lift_demos):
    """``learner.gripper_critic`` (with its grasp penalty, read off lift's observation): the
    job acts, evaluates and exports the actor with the grasp critic; the exported policy's
    gripper commands are the three discrete ones."""
    from learners.networks import GRIPPER_COMMANDS, HybridActor

    cfg = JobConfig(
        task="lift", datasets=[str(lift_demos)], steps=260,
        eval={"every": 0, "episodes": 1, "final_episodes": 1},
        learner={"gripper_critic": True, "grasp_penalty": -0.05, "hidden": (32, 32),
                 "batch_size": 32, "pretrain_steps": 20, "learning_starts": 50},
    )  # fmt: skip
    train(cfg, tmp_path, progress=False)
    rows = read_metrics(tmp_path / "metrics.jsonl")
    grasp = [r["grasp_loss"] for r in rows if r["kind"] == "train"]
    assert grasp and all(np.isfinite(grasp))
    actor, meta = load_actor(tmp_path / "policy")
    assert isinstance(actor, HybridActor) and meta["actor"]["kind"] == "hybrid_gripper"
    a = actor.act(np.zeros(actor.obs_dim, np.float32))
    assert a.shape == (7,) and a[-1] in GRIPPER_COMMANDS


def test_the_training_policy_explores_at_the_configs_fixed_std(tmp_path, lift_demos):
    """``hilserve train`` collects with the actor's own sample, or with ``explore_std`` its
    numpy form at that std, on views of the module (the learner's updates show)."""
    from learners.core import LearnerCore
    from learners.inference import NumpyActor
    from learners.trainer import training_policy

    def core(learner: dict) -> LearnerCore:
        cfg = JobConfig.model_validate({"task": "lift", "datasets": [str(lift_demos)],
                                        "steps": 10, "learner": learner})  # fmt: skip
        return LearnerCore(cfg, tmp_path / str(len(learner)), resume=False)

    own = core({})
    assert training_policy(own, np.random.default_rng(0)) is own.actor
    fixed = core({"explore_std": 0.2})
    policy = training_policy(fixed, np.random.default_rng(0))
    assert isinstance(policy, NumpyActor) and policy.explore_std == 0.2
    o = np.zeros(fixed.spec.obs_dim, dtype=np.float32)
    with torch.no_grad():
        for p in fixed.algo.actor.parameters():  # in place, as an optimizer step
            p.add_(0.1)
    np.testing.assert_allclose(policy.act(o), fixed.actor.act(o, deterministic=True), atol=1e-4)
