"""`hilserve run`'s processes end to end: real robot, actor, learner and recorder processes
over real zenoh on loopback, with the MCAP log read back by the mcap reader."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import threading
import time
from collections import Counter

import pytest
from mcap.reader import make_reader

from learners.config import JobConfig
from robot_io import cpus
from robot_io.link import Credentials, Keys, open_session
from robot_io.messages import ActionCommand, DecodeError, TransitionBatch, decode
from service.roles import role_commands
from service.runner import JobRunner
from tests.waiting import wait_for


def small_spec(demos, steps: int, **kw) -> JobConfig:
    kw.setdefault("checkpoint_every", 1_000_000)
    return JobConfig(
        task="lift", datasets=[str(demos)], steps=steps, publish_every=20, flush_every_s=0.5,
        eval={"every": 0, "episodes": 1, "final_episodes": 2},
        actor={"batch_size": 16},
        learner={"hidden": (64, 64), "batch_size": 64, "pretrain_steps": 50,
                 "learning_starts": 32, "actor_warmup_steps": 64},
        **kw,
    )  # fmt: skip


def start(runner: JobRunner):
    out = {}
    th = threading.Thread(target=lambda: out.setdefault("result", runner.run()), daemon=True)
    th.start()
    return th, out


def actor_sent(runner) -> int:
    hb = runner.last_heartbeats.get("actor/0") or {}
    return hb.get("counters", {}).get("transitions_sent", 0)


def test_short_run_logs_everything_and_shrugs_off_malformed_messages(lift_demos, tmp_path):
    steps = 240
    # on 2 cores, "isolate" puts the robot's loop on CPU 1 and the rest on CPU 0
    spec = small_spec(lift_demos, steps, cpu_placement="isolate")
    cpus_before = cpus.available()
    runner = JobRunner("e2e", spec, tmp_path / "run", progress=False)
    th, out = start(runner)
    wait_for(lambda: actor_sent(runner) > 0, 240, "the first transitions")
    # the job's router admits only the job's users: no credentials, wrong ones, refused
    keys = Keys("e2e")
    for creds in (None, Credentials("actor-0", "wrong")):
        with pytest.raises(Exception, match="Unable to connect"):
            open_session(runner.endpoint, creds=creds)
    # garbage on every key of the job while it runs, each from the user who may put there
    by_user = {"robot-0": [keys.obs(0)], "learner": [keys.policy], "teleop": [keys.teleop(0)],
               "actor-0": [keys.cmd(0), keys.transitions_of(0), keys.metrics("actor", 0),
                           keys.heartbeat("actor", 0)]}  # fmt: skip
    for user, keys_of in by_user.items():
        s = open_session(runner.endpoint, creds=runner.auth.credentials(user).client())
        for key in keys_of:
            s.put(key, b'{"v": 1, "garbage": true}')
            s.put(key, b"\xff\x00 not json")
        if user == "actor-0":
            replies = list(s.get(keys.reset(0), payload=b"garbage", timeout=10))
            assert replies and replies[0].ok is None
        s.close()
    th.join(600)
    result = out["result"]
    assert result.ok, result.reason
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    hb = {k: Counter(v["counters"]) for k, v in summary["heartbeats"].items()}

    # each robot's loop ran on a core of its own, and the runner gave its threads back
    (placed,) = [e for e in summary["events"] if e["event"] == "cpu_placement"]
    if cpus.plan(1) is not None:
        assert placed["control"] == [max(cpus_before)], placed
        assert hb["robot/0"]["control_cpu"] == placed["control"][0]
        assert max(cpus_before) not in placed["shared"]
    else:
        assert placed["reason"].startswith("not placed"), placed
    assert cpus.available() == cpus_before

    # the run went on, and every receiver dropped and counted what it could not decode
    assert hb["robot/0"]["dropped.action_command"] >= 2
    assert hb["robot/0"]["dropped.reset_request"] >= 1
    assert hb["actor/0"]["dropped.observation"] >= 2
    assert hb["actor/0"]["dropped.policy_weights"] >= 2
    assert hb["learner/0"]["dropped.transition_batch"] >= 2
    assert summary["runner_counters"]["dropped.metrics"] >= 2
    assert summary["runner_counters"]["dropped.heartbeat"] >= 2

    # nothing lost between actor and learner
    assert hb["actor/0"]["transitions_sent"] == steps
    assert hb["learner/0"]["transitions"] == steps
    assert summary["lost_transitions"] == 0
    assert hb["learner/0"]["updates"] == steps - 32 + 1

    # the MCAP log: channels with schemas, and the transitions the learner received
    files = summary["mcap"]
    assert len(files) == 1
    topics: Counter = Counter()
    schemas = {}
    logged = 0
    versions, commanded = {}, {}  # (episode, step) -> policy version
    with open(files[0], "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        for schema, channel, message in reader.iter_messages():
            rel = channel.topic.removeprefix("hil/e2e/")
            topics[rel] += 1
            schemas[rel] = (schema.name, schema.encoding) if schema else None
            if rel == "transitions/0":
                with contextlib.suppress(DecodeError):
                    batch = decode(TransitionBatch, message.data)
                    logged += batch.n
                    for key in zip(batch.episode, batch.step, batch.policy_version, strict=True):
                        versions[key[:2]] = key[2]
            elif rel == "robot/0/cmd":
                with contextlib.suppress(DecodeError):
                    cmd = decode(ActionCommand, message.data)
                    commanded[cmd.episode, cmd.step] = cmd.policy_version
    assert logged == steps
    # each transition names the weights that chose its action (not newer ones swapped in
    # while the robot stepped)
    assert len(versions) == steps
    assert all(commanded[k] == v for k, v in versions.items())
    assert len(set(versions.values())) > 1
    assert meta["hilserve"]["job"] == "e2e"
    assert JobConfig.model_validate_json(meta["hilserve"]["job_spec"]) == spec
    assert schemas["robot/0/obs"] == ("hilserve.Observation", "jsonschema")
    assert schemas["transitions/0"] == ("hilserve.TransitionBatch", "jsonschema")
    assert schemas["policy/version"] == ("hilserve.PolicyVersion", "jsonschema")
    for t in ("robot/0/cmd", "metrics/actor/0", "heartbeat/learner/0", "teleop/0", "policy"):
        assert t in topics, t
    # every training step, eval step and reset is an observation on the log (+ the garbage)
    assert topics["robot/0/obs"] == hb["robot/0"]["obs_sent"] + 2
    assert topics["robot/0/cmd"] >= steps
    # weights: every version is logged, the bytes only sometimes
    assert topics["policy/version"] >= hb["learner/0"]["published"] - 1
    assert topics["policy"] < topics["policy/version"] + 2

    run = tmp_path / "run"
    assert (run / "checkpoints" / "latest").exists()
    assert (run / "policy" / "actor.safetensors").exists()
    assert (run / "learning_curve.png").stat().st_size > 0
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    evals = [r for r in rows if r["kind"] == "eval"]
    assert evals and evals[-1]["episodes"] == 2
    assert any(r["kind"] == "episode" for r in rows)
    # the learner exported the weights of the best version the actor evaluated
    best = json.loads((run / "policy_best" / "policy.json").read_text())["selected_by"]
    assert (best["step"], best["success_rate"]) in {(e["step"], e["success_rate"]) for e in evals}
    assert hb["learner/0"]["best_exports"] >= 1


@pytest.mark.parametrize("victim", ["actor/0"])
def test_a_killed_process_is_reported_within_seconds(lift_demos, tmp_path, victim):
    runner = JobRunner("kill", small_spec(lift_demos, 50_000), tmp_path / "run", progress=False)
    th, out = start(runner)
    wait_for(lambda: actor_sent(runner) > 0, 240, "the first transitions")
    os.kill(runner.procs[victim].pid, signal.SIGKILL)
    killed = time.time()
    th.join(120)
    result = out["result"]
    assert not result.ok and victim in result.reason
    first = next(e for e in result.summary["events"] if e.get("process") == victim and
                 e["event"] != "spawned")  # fmt: skip
    assert first["time"] - killed < 3.0


def policy_versions(path) -> list[int]:
    with open(path, "rb") as f:
        return [
            json.loads(m.data)["version"]
            for _, ch, m in make_reader(f).iter_messages()
            if ch.topic.endswith("/policy/version")
        ]


def test_a_resumed_job_continues_its_numbering_and_weights_version(lift_demos, tmp_path):
    run = tmp_path / "run"
    first = JobRunner("again", small_spec(lift_demos, 96), run, progress=False).run()
    assert first.ok, first.reason
    (log0,) = first.summary["mcap"]
    v_end = policy_versions(log0)[-1]

    spec = JobConfig.load(run / "job.json")  # the same job, with a larger budget
    assert spec == small_spec(lift_demos, 96) and (run / "job_id").read_text() == "again"
    second = JobRunner("again", spec.model_copy(update={"steps": 192}), run, progress=False).run()
    assert second.ok, second.reason
    hb = {k: Counter(v["counters"]) for k, v in second.summary["heartbeats"].items()}
    assert hb["learner/0"]["resumes"] == 1
    assert hb["actor/0"]["resumed_at"] == 96  # the actor continued the learner's numbering
    assert hb["learner/0"]["transitions"] == 192
    assert hb["learner/0"]["duplicates"] == 0 and hb["learner/0"]["lost"] == 0
    assert hb["learner/0"]["updates"] == 192 - 32 + 1
    logs = second.summary["mcap"]
    assert len(logs) == 2 and log0 in logs  # the first log was not overwritten
    (log1,) = [p for p in logs if p != log0]
    assert policy_versions(log1)[0] == v_end  # the resumed learner re-sent the same version


def _cmds(spec, connect="tcp/127.0.0.1:7447", place=None, tmp="/tmp/x"):
    from pathlib import Path

    return role_commands("p", Path(tmp) / "job.json", spec, connect, Path(tmp), place)


def test_peer_link_puts_robot_and_actor_on_peer_sessions_for_a_local_router():
    spec = JobConfig(link="peer")
    local = _cmds(spec)
    assert {n for n, argv in local.items() if "--peer" in argv} == {
        "robot/0",
        "actor/0",
        "recorder/0",
    }
    remote = _cmds(spec, "tcp/10.0.0.5:7447")
    assert not any("--peer" in argv for argv in remote.values())  # peers advertise loopback
    assert not any("--peer" in argv for argv in _cmds(JobConfig(link="client")).values())


def test_robot_processes_get_the_jobs_cpu_latency_request():
    spec = JobConfig()
    assert spec.cpu_latency_us == 0  # the default: idle CPUs poll while the job runs
    argv = _cmds(spec)["robot/0"]
    assert argv[argv.index("--cpu-latency-us") + 1] == "0"
    argv = _cmds(JobConfig(cpu_latency_us=None))["robot/0"]
    assert argv[argv.index("--cpu-latency-us") + 1] == "-1"  # the robot CLI's "no request"


def test_placed_jobs_give_each_robot_a_core_and_every_other_process_the_rest():
    from robot_io.cpus import Placement
    from service.roles import placement

    spec = JobConfig().model_copy(update={"num_actors": 2})
    assert spec.cpu_placement == "auto"  # the default: isolate where robots + 2 cores
    cmds = _cmds(spec, place=Placement(control=(3, 2), shared=(0, 1)))
    for name, argv in cmds.items():
        assert argv[argv.index("--cpus") + 1] == "0,1", name
    assert cmds["robot/0"][cmds["robot/0"].index("--control-cpu") + 1] == "3"
    assert cmds["robot/1"][cmds["robot/1"].index("--control-cpu") + 1] == "2"
    assert not any("--control-cpu" in a for n, a in cmds.items() if not n.startswith("robot/"))
    assert not any("--cpus" in argv for argv in _cmds(spec).values())
    assert placement(spec, "tcp/10.0.0.5:7447") is None  # processes elsewhere: not ours to place
    got = placement(spec, "tcp/127.0.0.1:7447")
    assert got == cpus.plan(2, shared_min=2)  # auto: only with 2 cores left to share
    assert got is None or len(got.shared) >= 2
    assert (
        placement(spec.model_copy(update={"cpu_placement": "none"}), "tcp/127.0.0.1:7447") is None
    )


def test_a_bc_job_runs_offline_as_one_trainer(lift_demos, tmp_path):
    spec = JobConfig(learner={"algo": "bc", "hidden": (32, 32)}, datasets=[str(lift_demos)],
                     steps=200, eval={"every": 100, "episodes": 1, "final_episodes": 2})  # fmt: skip
    result = JobRunner("bc", spec, tmp_path, progress=False).run()
    assert result.ok, result.reason
    assert result.summary["final_eval"]["episodes"] == 2 and result.summary["algo"] == "bc"
    assert (tmp_path / "policy" / "actor.safetensors").exists()
    assert [e["event"] for e in result.summary["events"]] == ["spawned"]
