"""The real ``hilserve`` entry point, run as a subprocess like a user would."""

import json
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

HILSERVE = str(Path(sys.executable).parent / "hilserve")


def _run(*args, check=True):
    p = subprocess.run([HILSERVE, *args], capture_output=True, text=True, timeout=300)
    if check and p.returncode != 0:
        raise AssertionError(
            f"hilserve {' '.join(args)} failed ({p.returncode}):\n{p.stdout}\n{p.stderr}"
        )
    return p


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "demos"
    p = _run("demos", "record", "--task", "lift", "--episodes", "2", "--out", str(out))
    assert "wrote 2 episodes" in p.stdout
    return out


def test_record_then_train_end_to_end(recorded, tmp_path):
    run = tmp_path / "run"
    p = _run(
        "train", "--task", "lift", "--demos", str(recorded), "--steps", "200", "--out", str(run),
        "--eval-every", "0", "--final-eval-episodes", "1", "--config", _write_cfg(tmp_path),
    )  # fmt: skip
    assert "success" in p.stdout
    assert (run / "metrics.jsonl").exists() and (run / "learning_curve.png").exists()
    p = _run("eval", str(run / "policy"), "--episodes", "1")
    assert json.loads(p.stdout)["episodes"] == 1
    # the best evaluation's policy, re-checked on seeds the training evaluations did not use
    p = _run("eval", str(run / "policy_best"), "--episodes", "1", "--seed-base", "5000000")
    assert json.loads(p.stdout)["episodes"] == 1


def test_train_ppo_on_lift_in_one_process(tmp_path):
    run, cfg = tmp_path / "run", tmp_path / "ppo.json"
    cfg.write_text(json.dumps({"learner": {"n_steps": 100, "epochs": 2, "minibatches": 4}}))
    p = _run(
        "train", "--algo", "ppo", "--task", "lift", "--steps", "300", "--out", str(run),
        "--eval-every", "0", "--eval-episodes", "0", "--final-eval-episodes", "1",
        "--config", str(cfg),
    )  # fmt: skip
    assert "ppo" in p.stdout
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    train = [r for r in rows if r["kind"] == "train"]
    assert [r["rollout"] for r in train] == [100, 100, 100]
    for r in train:
        # a Gaussian over lift's 7 actions starting at std 1: entropy 7 x 1.419
        assert 9.0 < r["entropy"] < 10.9, r
        assert r["approx_kl"] > 0 and 0 <= r["clip_fraction"] <= 1, r
        assert r["value_loss"] >= 0 and "explained_variance" in r, r
    assert sum(r["kind"] == "episode" for r in rows) >= 3  # lift's horizon: 100 steps
    summary = json.loads((run / "summary.json").read_text())
    assert summary["algo"] == "ppo" and summary["final_eval"]["episodes"] == 1
    p = _run("eval", str(run / "policy"), "--episodes", "1")
    assert json.loads(p.stdout)["episodes"] == 1


def test_train_ppo_from_behaviour_cloning_of_demos(tmp_path, lift_demos):
    """``--bc-init-steps`` with ``--demos``: cloning rows before the first rollout, and the
    exported policy standardises observations by the demos' statistics and the rollouts'."""
    run = tmp_path / "run"
    _run(
        "train", "--algo", "ppo", "--task", "lift", "--steps", "100", "--out", str(run),
        "--demos", str(lift_demos), "--bc-init-steps", "1000", "--eval-every", "0",
        "--eval-episodes", "0", "--final-eval-episodes", "1",
    )  # fmt: skip
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    pre = [r for r in rows if r["kind"] == "pretrain"]
    assert [r["update"] for r in pre] == [500, 1000]
    assert pre[-1]["bc_loss"] < pre[0]["bc_loss"], pre
    assert [r["rollout"] for r in rows if r["kind"] == "train"] == [100]
    from safetensors.torch import load_file

    state = load_file(run / "policy" / "actor.safetensors")
    assert state["obs_norm.loc"].abs().sum() > 0 and (state["obs_norm.scale"] != 1).any()
    p = _run("train", "--algo", "ppo", "--task", "lift", "--steps", "100", "--out",
             str(tmp_path / "r2"), "--bc-init-steps", "10", check=False)  # fmt: skip
    said = " ".join((p.stdout + p.stderr).split())  # the console wraps long lines
    assert p.returncode != 0 and "learner.bc_init_steps and learner.demo_bc_coef need" in said


