"""The job store on SQLite (WAL) and on a real PostgreSQL server, through the same code and
the same Alembic migrations."""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from robot_io.link import free_port
from service.store import Dataset, JobState, open_store


def _as_postgres(cmd: list[str]) -> list[str]:
    return ["runuser", "-u", "postgres", "--", *cmd] if os.geteuid() == 0 else cmd


@pytest.fixture(scope="module")
def postgres_url(tmp_path_factory):
    """A throwaway PostgreSQL server (initdb + pg_ctl), or the URL in HILSERVE_TEST_POSTGRES_URL."""
    if url := os.environ.get("HILSERVE_TEST_POSTGRES_URL"):
        yield url
        return
    if not (shutil.which("initdb") and shutil.which("pg_ctl")):
        pytest.skip("no PostgreSQL binaries (initdb, pg_ctl) on this machine")
    import tempfile

    # not under pytest's tmp dir: as root, that is private, and postgres runs as `postgres`
    root = Path(tempfile.mkdtemp(prefix="hilserve-pg-"))
    if os.geteuid() == 0:
        shutil.chown(root, "postgres")
    data, port = root / "data", free_port()
    subprocess.run(_as_postgres(["initdb", "-D", str(data), "-A", "trust", "-U", "hil"]),
                   check=True, capture_output=True)  # fmt: skip
    subprocess.run(_as_postgres(["pg_ctl", "-D", str(data), "-o", f"-p {port} -k {root} -c listen_addresses=127.0.0.1",
                                 "-l", str(root / "log"), "-w", "start"]), check=True, capture_output=True)  # fmt: skip
    try:
        yield f"postgresql+psycopg://hil@127.0.0.1:{port}/postgres"
    finally:
        subprocess.run(
            _as_postgres(["pg_ctl", "-D", str(data), "-m", "fast", "stop"]), capture_output=True
        )


@pytest.fixture(params=["sqlite", "postgresql"])
def store(request, tmp_path):
    if request.param == "sqlite":
        url = f"sqlite:///{tmp_path / 'db' / 'hilserve.db'}"
    else:
        url = request.getfixturevalue("postgres_url")
    s = open_store(url)
    yield s
    if request.param == "postgresql":  # leave the shared server empty for the next test
        from service.store import Base

        Base.metadata.drop_all(s.engine)
        with s.engine.begin() as c:
            from sqlalchemy import text

            c.execute(text("DROP TABLE IF EXISTS alembic_version"))
    s.close()


def test_jobs_round_trip_filter_and_page(store):
    spec = {"task": "lift", "learner": {"sac": {"gamma": 0.97}}, "datasets": ["ds-1"]}
    for i in range(5):
        store.add_job(f"j{i}", {**spec, "seed": i}, f"/runs/j{i}")
        time.sleep(0.002)
    store.update_job("j1", state=JobState.running, env_steps=120)
    store.update_job("j2", state=JobState.failed, reason="learner/0 exited with code 1",
                     result={"final_eval": {"success_rate": 0.5}})  # fmt: skip
    job = store.get_job("j2")
    assert job.state == "failed" and job.reason.startswith("learner/0")
    assert job.result["final_eval"]["success_rate"] == 0.5
    assert store.get_job("j3").spec["learner"]["sac"]["gamma"] == 0.97
    rows, total = store.list_jobs(state="queued")
    assert total == 3 and [j.id for j in rows] == ["j4", "j3", "j0"]  # newest first
    rows, total = store.list_jobs(offset=1, limit=2)
    assert total == 5 and [j.id for j in rows] == ["j3", "j2"]
    assert [j.id for j in store.jobs_in({JobState.running, JobState.failed})] == ["j1", "j2"]
    store.delete_job("j0")
    assert store.get_job("j0") is None
    assert store.ping()


def test_datasets_and_reopening_keep_everything(store):
    store.add_dataset(Dataset(id="ds-1", name="lift demos", task="lift", path="/d",
                              created_at=time.time(), stats={"transitions": 657}))  # fmt: skip
    again = open_store(store.url)  # migrations are idempotent; data survives
    assert again.get_dataset("ds-1").stats == {"transitions": 657}
    assert [d.id for d in again.list_datasets()] == ["ds-1"]
    again.close()


def test_sqlite_runs_in_wal_mode(tmp_path):
    from sqlalchemy import text

    s = open_store(f"sqlite:///{tmp_path / 'w.db'}")
    with s.engine.connect() as c:
        assert c.execute(text("PRAGMA journal_mode")).scalar() == "wal"
    s.close()
