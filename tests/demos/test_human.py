"""The simulated human: its decisions on a real robosuite episode, and a real job where it
supervises the robot over zenoh (intervention transitions reach both buffers, the MCAP log
holds its commands and the intervention flags)."""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from demos.export import export_logs
from demos.human import HumanConfig, SupervisorLogic
from robot_io.messages import (
    DecodeError,
    Observation,
    TeleopCommand,
    TransitionBatch,
    decode,
    encode,
)
from robot_io.tasks import EVAL_EPISODE_BASE, EVAL_SEED_BASE, make_env, train_seed_base
from robot_io.verify import verify_logs
from service.runner import JobRunner
from tests.service.test_run import small_spec


def rollout(env, logic, seed, episode, policy):
    """One episode where the logic's answer to observation t is executed at step t."""
    obs = env.reset(seed=seed)
    o = Observation(episode=episode, step=0, obs=obs.tolist(), seed=seed)
    took = []
    while True:
        a, intervene, _ = logic.observe(o)
        took.append(intervene)
        r = env.step(a if intervene else policy(o))
        o = Observation(
            episode=episode, step=o.step + 1, obs=r.obs.tolist(), seed=seed, success=r.success,
            dense_reward=r.dense_reward, terminated=r.terminated, truncated=r.truncated,
        )  # fmt: skip
        if r.terminated or r.truncated:
            logic.observe(o)
            return r.success, took


def test_takes_over_a_stuck_policy_for_a_bounded_time_and_its_budget_decays():
    env = make_env("lift")
    cfg = HumanConfig(patience=10, takeover_steps=10, budget=35, budget_decay=0.5)
    logic = SupervisorLogic(env.spec, cfg)
    hold = lambda o: np.zeros(7, np.float32)  # noqa: E731 - a policy that never moves
    try:
        # a training episode of job seed 1 (its seeds lie above the evaluation seeds)
        _, took = rollout(env, logic, seed=train_seed_base(1) + 5, episode=0, policy=hold)
        first = took.index(True)  # the step of the first takeover
        # patience: the policy gets 10 steps after its last progress (the first step's
        # reach reward, which settles over the first steps) before the human takes over
        assert 10 <= first <= 20, took
        runs = np.diff(np.r_[0, np.asarray(took, int), 0])
        lengths = np.flatnonzero(runs == -1) - np.flatnonzero(runs == 1)
        assert lengths.max() <= 10 and sum(took) == 35  # bounded takeovers, budget
        assert len(lengths) >= 2  # handed back, then taken over again
        # evaluation episodes are never touched, and do not count for the budget
        _, took = rollout(env, logic, seed=EVAL_SEED_BASE, episode=EVAL_EPISODE_BASE, policy=hold)
        assert not any(took)
        _, took = rollout(env, logic, seed=6, episode=1, policy=hold)
        assert logic.ep_stats["budget"] == 18 and sum(took) == 18  # 35 * 0.5
    finally:
        env.close()


def test_the_expert_finishes_what_a_random_policy_cannot():
    env = make_env("lift")
    logic = SupervisorLogic(env.spec, HumanConfig())
    rng = np.random.default_rng(0)
    rand = lambda o: rng.uniform(-1, 1, 7).astype(np.float32)  # noqa: E731
    try:
        wins = [rollout(env, logic, seed=s, episode=s, policy=rand)[0] for s in range(4)]
    finally:
        env.close()
    assert sum(wins) >= 3
    assert logic.counters["takeovers"] >= 4


