"""Request and response models of the REST API (``/v1``)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from robot_io.tasks import TASKS


def _registered_task(v: str) -> str:
    if v not in TASKS:
        raise ValueError(f"unknown task {v!r}; registered: {sorted(TASKS)}")
    return v


def _builds(build, name: str, v: dict) -> dict:
    """``v`` if ``build(v)`` accepts its fields; a validation error naming them otherwise."""
    try:
        build(v)
    except TypeError as e:
        raise ValueError(f"not a {name}: {e}") from None
    return v


class EvalSchedule(BaseModel):
    model_config = ConfigDict(extra="forbid")
    every: int = Field(2_500, ge=0, description="Env steps between evaluations (0: none).")
    episodes: int = Field(20, ge=0, description="Episodes per periodic evaluation.")
    final_episodes: int = Field(50, ge=0, description="Episodes of the final evaluation.")


class LearnerSpec(BaseModel):
    """SAC learner configuration: any field of ``SACConfig`` under ``sac`` and of
    ``TrainConfig`` under ``train``; omitted fields keep their documented defaults."""

    model_config = ConfigDict(extra="forbid")
    algo: Literal["sac"] = "sac"
    sac: dict[str, Any] = Field(default_factory=dict)
    train: dict[str, Any] = Field(default_factory=dict)

    @field_validator("sac")
    @classmethod
    def _sac_fields(cls, v: dict) -> dict:
        from learners.sac import SACConfig

        return _builds(SACConfig.from_dict, "SACConfig", v)

    @field_validator("train")
    @classmethod
    def _train_fields(cls, v: dict) -> dict:
        from dataclasses import fields

        from learners.trainer import TrainConfig

        allowed = {f.name for f in fields(TrainConfig)} - {"task", "demos", "warm_start", "steps", "seed", "sac", "bc", "algo", "eval_every", "eval_episodes", "final_eval_episodes"}  # fmt: skip
        unknown = set(v) - allowed
        if unknown:
            raise ValueError(
                f"unknown TrainConfig fields {sorted(unknown)}; allowed: {sorted(allowed)}"
            )
        return v


class JobSpecIn(BaseModel):
    """What a user submits to ``POST /v1/jobs``."""

    model_config = ConfigDict(extra="forbid")
    task: str = Field("lift", description="Registered task name (GET /v1/tasks).")
    learner: LearnerSpec = Field(default_factory=LearnerSpec)
    datasets: list[str] = Field(
        default_factory=list, description="Dataset ids for the demo buffer."
    )
    warm_start: list[str] = Field(
        default_factory=list,
        description="Ids of earlier jobs of the same task whose recorded transitions (their "
        "MCAP logs) fill the buffers before training.",
    )
    steps: int = Field(30_000, ge=1, le=10_000_000, description="Env-step budget per actor.")
    eval: EvalSchedule = Field(default_factory=EvalSchedule)
    interventions: Literal["none", "scripted"] = Field(
        "none",
        description="'scripted': a simulated human (the task's scripted expert) takes over when "
        "the policy fails. A person's teleop client can take over any job.",
    )
    human: dict[str, Any] = Field(
        default_factory=dict,
        description="Simulated-human settings (HumanConfig fields: patience, takeover_steps, "
        "budget, budget_decay, ...); omitted fields keep their defaults.",
    )
    camera_hz: float = Field(
        0.0, ge=0, le=10,
        description="Camera frames/s from each robot, for the teleop page and the log "
        "(0: off; rendering costs tens of ms per frame on a CPU).",
    )  # fmt: skip
    link: Literal["client", "peer"] = Field(
        "peer",
        description="'peer': robots and actors open zenoh peer sessions and talk directly, one "
        "hop instead of two through the service's router, when it is on the same machine. "
        "'client': everything goes through the router.",
    )
    cpu_latency_us: int | None = Field(
        0, ge=0, le=1_000_000,
        description="CPU wake-up latency (us) the robot and actor processes ask the kernel for "
        "(Linux PM QoS, /dev/cpu_dma_latency): 0 keeps idle CPUs polling, so the lockstep "
        "loop does not slow down after each wait; null makes no request.",
    )  # fmt: skip
    cpu_placement: Literal["auto", "isolate", "none"] = Field(
        "auto",
        description="'isolate': each robot's control loop runs alone on a core of its own and "
        "the job's other threads share the rest, where the machine has robots + 1 cores (one "
        "job at a time; the job's events say where it ran). 'auto': the same where it has "
        "robots + 2, so the learner keeps more than one core. 'none': the scheduler places "
        "every thread.",
    )
    num_actors: int = Field(1, ge=1, le=1, description="Actors (and robots); one for now.")
    seed: int = Field(0, ge=0)
    pacing: Literal["lockstep", "realtime"] = "lockstep"
    reward: Literal["sparse", "dense"] = "sparse"

    _known_task = field_validator("task")(_registered_task)

    @field_validator("human")
    @classmethod
    def _human_fields(cls, v: dict) -> dict:
        from robot_io.human import HumanConfig

        return _builds(lambda d: HumanConfig(**d), "HumanConfig", v)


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
    spec: dict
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
    task: str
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
