"""One job on one machine: a zenoh router session plus robot, actor(s), learner and recorder
as separate processes (``hilserve run``; the service's supervisor builds on it).

The runner opens the router in its own process, then spawns each role with ``subprocess``
(a fresh interpreter: nothing is forked after a zenoh session is open), in the order
recorder -> learner -> robots -> actors, each waiting for the previous one's liveliness token
so the recorder sees every message. It watches tokens, heartbeats and exit codes; writes
every metrics message to ``metrics.jsonl``; shows progress; and when the actors are done
stops the learner (final checkpoint and exported actor) and the recorder.

A process that dies or hangs is reported within a few seconds (``events`` in
``summary.json``) and fails the run; restarts belong to the service's supervisor.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from learners.config import JobConfig
from learners.evaluation import EvalMerge, EvalRow, steps_to_threshold
from learners.learner import per_actor
from learners.metrics import MetricsLog
from robot_io import cpus
from robot_io.auth import JobAuth
from robot_io.link import Inbox, Keys, free_port, from_index_key, open_router
from robot_io.liveness import DIE_WITH_PARENT, LivenessMonitor
from robot_io.messages import Metrics
from service.gate import MetricsGate
from service.robots import ROBOT_ROLES, RobotBook, split
from service.roles import COMMAND, placement, placement_note, role_commands, write_atomic

METRIC_ROLES = ("actor", "learner", "human")
"""The roles whose metrics rows the runner writes to metrics.jsonl."""


def new_job_id() -> str:
    return time.strftime("%Y%m%d-%H%M%S-") + uuid.uuid4().hex[:6]


@dataclass
class RunResult:
    ok: bool
    reason: str | None
    summary: dict = field(default_factory=dict)


class JobRunner:
    """One job's processes on this machine, watched until the actors are done."""

    command: list[str] = COMMAND
    """What each role's argv starts with (a benchmark harness may start them otherwise)."""

    def __init__(
        self,
        job: str,
        spec: JobConfig,
        run_dir: str | Path,
        port: int | None = None,
        progress: bool = True,
        hang_after_s: float = 5.0,
        start_timeout_s: float = 120.0,
        host: str = "127.0.0.1",
        max_restarts: int = 0,
        on_update=None,
        allow_placement: bool = True,
        min_free_mb: int = 1024,
    ):
        """The runner opens the job's own router on ``host``:``port`` (a free port by
        default; ``0.0.0.0`` lets robots on other machines in), which admits only the job's
        users, each to its own keys (:mod:`robot_io.auth`; the credentials are made in
        ``RUN_DIR/credentials``). ``max_restarts``: respawn a process that exits
        or stops heartbeating, this many times for each robot (its robot, actor and human
        processes together) and this many for the learner and recorder (the learner
        resumes from its checkpoint, an actor continues its numbering); a robot whose
        restarts are spent leaves the job, which goes on with the others. ``on_update(kind, **info)`` is called
        from the runner's thread on state changes and progress. ``allow_placement`` False:
        place no threads, whatever the spec says (the service: another job holds the
        isolated cores). ``min_free_mb``: the job stops, saying why, when the run directory's
        disk has less free (its log and checkpoints would be lost to a full disk)."""
        self.job, self.spec = job, spec
        self.min_free_bytes = min_free_mb << 20
        self.allow_placement = allow_placement
        self.max_restarts = max_restarts
        self.restarts = 0
        self.on_update = on_update or (lambda kind, **info: None)
        self.cancel = threading.Event()
        self.dir = Path(run_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        (self.dir / "logs").mkdir(exist_ok=True)
        self.port = port or free_port()
        self.listen = f"tcp/{host}:{self.port}"
        local = "127.0.0.1" if host in ("0.0.0.0", "") else host
        self.endpoint = f"tcp/{local}:{self.port}"
        """Where this machine's processes connect."""
        self.auth = JobAuth(self.dir / "credentials", job, spec.num_actors)
        self.router = None
        self.progress = progress
        self.hang_after_s = hang_after_s
        self.start_timeout_s = start_timeout_s
        self.keys = Keys(job)
        self.procs: dict[str, subprocess.Popen] = {}
        self.events: list[dict] = []
        self.evals: list[dict] = []
        self.last_heartbeats: dict[str, dict] = {}
        self._max_version = 0
        self.book = RobotBook(spec.num_actors, spec.robots_here, self.event)
        self.eval_merge = EvalMerge()

    # -- processes ----------------------------------------------------------------------
    def event(self, what: str, **info) -> None:
        row = {"time": time.time(), "event": what, **info}
        self.events.append(row)
        self.log.write("event", info.get("step", 0), **{**info, "event": what})
        if self.progress:
            print(f"[hilserve run] {what} {json.dumps(info)}", file=sys.stderr, flush=True)

    def _spawn(self, name: str, argv: list[str]) -> None:
        out = open(self.dir / "logs" / f"{name.replace('/', '-')}.log", "ab")  # noqa: SIM115
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1",
               DIE_WITH_PARENT: str(os.getpid())}  # fmt: skip
        self.procs[name] = subprocess.Popen(
            argv, stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True
        )
        out.close()
        self._write_pids()  # before the next spawn: a crash now leaves no process unrecorded
        self.event("spawned", process=name, pid=self.procs[name].pid)

    def _wait_alive(self, name: str) -> None:
        deadline = time.monotonic() + self.start_timeout_s
        while time.monotonic() < deadline:
            if self.monitor.state(name) in ("alive", "starting"):
                return
            if self.procs[name].poll() is not None:
                raise RuntimeError(f"{name} exited with {self.procs[name].returncode} at start")
            time.sleep(0.05)
        raise RuntimeError(f"{name} did not come up within {self.start_timeout_s:.0f} s")

    def stop_process(self, name: str, timeout: float = 60.0) -> int | None:
        p = self.procs[name]
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
                self.event("killed", process=name, reason=f"no exit {timeout:.0f} s after SIGTERM")
        return p.returncode

    def stop_all(self) -> None:
        order = [n for n in self.procs if n.startswith("actor")]
        order += [n for n in self.procs if n.startswith(("human", "robot"))]
        order += ["learner/0", "recorder/0"]
        for name in order:
            if name in self.procs:
                self.stop_process(name)

    # -- main loop ----------------------------------------------------------------------
    def _write_pids(self) -> None:
        """``pids.json`` (atomically: a reader never sees half of it): this job's live
        processes, for a service that restarts after a crash to stop (:func:`stop_leftovers`)."""
        pids = {n: p.pid for n, p in self.procs.items() if p.poll() is None}
        write_atomic(self.dir / "pids.json", json.dumps({"job": self.job, "pids": pids}))

    def run(self) -> RunResult:
        if self.spec.learner.algo == "bc":
            return self._run_offline()
        self.place = placement(self.spec, self.endpoint) if self.allow_placement else None
        # the router's threads stay off the robots' cores too
        own = self.place.shared if self.place else None
        with cpus.restricted(None if own is None else set(own)):
            return self._run()

    def _run_offline(self) -> RunResult:
        from service.offline import run_offline

        reason, summary = run_offline(self)
        return RunResult(reason is None, reason, summary)

    def _note_placement(self) -> None:
        note = placement_note(self.spec, self.place, self.endpoint, self.allow_placement)
        if note is not None:
            self.event("cpu_placement", **note)

    def _run(self) -> RunResult:
        self.router = open_router(self.listen, creds=self.auth.router())
        self.log = MetricsLog(self.dir / "metrics.jsonl")
        self.monitor = LivenessMonitor(self.router, self.keys, hang_after_s=self.hang_after_s)
        # one inbox per role's key: a row's role is the key it came on (the link's access
        # control lets only that role put there), not what its sender wrote in it
        self.metrics_counters: Counter = Counter()
        self.gate = MetricsGate(self.spec, self._published, self.metrics_counters)
        self.metrics_in = {
            role: Inbox(
                self.router,
                self.keys.metrics(role),
                Metrics,
                self.metrics_counters,
                check=from_index_key,
            )
            for role in METRIC_ROLES
        }
        spec_path = self.dir / "job.json"
        self.spec.save(spec_path)
        (self.dir / "job_id").write_text(self.job)
        self._write_pids()  # before the first spawn
        t0 = time.time()
        bar = None
        reason: str | None = None
        try:
            self._note_placement()
            cmds = role_commands(
                self.job, spec_path, self.spec, self.endpoint, self.dir, self.place, self.command,
                credentials=self.auth.dir,
            )  # fmt: skip
            self.cmds = cmds
            for name, argv in cmds.items():
                self._spawn(name, argv)
                self._wait_alive(name)
            for i in self.book.local():
                self.book.set(i, "running")
            self._write_pids()
            self.on_update("running")
            if self.progress:
                from tqdm import tqdm

                bar = tqdm(total=self.spec.steps, unit="step")
            reason = self._watch(bar)
        except KeyboardInterrupt:
            reason = "interrupted (Ctrl-C)"
            self.event("interrupted")
        except RuntimeError as e:
            reason = str(e)
            self.event("failed", reason=reason)
        finally:
            if bar is not None:
                bar.close()
            self.stop_all()
            time.sleep(0.2)  # the last heartbeats (sent on exit) carry the final counters
            self._note_heartbeats()
            self._drain_metrics(None, final=True)
            self._take_evals(self.eval_merge.flush(everything=True))
            self._write_robots(force=True)
            summary = self._summary(reason, time.time() - t0)
            for inbox in self.metrics_in.values():
                inbox.close()
            self.monitor.close()
            self.log.close()
            self.router.close()
            (self.dir / "pids.json").unlink(missing_ok=True)
        return RunResult(reason is None, reason, summary)

    def _published(self) -> int:
        """The newest weights version the job's learner says (in its heartbeats) it sent."""
        self._note_heartbeats()
        hb = self.last_heartbeats.get("learner/0", {})
        self._max_version = max(self._max_version, int(hb.get("counters", {}).get("version", 0)))
        return self._max_version

    def _drain_metrics(self, bar, final: bool = False) -> None:
        for m in self.gate.release(final):
            self._take_metrics(m, bar)
        for role, inbox in self.metrics_in.items():
            for m in inbox.drain():
                m.role = role
                if self.gate.accept(m, final):
                    self._take_metrics(m, bar)

    def _take_metrics(self, m: Metrics, bar) -> None:
        # the row's own fields win over values of the same name (a sender cannot forge them)
        split_eval = m.role == "actor" and m.row == "eval" and m.values.get("parts", 1) > 1
        kind = "eval_part" if split_eval else m.row
        self.log.write(kind, m.step, **{**m.values, "role": m.role, "index": m.index})
        if m.role == "actor" and m.row == "eval":
            values = EvalRow.model_validate(m.values).model_dump()
            self._take_evals(self.eval_merge.add(m.index, m.step, values, *self._gone()),
                             logged=not split_eval)  # fmt: skip
        if m.role == "actor" and m.row == "episode":
            self.book.episode(m.index, m.step, m.values)
            self.on_update("progress", env_steps=self.env_steps())
        if bar is not None and m.role == "actor" and m.row == "episode":
            bar.n = max(bar.n, self.env_steps())
            last = self.evals[-1]["success_rate"] if self.evals else None
            bar.set_postfix(
                eval_success="-" if last is None else f"{last:.2f}",
                version=m.values.get("policy_version"),
                refresh=False,
            )
            bar.refresh()

    def _take_evals(self, rows: list[dict], logged: bool = False) -> None:
        """Evaluations complete (each robot's part joined): kept for the job's result and
        written as ``eval`` rows (``logged``: the one robot's row is written already)."""
        for row in rows:
            self.evals.append(row)
            if not logged:
                self.log.write("eval", row["step"], **{**row, "role": "actor"})

    def _gone(self) -> tuple[set[int], set[int]]:
        """Robots whose evaluation parts are not coming: (not in the job now, finished)."""
        return self.book.in_state("left", "waiting"), self.book.in_state("done")

    def env_steps(self) -> int:
        """The job's env steps so far, every robot's."""
        return self.book.env_steps()

    def _learner_counters(self) -> dict:
        return self.last_heartbeats.get("learner/0", {}).get("counters", {})

    def _write_robots(self, force: bool = False) -> None:
        self.book.write(self.dir, self.log, per_actor(self._learner_counters()), force)

    def _note_heartbeats(self) -> None:
        for name in set(self.procs) | set(self.monitor.peers):
            hb = self.monitor.heartbeat(name)
            if hb is not None:
                self.last_heartbeats[name] = hb.model_dump(exclude={"v"})

    def _watch(self, bar) -> str | None:
        while True:
            self._drain_metrics(bar)
            status = self.monitor.status()
            self._note_heartbeats()
            if self.cancel.is_set():
                self.event("cancelled")
                return "cancelled"
            if (free := shutil.disk_usage(self.dir).free) < self.min_free_bytes:
                why = (f"disk almost full: {free >> 20} MiB free under {self.dir} (the job "
                       f"stops below {self.min_free_bytes >> 20} MiB; its checkpoint stays)")  # fmt: skip
                self.event("disk full", free_mib=free >> 20)
                return why
            for name in list(self.procs):
                if (problem := self._check(name, status)) is None:
                    continue
                role, i = split(name)
                if role not in ROBOT_ROLES:
                    if self.restarts - sum(self.book.restarts.values()) >= self.max_restarts:
                        return problem + (f" (after {self.max_restarts} restarts)"
                                          if self.max_restarts else "")  # fmt: skip
                    self._restart(name, problem)
                elif self.book.restarts[i] >= self.max_restarts:
                    self._robot_leaves(i, problem)
                else:
                    self._restart(name, problem)
            self.book.watch_remote(self._state_of)
            self._take_evals(self.eval_merge.flush(*self._gone()))
            self._write_robots()
            if (end := self._ended()) is not None:
                return end or None
            time.sleep(0.1)

    def _check(self, name: str, status: dict) -> str | None:
        """What is wrong with a local process (None: nothing, or its robot is finished)."""
        role, i = split(name)
        if role in ROBOT_ROLES and self.book[i].state in ("done", "left"):
            return None
        code = self.procs[name].poll()
        if code is not None:
            if role == "actor" and code == 0:
                self.book.set(i, "done")
                return None
            self.event("process exited", process=name, code=code)
            return f"{name} exited with code {code}"
        if status.get(name) in ("dead", "hung"):
            self.event(f"process {status[name]}", process=name)
            return f"{name} is {status[name]}"
        return None

    def _state_of(self, name: str) -> tuple[str, str | None]:
        hb = self.monitor.heartbeat(name)
        return self.monitor.state(name), hb.state if hb is not None else None

    def _robot_leaves(self, i: int, problem: str) -> None:
        """A local robot whose restarts are spent: its processes stop, the job goes on."""
        for role in ROBOT_ROLES:
            if f"{role}/{i}" in self.procs:
                self.stop_process(f"{role}/{i}", timeout=10)
        n = self.book.restarts[i]
        self.book.set(i, "left", reason=problem + (f" (after {n} restarts)" if n else ""))
        self._write_pids()

    def _ended(self) -> str | None:
        """None while the job runs; "" when it is done; why it failed otherwise. Done: every
        robot here is done or gone, every remote one that joined too, and (with remote
        robots) the budget is spent. Failed: no robot is done and none can come."""
        book = self.book
        if book.in_state("starting", "running"):
            return None
        budget_spent = self._learner_counters().get("transitions", 0) >= self.spec.steps
        if book.in_state("done") and (budget_spent or not book.in_state("waiting", "left")):
            self.event("actors done")
            return ""
        if not book.remote():
            why = [f"robot {i}: {r.reason}" for i, r in book.robots.items()]
            return (
                book[0].reason if len(why) == 1 else "every robot left the job: " + "; ".join(why)
            )
        return None  # remote robots may (re)join and spend the budget

    def _restart(self, name: str, problem: str) -> None:
        role, i = split(name)
        self.restarts += 1
        if role in ROBOT_ROLES:
            self.book.restarts[i] += 1
            self.book[i].restarts = self.book.restarts[i]
        p = self.procs[name]
        if p.poll() is None:
            p.kill()
            p.wait()
        deadline = time.monotonic() + 3.0  # let its token's removal arrive before forgetting it
        while self.monitor.state(name) not in ("dead", "stopped", "unknown"):
            if time.monotonic() > deadline:
                break
            time.sleep(0.05)
        self.monitor.forget(name)
        self._spawn(name, self.cmds[name])
        try:
            self._wait_alive(name)
        except RuntimeError as e:  # killed again while starting: another restart, if any left
            spent = self.book.restarts[i] if role in ROBOT_ROLES else self.restarts
            if spent >= self.max_restarts:
                if role in ROBOT_ROLES:
                    return self._robot_leaves(i, str(e))
                raise
            return self._restart(name, str(e))
        self._write_pids()
        self.event("restarted", process=name, problem=problem, restarts=self.restarts)
        self.on_update("restarted", process=name, restarts=self.restarts, problem=problem)

    def _summary(self, reason: str | None, wall: float) -> dict:
        learner = self.last_heartbeats.get("learner/0", {}).get("counters", {})
        summary = {
            "job": self.job,
            "restarts": self.restarts,
            "ok": reason is None,
            "reason": reason,
            "wall_s": wall,
            "final_eval": next(
                (e for e in reversed(self.evals) if e.get("final")),
                self.evals[-1] if self.evals else None,
            ),
            "initial_eval": next(
                (e for e in self.evals if e["step"] == 0 and not e.get("final")), None
            ),
            "steps_to_90": steps_to_threshold(self.evals, 0.9),
            "evals": self.evals,
            "env_steps": self.env_steps(),
            "lost_transitions": learner.get("lost"),
            "robots": self.book.rows(per_actor(learner)),
            "exit_codes": {n: p.returncode for n, p in self.procs.items()},
            "runner_counters": dict(self.monitor.counters + self.metrics_counters),
            "heartbeats": self.last_heartbeats,
            "mcap": sorted(str(p) for p in (self.dir / "logs").glob("*.mcap")),
            "events": self.events,
        }
        (self.dir / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
        try:
            from learners.plots import plot_learning_curve

            plot_learning_curve(
                self.dir / "metrics.jsonl",
                self.dir / "learning_curve.png",
                title=f"{self.job}: {self.spec.learner.algo} over the link on {self.spec.task}",
            )
        except Exception as e:  # a plot must not hide the run's result
            summary["plot_error"] = repr(e)
        return summary
