"""The supervisor: runs queued jobs (at most ``max_concurrent_jobs`` at once), each as a
:class:`JobRunner` over the service's own zenoh router, and keeps the store in step.

- queued -> starting -> running -> succeeded | failed | cancelled; a failure records why;
- a crashed or hung robot, actor or learner is restarted, ``max_restarts`` times per job
  (the learner resumes from its checkpoint; the actor continues its numbering);
- on service start, jobs left ``starting``/``running`` by a previous service are
  reconciled: their leftover processes are killed and the job is queued again, to resume
  from its last checkpoint (or failed with the reason once its restarts are spent).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

from pydantic import ValidationError

from learners.config import JobConfig, describe_errors
from service.roles import stop_leftovers
from service.runner import JobRunner
from service.settings import Settings
from service.store import JobState, Store

RESULT_KEYS = ("initial_eval", "final_eval", "steps_to_90", "lost_transitions", "wall_s",
               "restarts")  # fmt: skip
"""What a finished job's ``result`` holds (``GET /v1/jobs/{id}``): the pre-trained policy's
evaluation at step 0 beside the final one."""


class Supervisor:
    def __init__(self, settings: Settings, store: Store):
        self.settings, self.store = settings, store
        self.runners: dict[str, JobRunner] = {}
        self.threads: dict[str, threading.Thread] = {}
        self._placed: str | None = None
        """The running job whose robots hold the isolated cores (one job at a time)."""
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self.started_at = time.time()

    # -- lifecycle ----------------------------------------------------------------------
    def start(self) -> None:
        self.reconcile()
        self._thread = threading.Thread(target=self._loop, name="supervisor", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Service shutdown: running jobs are stopped (the learner checkpoints) and stay
        ``running`` in the store, so the next service start resumes them."""
        self._stop.set()
        self._wake.set()
        for r in list(self.runners.values()):
            r.cancel.set()
        for th in list(self.threads.values()):
            th.join(120)
        if self._thread is not None:
            self._thread.join(10)

    def port_for(self) -> int | None:
        """A port of ``router_ports`` that no running job's router holds and that is free."""
        import socket

        taken = {r.port for r in self.runners.values()}
        for port in self.settings.ports():
            if port in taken:
                continue
            with socket.socket() as s:
                try:
                    s.bind((self.settings.router_host, port))
                except OSError:
                    continue
            return port
        return None

    def reconcile(self) -> None:
        for job in self.store.jobs_in({JobState.starting, JobState.running}):
            killed = stop_leftovers(Path(job.run_dir), job.id)
            if job.restarts >= self.settings.max_restarts:
                self.store.update_job(
                    job.id, state=JobState.failed, finished_at=time.time(),
                    reason=f"the service restarted while the job ran, and its {job.restarts} restarts are spent",
                )  # fmt: skip
                continue
            self.store.update_job(
                job.id, state=JobState.queued, restarts=job.restarts + 1,
                reason=f"requeued to resume after a service restart ({killed} leftover processes stopped)",
            )  # fmt: skip

    def wake(self) -> None:
        self._wake.set()

    def cancel(self, job_id: str) -> None:
        runner = self.runners.get(job_id)
        if runner is not None:
            runner.cancel.set()

    # -- loop ---------------------------------------------------------------------------
    def _loop(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(0.5)
            self._wake.clear()
            if self._stop.is_set():
                return
            for jid, th in list(self.threads.items()):
                if not th.is_alive():
                    self.threads.pop(jid)
                    self.runners.pop(jid, None)
            free = self.settings.max_concurrent_jobs - len(self.threads)
            if free <= 0 or not self.settings.start_jobs:
                continue
            for job in self.store.jobs_in({JobState.queued})[:free]:
                try:
                    self._launch(job)
                except Exception as e:  # one job that cannot start must not stop the others
                    self.store.update_job(job.id, state=JobState.failed, finished_at=time.time(),
                                          reason=f"could not start: {e!r}")  # fmt: skip

    def _launch(self, job) -> None:
        paths = []
        for ds_id in job.spec.get("datasets", []):
            ds = self.store.get_dataset(ds_id)
            if ds is None:
                self.store.update_job(job.id, state=JobState.failed, finished_at=time.time(),
                                      reason=f"dataset {ds_id} no longer exists")  # fmt: skip
                return
            paths.append(ds.path)
        logs = []
        for src in job.spec.get("warm_start", []):
            earlier = self.store.get_job(src)
            found = earlier.mcap_files() if earlier else []
            if not found:
                self.store.update_job(job.id, state=JobState.failed, finished_at=time.time(),
                                      reason=f"warm_start job {src} has no logs any more")  # fmt: skip
                return
            logs += [str(f) for f in found]
        # the run's job.json names the data by path: the processes read files, not the store
        try:
            spec = JobConfig.model_validate(job.spec)
        except ValidationError as e:  # stored by an older version whose options are gone
            self.store.update_job(job.id, state=JobState.failed, finished_at=time.time(),
                                  reason=f"its spec no longer validates ({describe_errors(e)})")  # fmt: skip
            return
        spec = spec.model_copy(update={"datasets": paths, "warm_start": logs})
        port = self.port_for()
        if port is None:  # stays queued; tried again at the next pass
            return
        self.store.update_job(job.id, state=JobState.starting, started_at=time.time())

        def on_update(kind: str, **info) -> None:
            if kind == "running":
                self.store.update_job(job.id, state=JobState.running)
            elif kind == "progress":
                self.store.update_job(job.id, env_steps=info["env_steps"])
            elif kind == "restarted":
                j = self.store.get_job(job.id)
                self.store.update_job(job.id, restarts=(j.restarts if j else 0) + 1)

        allow = self._placed is None or self._placed not in self.threads
        if allow and spec.cpu_placement != "none":
            self._placed = job.id
        runner = JobRunner(
            job.id, spec, job.run_dir, port=port, host=self.settings.router_host, progress=False,
            max_restarts=self.settings.max_restarts, on_update=on_update, allow_placement=allow,
            min_free_mb=self.settings.min_free_mb,
        )  # fmt: skip
        self.runners[job.id] = runner

        def run() -> None:
            try:
                result = runner.run()
            except Exception as e:  # the store must never say "running" for a dead runner
                self.store.update_job(job.id, state=JobState.failed, finished_at=time.time(),
                                      reason=f"runner error: {e!r}")  # fmt: skip
                return
            if self._stop.is_set() and result.reason == "cancelled":
                return  # service shutdown: stays running, resumed by the next reconcile()
            j = self.store.get_job(job.id)
            if result.ok:
                state, reason = JobState.succeeded, None
            elif j is not None and j.cancel_requested:
                state, reason = JobState.cancelled, "cancelled by request"
            else:
                state, reason = JobState.failed, result.reason
            self.store.update_job(
                job.id, state=state, reason=reason, finished_at=time.time(),
                result={k: result.summary.get(k) for k in RESULT_KEYS},
            )  # fmt: skip
            self._wake.set()

        th = threading.Thread(target=run, name=f"job-{job.id}", daemon=True)
        self.threads[job.id] = th
        th.start()