def test_scripted_interventions_reach_both_buffers_and_the_log(lift_demos, tmp_path):
    steps = 300
    spec = small_spec(
        lift_demos, steps, interventions="scripted", human={"patience": 10, "budget_decay": 1.0}
    )
    runner = JobRunner("human", spec, tmp_path / "run", progress=False)
    result = runner.run()
    assert result.ok, result.reason
    summary = result.summary
    hb = {k: Counter(v["counters"]) for k, v in summary["heartbeats"].items()}
    learner, actor, human = hb["learner/0"], hb["actor/0"], hb["human/0"]
    assert human["takeovers"] >= 1
    n = actor["intervention_steps"]
    assert n > 0 and learner["interventions"] == n
    demos = json.loads((lift_demos / "meta" / "info.json").read_text())["total_frames"]
    assert learner["offline_size"] == demos + n  # interventions went to the demo buffer too
    assert learner["transitions"] == steps  # ... and (every transition) to the online one
    assert actor["teleop.answer_timeouts"] == 0  # lockstep: the human answered every step

    # the log: the human's commands, and the flags on the transitions the learner got
    intervene_cmds, flagged = 0, 0
    with open(summary["mcap"][0], "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            if channel.topic == "hil/human/teleop/0":
                intervene_cmds += decode(TeleopCommand, message.data).intervene
            elif channel.topic == "hil/human/transitions/0":
                with contextlib.suppress(DecodeError):
                    flagged += sum(decode(TransitionBatch, message.data).is_intervention)
    assert flagged == n
    assert intervene_cmds >= n
    rows = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    episodes = [r for r in rows if r["kind"] == "episode"]
    assert sum(r["interventions"] for r in episodes) == n
    assert any(r["kind"] == "human" for r in rows)

    # the log is a faithful record: re-simulating every episode reproduces it
    rep = verify_logs(summary["mcap"])
    assert len(rep.episodes) >= 3 and not any(e.problem for e in rep.episodes)
    assert rep.max_dev < 1e-5 and not any(e.flag_mismatches for e in rep.episodes)
    # the CLI checks episodes in 2 processes: the same episodes, in the same order
    out = subprocess.run([sys.executable, "-m", "service.cli", "logs", "verify", "--workers", "2",
                          *summary["mcap"]], capture_output=True, text=True, timeout=300)  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr
    assert f"{len(rep.episodes)} episodes, largest deviation" in out.stdout, out.stdout
    rows = [ln.split("│")[1:4] for ln in out.stdout.splitlines() if ln.count("│") > 5]
    listed = [tuple(int(c) for c in row) for row in rows]
    assert listed == [(e.robot, e.episode, e.seed) for e in rep.episodes]
    # ... and one observation changed by 0.1 in a copy of the log is caught, at its step
    tampered = tamper(summary["mcap"], tmp_path / "tampered", episode=1, step=5, by=0.1)
    bad = {(e.robot, e.episode): e for e in verify_logs(tampered, workers=2).episodes}
    assert bad[(0, 1)].max_obs_dev == pytest.approx(0.1, abs=1e-5) and bad[(0, 1)].worst_step == 5
    assert all(e.max_obs_dev < 1e-5 for k, e in bad.items() if k != (0, 1))
    out = subprocess.run([sys.executable, "-m", "service.cli", "logs", "verify", *tampered],
                         capture_output=True, text=True, timeout=300)  # fmt: skip
    assert out.returncode == 1 and "1 episodes deviate" in out.stdout, out.stdout + out.stderr
    # ... and the human's runs export as demonstrations
    ex = export_logs(summary["mcap"], tmp_path / "human-demos", only="interventions")
    assert ex.frames == n and ex.episodes >= 1


def tamper(files, to, episode: int, step: int, by: float) -> list[str]:
    """Copies of a job's MCAP files where robot 0's observation at ``step`` of ``episode``
    has its first element moved by ``by``: everything else (metadata included) as recorded."""
    from mcap.writer import Writer

    to.mkdir()
    out = []
    for src in files:
        dst = to / Path(src).name
        with open(src, "rb") as f, open(dst, "wb") as g:
            reader, w = make_reader(f), Writer(g)
            w.start()
            for m in reader.iter_metadata():
                w.add_metadata(m.name, m.metadata)
            schemas, channels = {}, {}
            for schema, ch, msg in reader.iter_messages():
                if ch.id not in channels:
                    if schema is not None and schema.id not in schemas:
                        schemas[schema.id] = w.register_schema(
                            schema.name, schema.encoding, schema.data
                        )
                    sid = schemas[schema.id] if schema is not None else 0
                    channels[ch.id] = w.register_channel(
                        ch.topic, ch.message_encoding, sid, dict(ch.metadata)
                    )
                data = msg.data
                if ch.topic.endswith("/robot/0/obs"):
                    o = decode(Observation, data)
                    if (o.episode, o.step) == (episode, step):
                        o.obs[0] += by
                        data = encode(o)
                w.add_message(channels[ch.id], msg.log_time, data, msg.publish_time, msg.sequence)
            w.finish()
        out.append(str(dst))
    return out


def _expert_until(env, task_expert, seed, phase):
    """Run the expert from a reset until it reaches ``phase``: the observation there."""
    obs = env.reset(seed=seed)
    task_expert.reset()
    for _ in range(env.spec.horizon):
        if task_expert.phase.name == phase:
            return obs
        obs = env.step(task_expert.act(obs)).obs
    raise AssertionError(f"the expert never reached {phase!r}")


@pytest.mark.parametrize("task, phase", [("stack", "carry"), ("pick_place_can", "carry")])
def test_a_takeover_continues_from_the_phase_the_scene_is_in(task, phase):
    """Mid-carry, the human keeps the object in the hand and finishes the task; started over
    from the first phase, it would open the gripper and drop it."""
    from demos.experts import CLOSE, OPEN, make_expert

    env = make_env(task)
    try:
        driver = make_expert(env)
        obs = _expert_until(env, driver, seed=3, phase=phase)
        human = make_expert(env)
        assert human.held(env.spec.split_obs(obs))
        assert human.resume(obs) == phase
        assert human.act(obs)[6] == CLOSE
        restarted = make_expert(env)
        restarted.reset()
        assert restarted.act(obs)[6] == OPEN  # what a restart from "approach" would do
        for _ in range(env.spec.horizon):
            r = env.step(human.act(obs))
            obs = r.obs
            if r.terminated or r.truncated:
                break
        assert r.success
    finally:
        env.close()


def test_a_dropped_object_is_an_imminent_failure_the_human_answers():
    """The policy carries the cube, then opens the gripper: the human takes over ("dropped")
    and grasps again."""
    from demos.experts import OPEN, make_expert

    env = make_env("lift")
    try:
        driver = make_expert(env)
        obs = _expert_until(env, driver, seed=4, phase="lift")
        logic = SupervisorLogic(env.spec, HumanConfig(patience=1000))
        o = Observation(episode=0, step=0, obs=obs.tolist())
        took = []
        for step in range(1, 40):
            _, intervene, _ = logic.observe(o)
            took.append(intervene)
            if intervene:
                break
            act = driver.act(obs)
            if step > 8:  # the policy lets go of the cube it has been holding
                act[6] = OPEN
            r = env.step(act)
            obs = r.obs
            o = Observation(episode=0, step=step, obs=obs.tolist(), dense_reward=r.dense_reward)
        assert took[-1] and logic.counters["takeovers.dropped"] == 1, took
        assert logic.ep_stats["phase"] == "approach"  # the cube is gone: grasp it again
    finally:
        env.close()