def _write_cfg(tmp_path, **over):
    """A --config file of a small, quick learner; ``over``: more (or other) top-level keys."""
    cfg = tmp_path / "cfg.json"
    cfg.write_text(
        json.dumps(
            {
                "learner": {
                    "hidden": [32, 32],
                    "batch_size": 32,
                    "pretrain_steps": 10,
                    "learning_starts": 50,
                    **over.pop("learner", {}),
                },
                **over,
            }
        )
    )
    return str(cfg)


def test_recording_over_an_existing_dataset_is_refused(recorded):
    p = _run(
        "demos", "record", "--task", "lift", "--episodes", "1", "--out", str(recorded), check=False
    )
    assert p.returncode == 2 and "exists" in p.stdout


def test_training_on_another_tasks_demos_names_the_feature(recorded, tmp_path):
    p = _run(
        "train",
        "--task",
        "stack",
        "--demos",
        str(recorded),
        "--steps",
        "10",
        "--out",
        str(tmp_path / "r"),
        check=False,
    )
    assert p.returncode == 2
    assert "observation.state" in p.stdout and "(42,)" in p.stdout


def test_unknown_task_is_refused():
    p = _run(
        "demos", "record", "--task", "nope", "--episodes", "1", "--out", "/tmp/never", check=False
    )
    assert p.returncode == 2 and "unknown task" in p.stdout


def test_tasks_lists_the_registry():
    out = _run("tasks").stdout
    for name in ("lift", "stack", "pick_place_can"):
        assert name in out
    assert shutil.which(HILSERVE)


def test_run_refuses_an_unknown_config_key_by_name(recorded, tmp_path):
    cfg = tmp_path / "bad.json"
    cfg.write_text(json.dumps({"actor": {"batchsize": 8}}))
    p = _run(
        "run", "--demos", str(recorded), "--steps", "10", "--out", str(tmp_path / "r"),
        "--config", str(cfg), check=False,
    )  # fmt: skip
    assert p.returncode == 2
    assert "actor.batchsize: unknown key" in " ".join(p.stdout.split())
    assert not (tmp_path / "r" / "job.json").exists()  # refused before anything started


@pytest.mark.parametrize(
    ("cfg", "named"),
    [({"learner": {"hiden": [64]}}, "learner.hiden"), ({"eval": {"evry": 5}}, "eval.evry")],
)
def test_train_refuses_an_unknown_config_key_by_name(tmp_path, cfg, named):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(cfg))
    p = _run(
        "train", "--steps", "10", "--out", str(tmp_path / "r"), "--config", str(path), check=False
    )
    assert p.returncode == 2
    assert f"{named}: unknown key" in " ".join(p.stdout.split())
    assert not (tmp_path / "r").exists()


def test_run_a_whole_job_over_the_link_with_config_overrides(recorded, tmp_path):
    """``hilserve run``: the four processes over zenoh, with --config reaching each config
    (learner, actor and its safety layer, job) and the run dir holding the job's outputs."""
    cfg = _write_cfg(
        tmp_path, learner={"learning_starts": 32, "actor_warmup_steps": 32}, publish_every=10,
        actor={"batch_size": 8, "safety": {"max_action": 0.5}},
    )  # fmt: skip
    run = tmp_path / "run"
    p = _run(
        "run", "--demos", str(recorded), "--steps", "120", "--out", str(run), "--seed", "3",
        "--eval-every", "0", "--eval-episodes", "0", "--final-eval-episodes", "1",
        "--config", cfg,
    )  # fmt: skip
    assert "ok" in p.stdout
    spec = json.loads((run / "job.json").read_text())
    assert spec["learner"]["hidden"] == [32, 32] and spec["seed"] == 3
    assert spec["actor"]["batch_size"] == 8 and spec["eval"]["episodes"] == 0
    assert spec["actor"]["safety"]["max_action"] == 0.5
    assert spec["publish_every"] == 10
    summary = json.loads((run / "summary.json").read_text())
    assert summary["lost_transitions"] == 0 and summary["final_eval"]["episodes"] == 1
    assert list((run / "logs").glob("*.mcap")) and (run / "checkpoints").exists()


