"""Request and response models of the REST API (``/v1``)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from robot_io.tasks import TASKS


def _registered_task(v: str) -> str:
    if v not in TASKS:
        raise ValueError(f"unknown task {v!r}; registered: {sorted(TASKS)}")
    return v


class ExportIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    only: Literal["interventions", "successes"] | None = Field(
        None, description="Keep each run of human steps, or the episodes that succeeded."
    )
    name: str | None = None


class JobOut(BaseModel):
    id: str
    state: str
    reason: str | None
    spec: dict = Field(description="The job's JobConfig as submitted (the body of POST /v1/jobs).")
    created_at: float
    started_at: float | None
    finished_at: float | None
    env_steps: int
    restarts: int
    result: dict | None


class JobPage(BaseModel):
    items: list[JobOut]
    total: int
    offset: int
    limit: int


class DatasetIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    path: str = Field(description="LeRobot v3.0 dataset root on the server (copied in).")
    task: str = Field(json_schema_extra={"enum": sorted(TASKS)})
    name: str | None = None
    mapping: dict[str, str | list[str]] | None = Field(
        None,
        description="Task feature -> the dataset's feature name(s), concatenated in order, "
        'e.g. {"observation.state": ["observation.proprio", "observation.object"]}.',
    )

    _known_task = field_validator("task")(_registered_task)


class DatasetOut(BaseModel):
    id: str
    name: str
    task: str
    path: str
    created_at: float
    stats: dict


def job_out(job) -> JobOut:
    return JobOut(
        id=job.id, state=job.state, reason=job.reason, spec=job.spec, created_at=job.created_at,
        started_at=job.started_at, finished_at=job.finished_at, env_steps=job.env_steps,
        restarts=job.restarts, result=job.result,
    )  # fmt: skip


def dataset_out(ds) -> DatasetOut:
    return DatasetOut(
        id=ds.id, name=ds.name, task=ds.task, path=ds.path, created_at=ds.created_at,
        stats=ds.stats,
    )  # fmt: skip
