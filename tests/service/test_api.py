"""The REST service under a real uvicorn (`hilserve serve` as a process) on loopback, driven
over HTTP, with real job processes behind it."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx

from robot_io.link import free_port

TINY = {
    "task": "lift",
    "learner": {
        "hidden": [64, 64],
        "batch_size": 64,
        "pretrain_steps": 50,
        "learning_starts": 32,
        "actor_warmup_steps": 64,
    },
    "eval": {"every": 0, "episodes": 1, "final_episodes": 2},
}


class Service:
    def __init__(self, data_dir: Path, token: str | None = None):
        self.data_dir, self.token = data_dir, token
        self.port = free_port()
        self.router_port = free_port()  # the first of the jobs' router ports
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        env = {**os.environ, "HILSERVE_DATA_DIR": str(self.data_dir),
               "HILSERVE_PORT": str(self.port), "HILSERVE_MAX_RESTARTS": "2",
               "HILSERVE_ROUTER_PORTS": f"{self.router_port}-{self.router_port + 3}"}  # fmt: skip
        if self.token:
            env["HILSERVE_API_TOKEN"] = self.token
        log = open(self.data_dir.parent / f"service-{self.port}.log", "ab")  # noqa: SIM115
        self.proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve"], env=env,
                                     stdout=log, stderr=subprocess.STDOUT)  # fmt: skip
        t0 = time.monotonic()
        while time.monotonic() - t0 < 120:
            try:
                if (
                    httpx.get(
                        self.url + "/v1/health", headers=self.headers(), timeout=2
                    ).status_code
                    < 500
                ):
                    return
            except httpx.TransportError:
                time.sleep(0.2)
        raise AssertionError("service did not start")

    def headers(self) -> dict:
        return {"Authorization": f"Bearer {self.token}"} if self.token else {}

    def client(self) -> httpx.Client:
        return httpx.Client(base_url=self.url, headers=self.headers(), timeout=30)

    def kill(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

    def stop(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(120)
            except subprocess.TimeoutExpired:
                self.kill()


def wait_job(c: httpx.Client, job_id: str, states: set[str], timeout: float = 300) -> dict:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        job = c.get(f"/v1/jobs/{job_id}").json()
        if job["state"] in states:
            return job
        time.sleep(0.3)
    raise AssertionError(f"job {job_id} not in {states} after {timeout} s: {job}")


def submit(c, dataset: str, steps: int) -> dict:
    r = c.post("/v1/jobs", json={**TINY, "datasets": [dataset], "steps": steps})
    assert r.status_code == 201, r.text
    return r.json()


def test_bad_specs_are_422s_that_name_the_field(service, lift_demos):
    with service.client() as c:
        assert c.get("/v1/health").json()["ok"] is True
        r = c.post("/v1/jobs", json={"task": "lift", "steps": "many"})
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "steps"]
        r = c.post("/v1/jobs", json={"task": "fly"})
        assert r.status_code == 422 and "unknown task 'fly'" in r.text
        r = c.post("/v1/jobs", json={"task": "lift", "learner": {"gama": 0.9}})
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == [
            "body",
            "learner",
            "sac",
            "gama",
        ]
        r = c.post("/v1/jobs", json={"task": "lift", "learner": {"algo": "ppo", "clip": 0.1}})
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == [
            "body",
            "learner",
            "ppo",
            "clip",
        ]
        r = c.post("/v1/jobs", json={"task": "lift", "learner": {"algo": "bc"}})
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "datasets"]
        r = c.post("/v1/jobs", json={"task": "lift", "cpu_latency_us": -1})
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "cpu_latency_us"]
        r = c.post("/v1/jobs", json={"task": "lift", "cpu_placement": "spread"})
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "cpu_placement"]
        r = c.post("/v1/jobs", json={"task": "lift", "datasets": ["ds-nope"]})
        assert r.status_code == 404 and "no dataset 'ds-nope'" in r.text
        r = c.post("/v1/datasets", json={"path": str(lift_demos), "task": "stack"})
        assert r.status_code == 422 and "observation.state" in r.text
        assert c.get("/v1/jobs/nope").status_code == 404
        big = {"task": "lift", "learner": {"x" * 2_000_000: 1}}
        assert c.post("/v1/jobs", json=big).status_code == 413


def test_a_job_runs_to_success_and_another_is_cancelled(service, lift_demos):
    with service.client() as c:
        ds = c.post("/v1/datasets", json={"path": str(lift_demos), "task": "lift"}).json()
        assert ds["stats"]["transitions"] > 0
        job = submit(c, ds["id"], 160)
        assert job["state"] == "queued"
        seen = {wait_job(c, job["id"], {"running", "succeeded"})["state"]}
        done = wait_job(c, job["id"], {"succeeded", "failed"})
        assert done["state"] == "succeeded", done
        assert seen & {"running", "succeeded"}
        assert done["result"]["lost_transitions"] == 0
        assert done["result"]["final_eval"]["episodes"] == 2
        rows = c.get(f"/v1/jobs/{job['id']}/metrics", params={"kind": "eval"}).json()["rows"]
        assert rows and rows[-1]["episodes"] == 2
        png = c.get(f"/v1/jobs/{job['id']}/plot.png")
        assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"
        ck = c.get(f"/v1/jobs/{job['id']}/checkpoints").json()
        assert ck["latest"] and ck["policy"]
        tar = c.get(f"/v1/jobs/{job['id']}/checkpoints/policy")
        assert tar.status_code == 200 and tar.content[:2] == b"\x1f\x8b"
        evals = {(r["step"], r["success_rate"]) for r in rows}
        assert (ck["policy_best"]["step"], ck["policy_best"]["success_rate"]) in evals
        tar = c.get(f"/v1/jobs/{job['id']}/checkpoints/policy_best")
        assert tar.status_code == 200 and tar.content[:2] == b"\x1f\x8b"
        logs = c.get(f"/v1/jobs/{job['id']}/logs").json()["files"]
        mcap = c.get(f"/v1/jobs/{job['id']}/logs/{logs[0]['name']}")
        assert mcap.content[:5] == b"\x89MCAP"
        assert c.get("/v1/jobs", params={"state": "succeeded"}).json()["total"] == 1

        long = submit(c, ds["id"], 100_000)
        wait_job(c, long["id"], {"running"})
        assert c.delete(f"/v1/jobs/{long['id']}").status_code == 409  # still running
        assert c.post(f"/v1/jobs/{long['id']}/cancel").status_code == 200
        end = wait_job(c, long["id"], {"cancelled", "failed", "succeeded"}, timeout=120)
        assert end["state"] == "cancelled", end
        assert c.delete(f"/v1/jobs/{long['id']}").status_code == 204
        assert c.get(f"/v1/jobs/{long['id']}").status_code == 404


def test_a_killed_actor_is_restarted_and_the_job_finishes(service, lift_demos):
    from service.roles import read_pids

    with service.client() as c:
        ds = c.post("/v1/datasets", json={"path": str(lift_demos), "task": "lift"}).json()
        job = submit(c, ds["id"], 600)
        wait_job(c, job["id"], {"running"})
        t0 = time.monotonic()
        while c.get(f"/v1/jobs/{job['id']}").json()["env_steps"] == 0:
            assert time.monotonic() - t0 < 120
            time.sleep(0.2)
        pids = read_pids(service.data_dir / "jobs" / job["id"])
        os.kill(pids["actor/0"], signal.SIGKILL)
        done = wait_job(c, job["id"], {"succeeded", "failed"})
        assert done["state"] == "succeeded", done
        assert done["restarts"] >= 1 and done["result"]["restarts"] >= 1


def test_a_service_restart_mid_job_resumes_it(tmp_path, lift_demos):
    svc = Service(tmp_path / "data")
    svc.start()
    try:
        with svc.client() as c:
            ds = c.post("/v1/datasets", json={"path": str(lift_demos), "task": "lift"}).json()
            job = submit(c, ds["id"], 400)
            wait_job(c, job["id"], {"running"})
        svc.kill()  # no clean shutdown: the store still says running
        svc.start()
        with svc.client() as c:
            after = c.get(f"/v1/jobs/{job['id']}").json()
            assert after["state"] in {"queued", "starting", "running"}
            assert after["restarts"] == 1 and "service restart" in after["reason"]
            done = wait_job(c, job["id"], {"succeeded", "failed"})
            assert done["state"] == "succeeded", done
    finally:
        svc.stop()


def test_a_stored_job_whose_spec_no_longer_validates_fails_and_the_next_one_starts(
    tmp_path, lift_demos
):
    """A job queued by an older version, with an option since removed, must not stop the
    supervisor (it did: its thread died on the ValidationError and no job ever started
    again): the job fails with the field named, and a job submitted after it starts."""
    from service.store import open_store

    data = tmp_path / "data"
    store = open_store(f"sqlite:///{(data / 'hilserve.db').resolve()}")
    old = {**TINY, "steps": 100, "learner": {**TINY["learner"], "bc_std": True}}
    store.add_job("20200101-000000-0ld000", old, str(data / "jobs" / "old"))
    store.close()
    svc = Service(data)
    svc.start()
    try:
        with svc.client() as c:
            stale = wait_job(c, "20200101-000000-0ld000", {"failed", "succeeded"}, 60)
            assert stale["state"] == "failed", stale
            assert "no longer validates (learner.bc_std: unknown key)" in stale["reason"]
            ds = c.post("/v1/datasets", json={"path": str(lift_demos), "task": "lift"}).json()
            job = submit(c, ds["id"], 200)
            assert wait_job(c, job["id"], {"running", "failed"})["state"] == "running"
            c.post(f"/v1/jobs/{job['id']}/cancel")
    finally:
        svc.stop()


def test_token_is_required_when_set(tmp_path):
    svc = Service(tmp_path / "data", token="s3cret")
    svc.start()
    try:
        assert httpx.get(svc.url + "/v1/jobs").status_code == 401
        bad = {"Authorization": "Bearer nope"}
        assert httpx.get(svc.url + "/v1/jobs", headers=bad).status_code == 401
        with svc.client() as c:
            assert c.get("/v1/jobs").status_code == 200
    finally:
        svc.stop()


def test_sigterm_stops_a_service_with_a_realtime_job_within_seconds(tmp_path, lift_demos):
    """As docker stop or systemd would: the service exits promptly, its job's processes with
    it, and the job stays running in the store to resume at the next start."""
    svc = Service(tmp_path / "data")
    svc.start()
    with svc.client() as c:
        ds = c.post("/v1/datasets", json={"path": str(lift_demos), "task": "lift"}).json()
        r = c.post("/v1/jobs", json={**TINY, "datasets": [ds["id"]], "steps": 100_000,
                                     "pacing": "realtime"})  # fmt: skip
        job = r.json()
        wait_job(c, job["id"], {"running"})
        t0 = time.monotonic()
        while c.get(f"/v1/jobs/{job['id']}").json()["env_steps"] == 0:
            assert time.monotonic() - t0 < 180
            time.sleep(0.3)
        # a watcher holds the event stream open, as `hilserve jobs watch` does
        stream = httpx.Client(base_url=svc.url, timeout=None)
        resp = stream.send(stream.build_request("GET", f"/v1/jobs/{job['id']}/events"), stream=True)
    run_dir = svc.data_dir / "jobs" / job["id"]
    children = json.loads((run_dir / "pids.json").read_text())["pids"]
    t = time.monotonic()
    svc.proc.send_signal(signal.SIGTERM)
    svc.proc.wait(30)
    took = time.monotonic() - t
    resp.close()
    stream.close()
    assert took < 20, took
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and any(
        Path(f"/proc/{p}").exists() for p in children.values()
    ):
        time.sleep(0.2)
    assert not any(Path(f"/proc/{p}").exists() for p in children.values())
    svc.start()
    try:
        with svc.client() as c:
            after = c.get(f"/v1/jobs/{job['id']}").json()
            assert after["state"] in {"queued", "starting", "running"}, after
    finally:
        with svc.client() as c:
            c.post(f"/v1/jobs/{job['id']}/cancel")
        svc.stop()


def test_the_http_guards_refuse_foreign_hosts_origins_and_streamed_oversized_bodies(service):
    url = service.url
    assert httpx.get(url + "/v1/health", headers={"Host": "evil.example"}).status_code == 400
    evil = {"Origin": "http://evil.example"}
    assert httpx.get(url + "/v1/health", headers=evil).status_code == 403
    ok = {"Origin": url}
    assert httpx.get(url + "/v1/health", headers=ok).status_code == 200

    def chunks():  # no Content-Length: the limit holds on the stream itself
        for _ in range(40):
            yield b" " * 65_536

    r = httpx.post(url + "/v1/jobs", content=chunks(),
                   headers={"Content-Type": "application/json"})  # fmt: skip
    assert r.status_code == 413, r.text


def test_the_teleop_page_takes_the_jobs_own_token_not_the_admin_token(tmp_path, lift_demos):
    svc = Service(tmp_path / "data", token="s3cret")
    svc.start()
    try:
        with svc.client() as c:
            ds = c.post("/v1/datasets", json={"path": str(lift_demos), "task": "lift"}).json()
            job = submit(c, ds["id"], 100)
            access = c.get(f"/v1/jobs/{job['id']}/teleop/token").json()
            c.post(f"/v1/jobs/{job['id']}/cancel")
        page = f"{svc.url}/v1/jobs/{job['id']}/teleop"
        assert httpx.get(page, params={"token": "s3cret"}).status_code == 401  # admin: no
        assert httpx.get(page, params={"token": access["token"]}).status_code == 200
        assert httpx.get(svc.url + access["url"]).status_code == 200
        assert access["token"] != "s3cret"
    finally:
        svc.stop()


def test_stack_and_pick_place_can_jobs_run_through_the_service(tmp_path):
    """The longer tasks end to end for 200 steps: their demos imported, their jobs
    (with the simulated human) run, the step-0 evaluation reported beside the final one."""
    from demos.dataset import record_demos

    svc = Service(tmp_path / "data")
    svc.start()
    try:
        with svc.client() as c:
            jobs = []
            for task in ("stack", "pick_place_can"):
                root = tmp_path / task
                record_demos(task, 2, root, noise=0.05, seed=0)
                ds = c.post("/v1/datasets", json={"path": str(root), "task": task}).json()
                # one final episode: the evaluations' full horizons (200, 250 steps) are
                # most of the job's env steps
                body = {**TINY, "task": task, "datasets": [ds["id"]], "steps": 200,
                        "interventions": "scripted",
                        "eval": {"every": 0, "episodes": 1, "final_episodes": 1}}  # fmt: skip
                r = c.post("/v1/jobs", json=body)
                assert r.status_code == 201, r.text
                jobs.append(r.json()["id"])
            for job_id in jobs:
                done = wait_job(c, job_id, {"succeeded", "failed"}, timeout=900)
                assert done["state"] == "succeeded", done
                res = done["result"]
                assert res["initial_eval"]["step"] == 0 and res["final_eval"]["episodes"] == 1
                assert res["lost_transitions"] == 0
    finally:
        svc.stop()