def test_a_job_on_any_gymnasium_env_runs_over_the_link(tmp_path):
    """``"task": "gym:<id>"`` (a continuous env no task registers) as a whole job: robot,
    actor, learner and recorder over zenoh; every step in the learner and the log, and the
    final evaluation kept even though it runs faster than the learner's heartbeat tells the
    runner which weights it sent."""
    from mcap.reader import make_reader

    from learners.config import ConfigError, parse_config

    cfg = tmp_path / "pendulum.json"
    doc = {"task": "gym:Pendulum-v1", "steps": 400, "reward": "dense",
           "learner": {"pretrain_steps": 0, "hidden": [32, 32]},
           "eval": {"every": 0, "episodes": 0, "final_episodes": 2}}  # fmt: skip
    cfg.write_text(json.dumps(doc))
    run = tmp_path / "run"
    _run("run", "--config", str(cfg), "--out", str(run))
    summary = json.loads((run / "summary.json").read_text())
    assert summary["ok"] and summary["env_steps"] == 400 and summary["lost_transitions"] == 0
    assert summary["final_eval"]["episodes"] == 2, summary["runner_counters"]
    assert summary["final_eval"]["mean_length"] == 200  # Pendulum's horizon
    assert summary["heartbeats"]["learner/0"]["counters"]["transitions"] == 400
    with open(summary["mcap"][0], "rb") as f:
        topics = Counter(c.topic for _, c, _ in make_reader(f).iter_messages())
    assert any(t.endswith("/transitions/0") for t in topics), topics
    for bad, why in ((doc | {"task": "gym:CartPole-v1"}, "has discrete actions"),
                     (doc | {"task": "gym:NoSuchEnv-v0"}, "NoSuchEnv"),
                     (doc | {"interventions": "scripted"}, "supervises robosuite tasks")):  # fmt: skip
        cfg.write_text(json.dumps(bad))
        with pytest.raises(ConfigError, match=why):
            parse_config(cfg)


def test_sigterm_stops_a_run_started_with_sigint_ignored(tmp_path):
    """A job launched in the background of a script inherits SIGINT ignored, so Ctrl-C's
    signal cannot stop it; SIGTERM (kill, docker stop, a benchmark's time bound) does, the
    way Ctrl-C would: its processes stopped, its summary written, within seconds."""
    import signal
    import time

    cfg = tmp_path / "pendulum.json"
    cfg.write_text(json.dumps({
        "task": "gym:Pendulum-v1", "steps": 100_000, "reward": "dense", "pacing": "realtime",
        "learner": {"pretrain_steps": 0, "hidden": [32, 32]},
        "eval": {"every": 0, "episodes": 0, "final_episodes": 0},
    }))  # fmt: skip
    run = tmp_path / "run"
    p = subprocess.Popen(
        [HILSERVE, "run", "--config", str(cfg), "--out", str(run)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while not (run / "pids.json").exists() or '"learner' not in (run / "pids.json").read_text():
            assert p.poll() is None and time.monotonic() < deadline, "the job did not start"
            time.sleep(0.5)
        p.send_signal(signal.SIGINT)
        time.sleep(3)
        assert p.poll() is None  # ignored, as inherited
        p.send_signal(signal.SIGTERM)
        out, _ = p.communicate(timeout=60)
    finally:
        p.kill()
    assert p.returncode == 1, out  # stopped before its budget: not a success
    summary = json.loads((run / "summary.json").read_text())
    assert summary["reason"] == "cancelled" and summary["env_steps"] < 100_000
    assert not (run / "pids.json").exists()  # every process of the job stopped
