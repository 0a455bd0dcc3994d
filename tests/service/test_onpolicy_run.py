"""A PPO job over the link (`hilserve run`'s processes: real robot, actor, learner, recorder
over real zenoh): one rollout per policy version, stale steps dropped and counted."""

from __future__ import annotations

import contextlib
import json
import os
import signal
from collections import Counter

import pytest
from mcap.reader import make_reader

from learners.checkpoint import load_actor
from learners.config import JobConfig
from learners.metrics import read_metrics
from learners.onpolicy.heads import TanhGaussianHead
from robot_io.messages import DecodeError, TransitionBatch, decode
from service.runner import JobRunner
from tests.service.test_run import policy_versions, start
from tests.waiting import wait_for

N_STEPS = 48


def logged_batches(path) -> list[TransitionBatch]:
    """The actor's transition batches in the log, once each, in its numbering."""
    out: dict[int, TransitionBatch] = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            if channel.topic.endswith("/transitions/0"):
                with contextlib.suppress(DecodeError):
                    b = decode(TransitionBatch, message.data)
                    out.setdefault(b.first, b)
    return [out[k] for k in sorted(out)]


def replay_learner(versions: list[int], n_steps: int) -> tuple[int, int, int]:
    """(trained, stale, untrained) as the learner must count them, from the versions of the
    steps in the order it received them: the steps of its current version fill a rollout of
    ``n_steps``, after which the version moves on; older ones are stale; what the last
    rollout holds at the end of the budget is trained on too if it has 2 steps or more (one
    step has no advantage to normalise), else it is left untrained."""
    version, held, trained, stale = 1, 0, 0, 0
    for v in versions:
        if v != version:
            stale += 1
            continue
        held += 1
        if held == n_steps:
            trained, held, version = trained + held, 0, version + 1
    return (trained + held, stale, 0) if held >= 2 else (trained, stale, held)


@pytest.mark.parametrize("wait", ["episode", "step"])
def test_a_ppo_job_trains_one_rollout_per_version_and_drops_stale_steps(tmp_path, wait):
    steps = 300
    # "episode": the actor finishes its episode after each rollout, so the steps between
    # the rollout's end and the next version's arrival reach the learner stale; "step": it
    # waits at once, and none are
    spec = JobConfig(
        task="lift", steps=steps, flush_every_s=0.5, checkpoint_every=1_000_000,
        eval={"every": 0, "episodes": 1, "final_episodes": 2}, actor={"batch_size": 16},
        learner={"algo": "ppo", "n_steps": N_STEPS, "epochs": 2, "minibatches": 4,
                 "hidden": [32, 32], "rollout_wait": wait},
    )  # fmt: skip
    result = JobRunner("ppo", spec, tmp_path / "run", progress=False).run()
    assert result.ok, result.reason
    summary = result.summary
    hb = {k: Counter(v["counters"]) for k, v in summary["heartbeats"].items()}
    learner, actor = hb["learner/0"], hb["actor/0"]

    # the log: every step with the version that chose it and the policy's own draw
    (log,) = summary["mcap"]
    batches = logged_batches(log)
    versions = [v for b in batches for v in b.policy_version]
    assert len(versions) == steps == actor["transitions_sent"] == learner["transitions"]
    assert all(b.policy_sample is not None and len(b.policy_sample) == b.n for b in batches)
    assert versions == sorted(versions) and len(set(versions)) > 2

    # the learner trained on its current version's steps only, and counted the rest stale
    trained, stale, untrained = replay_learner(versions, N_STEPS)
    assert (learner["trained"], learner["stale"]) == (trained, stale)
    assert trained + stale + untrained == steps and untrained <= 1
    if wait == "episode":
        assert stale > 0
    else:  # every version but the last chose exactly one rollout
        assert stale == 0
        assert set(Counter(versions[: -(steps % N_STEPS)]).values()) == {N_STEPS}
    assert learner["updates"] >= steps // N_STEPS - 1 and learner["published"] > 2
    assert learner["version"] == learner["published"] >= learner["updates"] + 1
    assert summary["lost_transitions"] == 0

    # a metrics row per update, with the on-policy statistics
    rows = read_metrics(tmp_path / "run" / "metrics.jsonl")
    train = [r for r in rows if r["kind"] == "train" and r["role"] == "learner"]
    assert len(train) == learner["updates"]
    assert all(r["rollout"] == N_STEPS for r in train[:-1])
    for k in ("entropy", "approx_kl", "clip_fraction", "value_loss", "explained_variance",
              "stale", "trained"):  # fmt: skip
        assert k in train[-1], k
    assert train[-1]["trained"] == trained and train[-1]["stale"] <= stale

    # the job's result, as a SAC job's: a final evaluation of the last version, the policy
    final = summary["final_eval"]
    assert final is not None and final["final"] and final["episodes"] == 2
    assert final["policy_version"] == learner["version"]
    policy, meta = load_actor(tmp_path / "run" / "policy")
    assert isinstance(policy, TanhGaussianHead) and meta["algo"] == "ppo"
    best = json.loads((tmp_path / "run" / "policy_best" / "policy.json").read_text())
    assert best["actor"]["kind"] == "tanh_gaussian_ppo" and learner["best_exports"] >= 1
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["ok"]


def test_a_killed_ppo_learner_resumes_and_every_step_is_accounted_for(tmp_path):
    steps = 480
    spec = JobConfig(
        task="lift", steps=steps, flush_every_s=0.5, checkpoint_every=150,
        eval={"every": 0, "episodes": 0, "final_episodes": 1}, actor={"batch_size": 16},
        learner={"algo": "ppo", "n_steps": N_STEPS, "epochs": 2, "minibatches": 4,
                 "hidden": [32, 32]},
    )  # fmt: skip
    runner = JobRunner("ppo-kill", spec, tmp_path / "run", progress=False, max_restarts=1)
    th, out = start(runner)

    def version() -> int:
        return (runner.last_heartbeats.get("learner/0") or {}).get("counters", {}).get("version", 0)

    # checkpoints after the updates at 192 and 384 steps (versions 5 and 9): killed at 6
    # to 8, the learner leaves steps of versions past its checkpoint on the log
    wait_for(lambda: version() >= 6, 300, "the learner's 6th version")
    os.kill(runner.procs["learner/0"].pid, signal.SIGKILL)
    th.join(600)
    result = out["result"]
    assert result.ok, result.reason
    assert runner.restarts == 1
    learner = Counter(result.summary["heartbeats"]["learner/0"]["counters"])
    assert learner["resumes"] == 1 and learner["checkpoints"] >= 1
    # every step counted once: in the checkpoint, from the log, or live
    assert learner["transitions"] == steps and learner["lost"] == learner["duplicates"] == 0
    assert steps - 1 <= learner["trained"] + learner["stale"] <= steps
    assert learner["stale"] > 0  # the steps of version 6 on: weights the new learner lacks
    # the restarted learner numbered its weights past every version the actor had held
    (log,) = result.summary["mcap"]
    published = policy_versions(log)
    assert published == sorted(set(published)), published
    final = result.summary["final_eval"]
    assert final is not None and final["policy_version"] == learner["version"] == published[-1]
