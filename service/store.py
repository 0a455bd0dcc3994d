"""The job store: SQLAlchemy 2 over SQLite (WAL) by default, PostgreSQL by URL.

The schema is owned by Alembic (``service/migrations``): :func:`open_store` upgrades the
database to the newest revision before use, so an old data directory keeps working.
"""

from __future__ import annotations

import enum
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from sqlalchemy import JSON, Float, Integer, String, Text, create_engine, event, select
from sqlalchemy.engine import Engine
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, sessionmaker

MIGRATIONS = Path(__file__).with_name("migrations")


class JobState(enum.StrEnum):
    queued = "queued"
    starting = "starting"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    cancelled = "cancelled"


FINISHED = {JobState.succeeded, JobState.failed, JobState.cancelled}
ACTIVE = {JobState.queued, JobState.starting, JobState.running}


class Base(DeclarativeBase):
    pass


class Job(Base):
    __tablename__ = "jobs"

    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    state: Mapped[str] = mapped_column(String(16), index=True)
    reason: Mapped[str | None] = mapped_column(Text, nullable=True)
    spec: Mapped[dict] = mapped_column(JSON)
    run_dir: Mapped[str] = mapped_column(Text)
    created_at: Mapped[float] = mapped_column(Float, index=True)
    started_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    finished_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    env_steps: Mapped[int] = mapped_column(Integer, default=0)
    restarts: Mapped[int] = mapped_column(Integer, default=0)
    result: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    cancel_requested: Mapped[int] = mapped_column(Integer, default=0)

    def mcap_files(self) -> list[Path]:
        """The job's MCAP logs, in the recorder's (time) order."""
        return sorted((Path(self.run_dir) / "logs").glob("*.mcap"))


class Dataset(Base):
    __tablename__ = "datasets"

    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    task: Mapped[str] = mapped_column(String(64))
    path: Mapped[str] = mapped_column(Text)
    created_at: Mapped[float] = mapped_column(Float)
    stats: Mapped[dict] = mapped_column(JSON)


def _sqlite_pragmas(engine: Engine) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn, _record):
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA synchronous=NORMAL")
        cur.execute("PRAGMA busy_timeout=5000")
        cur.close()


def migrate(url: str) -> None:
    """Upgrade the database at ``url`` to the newest Alembic revision."""
    from alembic import command
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    command.upgrade(cfg, "head")


class Store:
    def __init__(self, url: str):
        self.url = url
        kw = {"connect_args": {"check_same_thread": False}} if url.startswith("sqlite") else {}
        self.engine = create_engine(url, pool_pre_ping=True, **kw)
        if url.startswith("sqlite"):
            _sqlite_pragmas(self.engine)
        self._sessions = sessionmaker(self.engine, expire_on_commit=False)

    @contextmanager
    def session(self) -> Iterator[Session]:
        with self._sessions() as s, s.begin():
            yield s

    # -- jobs ---------------------------------------------------------------------------
    def add_job(self, job_id: str, spec: dict, run_dir: str) -> Job:
        job = Job(
            id=job_id, state=JobState.queued, spec=spec, run_dir=run_dir, created_at=time.time()
        )
        with self.session() as s:
            s.add(job)
        return job

    def get_job(self, job_id: str) -> Job | None:
        with self.session() as s:
            return s.get(Job, job_id)

    def list_jobs(
        self, state: str | None = None, offset: int = 0, limit: int = 50
    ) -> tuple[list[Job], int]:
        from sqlalchemy import func

        with self.session() as s:
            q = select(Job)
            n = select(func.count()).select_from(Job)
            if state:
                q, n = q.where(Job.state == state), n.where(Job.state == state)
            rows = s.scalars(q.order_by(Job.created_at.desc()).offset(offset).limit(limit))
            return list(rows), s.scalar(n) or 0

    def update_job(self, job_id: str, **fields) -> Job | None:
        with self.session() as s:
            job = s.get(Job, job_id)
            if job is None:
                return None
            for k, v in fields.items():
                setattr(job, k, v)
            return job

    def delete_job(self, job_id: str) -> None:
        with self.session() as s:
            job = s.get(Job, job_id)
            if job is not None:
                s.delete(job)

    def jobs_in(self, states: set[JobState]) -> list[Job]:
        with self.session() as s:
            q = select(Job).where(Job.state.in_([str(x) for x in states]))
            return list(s.scalars(q.order_by(Job.created_at)))

    # -- datasets -----------------------------------------------------------------------
    def add_dataset(self, ds: Dataset) -> Dataset:
        with self.session() as s:
            s.add(ds)
        return ds

    def get_dataset(self, ds_id: str) -> Dataset | None:
        with self.session() as s:
            return s.get(Dataset, ds_id)

    def delete_dataset(self, ds_id: str) -> None:
        with self.session() as s:
            ds = s.get(Dataset, ds_id)
            if ds is not None:
                s.delete(ds)
                s.commit()

    def list_datasets(self) -> list[Dataset]:
        with self.session() as s:
            return list(s.scalars(select(Dataset).order_by(Dataset.created_at.desc())))

    def ping(self) -> bool:
        from sqlalchemy import text

        with self.engine.connect() as c:
            return c.execute(text("SELECT 1")).scalar() == 1

    def close(self) -> None:
        self.engine.dispose()


def open_store(url: str) -> Store:
    if url.startswith("sqlite:///"):
        Path(url.removeprefix("sqlite:///")).parent.mkdir(parents=True, exist_ok=True)
    migrate(url)
    return Store(url)
