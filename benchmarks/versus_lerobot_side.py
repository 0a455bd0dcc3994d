"""LeRobot's side of ``benchmarks.versus_lerobot``: its HIL-SERL learner and actor processes
(``python -m lerobot.rl.learner`` / ``lerobot.rl.actor``, gRPC, one config file for both, as
its docs run them), each under a hard timeout, their logs read back, their checkpoints
evaluated (``benchmarks.versus_lerobot_eval``, LeRobot's own env, processors and policy).

Nothing of LeRobot is patched. The configuration (``lerobot_config``): the env block of
LeRobot's "Train RL in Simulation" guide (gym_hil, 10 fps, the gripper penalty, the reset
pose), the task gym-hil registers without a viewer or teleop wrapper
(``PandaPickCube-v0``: no human here, interventions off on both sides), the guide's
recommended ``temperature_init`` 1e-2, LeRobot 0.6.1's code defaults for everything else
(``GaussianActorConfig``, ``SACAlgorithmConfig``), except ``batch_size`` (256: the
pipeline's default, 8, is the imitation-learning one) and the policy's inputs: state only
(``observation.state``, gym-hil's ``agent_pos``), since ``make_robot_env`` always makes
gym-hil with ``image_obs=True``, whose observation has no ``environment_state``, and the
image encoder (a pretrained ResNet from the hub) cannot be fetched here.

Variants: ``guide`` is that with the guide's ``reset`` block as well (``control_time_s``
15, ``fixed_reset_joint_positions``); with the draccus its requirement allows (0.11.6) the
learner dies at its start, in ``cfg.to_dict()`` (``TypeError: typing.Any cannot be used
with isinstance()``: ``ResetConfig.fixed_reset_joint_positions`` is typed ``Any | None``,
and draccus cannot encode that field whatever its value), so ``defaults`` leaves the block
out (for gym-hil ``make_robot_env`` does not read the pose, and gym-hil's own time limit,
100 steps, ends episodes before 15 s would). ``matched`` is ``defaults`` with the learner set to hilserve's SAC defaults where
LeRobot has the same knob.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from benchmarks.versus_procs import ProcMonitor

TASK = "PandaPickCube-v0"
RESET_JOINTS = [0.0, 0.195, 0.0, -2.43, 0.0, 2.62, 0.785]  # the guide's reset pose


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def demo_stats(demos: Path) -> dict:
    """Min/max of the state and the action over the demos (the MIN_MAX normalisation's
    ``dataset_stats``, which LeRobot's config carries by hand), from the dataset's stats."""
    stats = json.loads((demos / "meta" / "stats.json").read_text())
    return {
        k: {"min": stats[k]["min"], "max": stats[k]["max"]} for k in ("observation.state", "action")
    }


def lerobot_config(demos: Path, seed: int, steps: int, port: int, variant: str,
                   save_freq: int) -> dict:  # fmt: skip
    """The train config both LeRobot processes read (``TrainRLServerPipelineConfig``). No
    ``output_dir``: each process validates the config, and one that finds the dir named
    there made (by the other) refuses to start unless ``resume``; left out, each takes its
    own ``outputs/train/<date>/<time>_<job>`` under its working directory (the run's)."""
    algorithm: dict = {"type": "sac", "temperature_init": 0.01}
    processor: dict = {"gripper": {"use_gripper": True, "gripper_penalty": -0.02}}
    if variant == "guide":  # the guide's reset block: lerobot 0.6.1 cannot encode it (above)
        processor["reset"] = {"control_time_s": 15.0, "fixed_reset_joint_positions": RESET_JOINTS}
    if variant == "matched":  # hilserve's SACConfig defaults (learners/sac.py)
        algorithm |= {"discount": 0.97, "actor_lr": 1e-4, "critic_lr": 3e-4,
                      "temperature_lr": 3e-4, "utd_ratio": 1, "num_critics": 2}  # fmt: skip
    return {
        "job_name": f"versus-{variant}-s{seed}",
        "seed": seed,
        "resume": False,
        "batch_size": 256,
        "log_freq": 100,
        "save_checkpoint": True,
        "save_freq": save_freq,
        "num_workers": 0,
        "wandb": {"enable": False},
        "dataset": {"repo_id": "local/panda_pick_cube_demos", "root": str(demos)},
        "env": {
            "type": "gym_manipulator",
            "name": "gym_hil",
            "task": TASK,
            "fps": 10,
            "processor": processor,
            # make_policy takes the policy's features from here (env_to_policy_features)
            "features": {
                "observation.state": {"type": "STATE", "shape": [18]},
                "action": {"type": "ACTION", "shape": [4]},
            },
            "features_map": {"observation.state": "observation.state", "action": "action"},
        },
        "policy": {
            "type": "gaussian_actor",
            "device": "cpu",
            "storage_device": "cpu",
            "push_to_hub": False,
            "input_features": {"observation.state": {"type": "STATE", "shape": [18]}},
            "output_features": {"action": {"type": "ACTION", "shape": [4]}},
            "dataset_stats": demo_stats(demos),
            "online_steps": steps,
            "actor_learner_config": {"learner_host": "127.0.0.1", "learner_port": port},
        },
        "algorithm": algorithm,
    }


def child_env(gl: str) -> dict:
    return os.environ | {
        "MUJOCO_GL": gl,
        "PYOPENGL_PLATFORM": gl,
        "HF_HUB_OFFLINE": "1",
        "HF_DATASETS_OFFLINE": "1",
        "WANDB_MODE": "disabled",
        "PYTHONUNBUFFERED": "1",
    }


def _start(module: str, cfg: Path, log: Path, env: dict) -> subprocess.Popen:
    argv = [sys.executable, "-m", module, f"--config_path={cfg.resolve()}"]
    with open(log, "ab") as f:
        return subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, env=env,
                                cwd=cfg.parent, start_new_session=True)  # fmt: skip


def _stop(p: subprocess.Popen, grace_s: float) -> str | None:
    """SIGINT (LeRobot's shutdown signal), then SIGKILL after ``grace_s``; returns what
    happened when it did not exit on SIGINT."""
    if p.poll() is not None:
        return None
    os.killpg(p.pid, signal.SIGINT)
    try:
        p.wait(grace_s)
        return None
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        p.wait()
        return f"did not exit {grace_s:.0f} s after SIGINT (killed)"


def _tail(log: Path, n: int = 25) -> str:
    lines = log.read_text(errors="replace").splitlines() if log.exists() else []
    return "\n".join(lines[-n:])


EXC_RE = re.compile(r"^[A-Za-z_][\w.]*(Error|Exception|Interrupt|Exit)\b")


def _error_of(log: Path) -> str | None:
    """The last exception a log's tracebacks end in (torchcodec's failed loads of FFmpeg,
    which LeRobot prints and survives, left out), else its last ERROR line."""
    lines = log.read_text(errors="replace").splitlines() if log.exists() else []
    last, block = None, None
    for x in lines:
        if x.startswith("Traceback"):
            block = []
        elif block is not None:
            block.append(x)
            if EXC_RE.match(x):
                if not any(w in b for b in block for w in ("torchcodec", "libav")):
                    last = x
                block = None
    if last:
        return last
    errs = [x for x in lines if x.startswith("ERROR ")]
    return errs[-1] if errs else None


STEP_RE = re.compile(r"(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d).*Global step (\d+): Episode reward: (\S+)")
OPT_RE = re.compile(r"(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d).*Optimization frequency loop")


def _ts(s: str) -> float:
    return time.mktime(time.strptime(s, "%Y-%m-%d %H:%M:%S"))


def actor_episodes(log: Path) -> list[dict]:
    """The actor's training episodes: env step at the end, reward (sparse: 1 on success;
    plus nothing else on this task), the log's time (1 s resolution)."""
    text = log.read_text(errors="replace") if log.exists() else ""
    return [
        {"time": _ts(t), "step": int(s) + 1, "reward": float(r)}
        for t, s, r in STEP_RE.findall(text)
    ]


def learner_steps(log: Path) -> list[tuple[float, int]]:
    """(time, optimisation steps so far): the learner logs a line at every step."""
    text = log.read_text(errors="replace") if log.exists() else ""
    return [(_ts(t), i + 1) for i, t in enumerate(OPT_RE.findall(text))]


def run_lerobot(run_dir: Path, demos: Path, seed: int, steps: int, minutes: float,
                variant: str, args) -> dict:  # fmt: skip
    """One LeRobot run: learner, then actor; stopped when the actor has done its
    ``online_steps``, at ``minutes``, or when a process outlives its hard timeout."""
    run_dir.mkdir(parents=True, exist_ok=True)
    port = free_port()
    cfg = lerobot_config(demos.resolve(), seed, steps, port, variant, args.save_freq)
    cfg_path = run_dir / "train_config.json"
    cfg_path.write_text(json.dumps(cfg, indent=2))
    env = child_env(args.gl)
    logs = {"learner": run_dir / "learner.log", "actor": run_dir / "actor.log"}
    procs: dict[str, subprocess.Popen] = {}
    status, events = "ok", []
    t0 = time.time()
    names = {}
    mon = ProcMonitor(lambda: [p.pid for p in procs.values() if p.poll() is None],
                      lambda p: names.get(p.pid, "?"))  # fmt: skip
    with mon:
        procs["learner"] = _start("lerobot.rl.learner", cfg_path, logs["learner"], env)
        names[procs["learner"].pid] = "learner"
        while time.time() - t0 < args.start_timeout:  # its gRPC server up
            if procs["learner"].poll() is not None or "gRPC server started" in _tail(
                logs["learner"], 400
            ):
                break
            time.sleep(0.5)
        t_learner_up = time.time() - t0
        if procs["learner"].poll() is None:
            procs["actor"] = _start("lerobot.rl.actor", cfg_path, logs["actor"], env)
            names[procs["actor"].pid] = "actor"
        hard = args.lerobot_timeout or minutes * 60 + 300
        kill: dict = {}
        while True:
            time.sleep(1.0)
            el = time.time() - t0
            at = getattr(args, "kill_actor_at", None)
            alive = procs.get("actor") is not None and procs["actor"].poll() is None
            if at is not None and not kill and el > at and alive:
                kill = kill_and_restart_actor(procs, names, cfg_path, logs, env, t0)
            dead = {n: p.returncode for n, p in procs.items() if p.poll() is not None}
            if "actor" in dead or "learner" in dead:
                if dead.get("actor") == 0 and "learner" not in dead:
                    status = "ok"
                else:
                    status = "failed"
                    events.append(f"exited: {dead} at {el:.0f} s")
                break
            if "actor" not in procs:
                status = "failed"
                events.append(f"learner's gRPC server not up after {args.start_timeout} s")
                break
            if el > hard:
                status = f"hung after {el:.0f} s"
                events.append(f"still running at the hard timeout ({hard:.0f} s)")
                break
            if el > minutes * 60:
                status = "stopped at the minutes bound"
                break
        for name in ("actor", "learner"):
            if name in procs:
                note = _stop(procs[name], args.grace)
                if note:
                    events.append(f"{name} {note}")
                    if status == "ok":
                        status = f"{name} hung at shutdown"
    wall = time.time() - t0
    eps = actor_episodes(logs["actor"])
    opt = learner_steps(logs["learner"])
    errors = {n: _error_of(log) for n, log in logs.items()}
    ckpts = checkpoints(run_dir, t0)
    for c in ckpts:  # the env steps sent by then: the actor sends an episode at its end
        c["step_logged"] = c["step"]  # 0 unless a message came in the save's loop pass
        c["step"] = max((e["step"] for e in eps if e["time"] <= t0 + c["wall_s"]), default=0)
    result = {
        "system": f"lerobot-{variant}",
        "seed": seed,
        "status": status,
        "events": events,
        "errors": {k: v for k, v in errors.items() if v},
        "exit_codes": {n: p.returncode for n, p in procs.items()},
        "wall_s": wall,
        "learner_up_s": t_learner_up,
        "env_steps": eps[-1]["step"] if eps else 0,
        "episodes": len(eps),
        "train_success": [
            {"step": e["step"], "wall_s": e["time"] - t0, "success": e["reward"] >= 1.0}
            for e in eps
        ],
        "actor_steps_per_s": rate([(e["time"], e["step"]) for e in eps]),
        "updates": opt[-1][1] if opt else 0,
        "updates_per_s": rate(opt),
        "procs": mon.figures(),
        "checkpoints": ckpts,
        "lost": None,  # LeRobot counts no transitions lost; its buffer size goes to wandb only
        "tails": {n: _tail(log) for n, log in logs.items()} if status != "ok" else {},
    }
    if kill:  # what came after the restart: its episodes and the learner's steps
        eps_after = len(eps) - kill["episodes_before"]
        upd_after = len(opt) - kill["updates_before"]
        kill |= {"episodes_after": eps_after, "updates_after": upd_after,
                 "recovered": eps_after > 0 and upd_after > 0}  # fmt: skip
        result["actor_kill"] = kill
    return result


def kill_and_restart_actor(procs, names, cfg_path: Path, logs, env, t0: float) -> dict:
    """``kill -9`` of LeRobot's actor (its process group), then the same command again, as a
    user restarts it; the counts before, for what comes after."""
    before = {"episodes_before": len(actor_episodes(logs["actor"])),
              "updates_before": len(learner_steps(logs["learner"]))}  # fmt: skip
    os.killpg(procs["actor"].pid, signal.SIGKILL)
    procs["actor"].wait()
    at = time.time() - t0
    procs["actor"] = _start("lerobot.rl.actor", cfg_path, logs["actor"], env)
    names[procs["actor"].pid] = "actor"
    return {"at_s": at, **before}


def rate(points: list[tuple[float, int]]) -> float | None:
    """Count per second between the first and the last (time, count) point."""
    if len(points) < 2 or points[-1][0] <= points[0][0]:
        return None
    return (points[-1][1] - points[0][1]) / (points[-1][0] - points[0][0])


def checkpoints(out: Path, t0: float) -> list[dict]:
    """The learner's checkpoints: optimisation step, the actor's env step it had heard of,
    when it was written (seconds after the learner's start, ``t0``)."""
    rows = []
    for d in sorted(out.glob("outputs/train/*/*/checkpoints/*")):
        ts = d / "training_state" / "training_step.json"
        if d.is_symlink() or not ts.exists():
            continue
        st = json.loads(ts.read_text())
        rows.append({"dir": str(d), "opt_step": st.get("step"), "step": st.get("interaction_step"),
                     "wall_s": ts.stat().st_mtime - t0})  # fmt: skip
    return rows


def evaluate(ckpt: dict, cfg_path: Path, episodes: int, seed: int, args) -> dict:
    """``benchmarks.versus_lerobot_eval`` on one checkpoint, in its own process."""
    argv = [sys.executable, "-m", "benchmarks.versus_lerobot_eval", "--checkpoint", ckpt["dir"],
            "--config", str(cfg_path), "--episodes", str(episodes), "--seed", str(seed)]  # fmt: skip
    try:
        p = subprocess.run(argv, capture_output=True, text=True, env=child_env(args.gl),
                           timeout=args.eval_timeout)  # fmt: skip
    except subprocess.TimeoutExpired as e:  # the episodes it finished
        out = e.stdout.decode() if isinstance(e.stdout, bytes) else e.stdout or ""
        done = [json.loads(x) for x in out.splitlines() if x.startswith('{"episode"')]
        return {
            "error": f"evaluation not done after {args.eval_timeout:.0f} s (killed)",
            "episodes_done": len(done),
            "partial_success_rate": sum(d["success"] for d in done) / len(done) if done else None,
            "env_steps": done[-1]["env_steps"] if done else 0,
        }
    lines = [x for x in p.stdout.splitlines() if x.startswith('{"success_rate"')]
    if p.returncode != 0 or not lines:
        return {"error": (p.stderr.strip().splitlines() or ["?"])[-1]}
    return json.loads(lines[-1])
