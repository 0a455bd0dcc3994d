"""The one configuration of a job: :class:`JobConfig`.

The same model is the body of ``POST /v1/jobs``, the ``job.json`` of a run directory,
``hilserve run --config`` and ``hilserve train --config``; command-line options set its
fields. Every level refuses unknown keys (a misspelt key is refused by its path, as pydantic
reports it: ``learner.hiden``), and every field is typed, bounded where it costs time or
disk, and documented where it is declared, with the origin of its default. The learner's
configuration is the algorithm's own model, chosen by ``learner.algo``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Literal

from pydantic import (
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    ValidationError,
    ValidationInfo,
    field_validator,
)

from demos.human import HumanConfig
from learners.bc import BCConfig
from learners.onpolicy.configs import RobotA2CConfig, RobotPPOConfig
from learners.sac import SACConfig
from robot_io.cpus import PLACEMENTS
from robot_io.safety import SafetyConfig
from robot_io.strict import Config
from robot_io.tasks import TASKS, UnknownTaskError, get_task


def _algo(v) -> str:
    return v.get("algo", "sac") if isinstance(v, dict) else getattr(v, "algo", "sac")


MAX_ROBOTS = 8
"""The most robots (each with its actor) one job may have."""

ALGOS = ("sac", "bc", "ppo", "a2c")
"""The learners a job can name in ``learner.algo``."""
ONPOLICY_JOBS = ("ppo", "a2c")
"""The on-policy ones: one rollout per policy version (:mod:`learners.onpolicy`)."""

JOB_TASKS = sorted(name for name, spec in TASKS.items() if not spec.discrete)
"""The tasks a job can name: those with continuous actions."""

LearnerConfig = Annotated[
    Annotated[SACConfig, Tag("sac")]
    | Annotated[BCConfig, Tag("bc")]
    | Annotated[RobotPPOConfig, Tag("ppo")]
    | Annotated[RobotA2CConfig, Tag("a2c")],
    Discriminator(_algo),
]
"""The learner of a job, by ``algo`` (``sac`` when it is left out): ``sac``
(:class:`SACConfig`), ``bc`` (:class:`BCConfig`), ``ppo``
(:class:`~learners.onpolicy.configs.RobotPPOConfig`) or ``a2c``
(:class:`~learners.onpolicy.configs.RobotA2CConfig`). The rest of the on-policy family
(:mod:`learners.onpolicy`) runs on the gymnasium tasks only, for now."""


class ActorConfig(Config):
    """How a job's actors drive their robots (``"actor"``); the task, budget, seed and
    evaluation schedule are the job's own."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True)

    batch_size: int = Field(64, ge=1, le=4096)
    """Transitions per batch sent to the learner (also flushed at each episode end)."""
    wait_for_policy: bool = True
    """Wait for the learner's first weights (after its demo pre-training) before acting.
    False: random actions until weights arrive (a teleop-only session needs no learner)."""
    policy_timeout_s: float = Field(600.0, gt=0, le=86_400)
    """How long to wait for the learner's first weights (pre-training included)."""
    step_timeout_s: float = Field(10.0, gt=0, le=3600)
    """How long to wait for the robot's observation of a step, or its reply to a reset."""
    robot_wait_s: float = Field(120.0, gt=0, le=86_400)
    """How long an actor's resets wait for its robot until it has answered one: a robot
    started beside it (a robot joining from another machine starts both at once) imports
    its simulator and builds its model first, 5-20 s here under load. Later resets wait
    ``step_timeout_s``."""
    final_sync_timeout_s: float = Field(300.0, ge=0, le=86_400)
    """How long the final evaluation waits for weights that cover every transition sent."""
    max_update_lag: int | None = Field(1_000, ge=0, le=10_000_000)
    """Updates the learner may owe (its UTD ratio's debt, in its newest weights) before an
    actor waits at the end of an episode for it to catch up; None: never wait. Robots that
    collect faster than the learner trains (several on one CPU) would otherwise feed it
    data of ever older policies, and it would train on long after they stopped: with 2
    robots on 2 cores the final lift policy fell from 95% to 64% over that tail
    (docs/BENCHMARKS.md, "Several robots"). A robot waits between episodes, as at a
    reset."""
    teleop_hold_timeout_s: float = Field(0.3, gt=0, le=60)
    """A teleop client silent this long while intervening hands control back to the policy."""
    safety: SafetyConfig = Field(default_factory=SafetyConfig)
    """The safety layer every command passes (policy, human, evaluation)."""


class EvalConfig(Config):
    """Deterministic evaluations on fixed seeds disjoint from the training seeds."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True)

    every: int = Field(2_500, ge=0, le=10_000_000)
    """Env steps (BC: gradient steps) between evaluations; 0: only the final one."""
    episodes: int = Field(20, ge=0, le=1_000)
    """Episodes of each periodic evaluation (and of the one at step 0); 0: none."""
    final_episodes: int = Field(50, ge=0, le=1_000)
    """Episodes of the final evaluation. 50, as the HIL-SERL paper's success rates."""


class JobConfig(Config):
    """One training job: its task, learner, data, budget, evaluation, humans and link."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True)

    task: str = Field("lift", json_schema_extra={"enum": JOB_TASKS})
    """Registered task name (``hilserve tasks``, ``GET /v1/tasks``) with continuous actions
    (SAC and BC act in a box; the discrete gymnasium tasks are the on-policy trainer's)."""
    learner: LearnerConfig = Field(default_factory=SACConfig)
    """The learning algorithm and its settings, chosen by ``algo``."""
    datasets: list[str] = Field(default_factory=list, max_length=64, validate_default=True)
    """Demonstrations for the offline buffer: dataset ids on the service (``POST
    /v1/datasets`` first), dataset directories for ``hilserve run`` and ``train``."""
    warm_start: list[str] = Field(default_factory=list, max_length=64)
    """Earlier jobs of the same task whose recorded transitions fill the buffers before
    training: job ids on the service, MCAP files for ``hilserve run``."""
    steps: int = Field(30_000, ge=1, le=10_000_000)
    """Env-step budget of the job's training episodes, every robot's steps counted (BC:
    gradient steps). With several robots each stops once the learner holds the budget's
    transitions, so the job may run over by a few batches per robot."""
    seed: int = Field(0, ge=0, le=2**31 - 1)
    """Seeds torch, the buffers and the training episodes."""
    reward: Literal["sparse", "dense"] = "sparse"
    """``sparse``: 1 on success, with termination on success (HIL-SERL); ``dense``:
    robosuite's staged reward."""
    eval: EvalConfig = Field(default_factory=EvalConfig)
    """When and how long the policy is evaluated."""
    interventions: Literal["none", "scripted"] = "none"
    """``scripted``: a simulated human (the task's scripted expert) supervises each robot and
    takes over when the policy fails (robosuite tasks). A person's teleop client can take over any job."""
    human: HumanConfig = Field(default_factory=HumanConfig)
    """The simulated human's settings (``interventions: scripted``)."""
    actor: ActorConfig = Field(default_factory=ActorConfig)
    """How the actors drive their robots, with the safety layer."""
    num_actors: int = Field(1, ge=1, le=MAX_ROBOTS, validate_default=True)
    """Robots, each with its actor (and simulated human): robot ``i`` has its own seeds,
    episode numbering and restart budget, and the learner accounts for each."""
    local_robots: int | None = Field(None, ge=0, le=MAX_ROBOTS)
    """How many of the robots (``0 .. local_robots - 1``) the job starts on its own machine;
    the others join from elsewhere with the job's credentials (``hilserve robot`` and
    ``hilserve actor --connect``; README, "Robots on other machines"). None: all of them."""
    pacing: Literal["lockstep", "realtime"] = "lockstep"
    """``lockstep``: the robot steps when a command arrives (fast training); ``realtime``:
    it free-runs at the task's control frequency, as a real arm (human teleop)."""
    camera_hz: float = Field(0.0, ge=0, le=10)
    """Camera frames/s from each robot, for the teleop page and the log (0: off; rendering
    costs tens of ms per frame on a CPU)."""
    link: Literal["client", "peer"] = "client"
    """``client``: every message goes through the job's router and its access rules.
    ``peer``: robots and actors on the router's machine open zenoh peer sessions and talk
    directly, one hop instead of two, with authentication but not the router's rules
    between them (docs/architecture.md, security)."""
    publish_every: int = Field(50, ge=1, le=1_000_000)
    """Learner updates between published weights (also whenever it runs out of data)."""
    checkpoint_every: int = Field(10_000, ge=100, le=10_000_000)
    """Env steps (BC: gradient steps) between checkpoints; a final one is always written."""
    checkpoints_kept: int = Field(2, ge=1, le=1_000)
    """Checkpoints kept in ``checkpoints/`` (the newest; each holds both replay buffers).
    ``policy_best/`` is kept apart, whatever this says."""
    flush_every_s: float = Field(2.0, gt=0, le=600)
    """The MCAP recorder closes its open chunk this often: at most this much of the log is
    lost to a ``kill -9``."""
    cpu_latency_us: int | None = Field(0, ge=0, le=1_000_000)
    """CPU wake-up latency (us) the robot and actor processes ask the kernel for (Linux PM
    QoS, /dev/cpu_dma_latency): 0 keeps idle CPUs polling, so the lockstep loop does not
    slow down after each wait; null makes no request."""
    cpu_placement: Literal[PLACEMENTS] = "auto"  # type: ignore[valid-type]
    """``isolate``: each robot's control loop runs alone on a core of its own and the job's
    other threads share the rest, where the machine has robots + 1 cores. ``auto``: the same
    where it has robots + 2, so the learner keeps more than one core. ``none``: the
    scheduler places every thread."""

    @field_validator("task")
    @classmethod
    def _registered(cls, v: str) -> str:
        """A registered task with continuous actions, or ``gym:<id>``: any gymnasium env
        with a Box action space that can be made here (its spec read off the env)."""
        if v.startswith("gym:"):
            try:
                spec = get_task(v)
            except UnknownTaskError as e:
                raise ValueError(str(e).strip("'\"")) from None
            if spec.discrete:
                raise ValueError(f"task {v!r} has discrete actions; a job acts in a box")
            return v
        if v in TASKS and v not in JOB_TASKS:
            raise ValueError(f"task {v!r} has discrete actions; a job's: {', '.join(JOB_TASKS)}")
        if v not in TASKS:
            raise ValueError(f"unknown task {v!r}; registered: {', '.join(JOB_TASKS)}, or "
                             "gym:<gymnasium env id>")  # fmt: skip
        return v

    @field_validator("learner")
    @classmethod
    def _gripper(cls, v, info: ValidationInfo):
        """A grasp critic drives the task's gripper: its last action."""
        task = info.data.get("task")
        if getattr(v, "gripper_critic", False) and task is not None:
            names = get_task(task).action_names
            if names[-1] != "gripper":
                raise ValueError(f"gripper_critic: task {task!r} has no gripper as its last "
                                 f"action (its actions: {', '.join(names)})")  # fmt: skip
        if getattr(v, "grasp_penalty", 0.0):
            if not v.gripper_critic:
                raise ValueError("grasp_penalty: it is the grasp critic's; set gripper_critic")
            if task is not None and get_task(task).gripper is None:
                raise ValueError(f"grasp_penalty: task {task!r} does not say where its "
                                 "gripper's state is in the observation (TaskSpec.gripper)")  # fmt: skip
        return v

    @field_validator("interventions")
    @classmethod
    def _supervisable(cls, v: str, info: ValidationInfo) -> str:
        task = info.data.get("task")
        if v == "scripted" and task is not None and get_task(task).backend != "robosuite":
            raise ValueError(
                f"the simulated human supervises robosuite tasks (it watches their end "
                f"effector and staged reward), not {task!r}"
            )
        return v

    @field_validator("datasets", "warm_start", "interventions", "num_actors", "pacing")
    @classmethod
    def _onpolicy(cls, v, info: ValidationInfo):
        """An on-policy learner learns from its own rollouts, one env per robot."""
        lc = info.data.get("learner")
        if (algo := getattr(lc, "algo", None)) not in ONPOLICY_JOBS:
            return v
        if info.field_name == "num_actors" and v != lc.n_envs:
            raise ValueError(f"{algo}'s envs are the job's robots: learner.n_envs is {lc.n_envs}")
        if info.field_name == "interventions" and v != "none":
            raise ValueError(f"{algo} learns from its own policy's steps only (no interventions)")
        if info.field_name == "pacing" and v == "realtime" and lc.rollout_wait == "step":
            raise ValueError("a realtime arm keeps moving while its actor waits for the next "
                             "version: set learner.rollout_wait to episode")  # fmt: skip
        if info.field_name == "warm_start" and v:
            raise ValueError(f"{algo} learns from its own rollouts only (no warm start)")
        uses = bool(lc.bc_init_steps) or lc.demo_bc_coef > 0
        if info.field_name == "datasets" and bool(v) != uses:
            raise ValueError(
                f"{algo} uses demos only for behaviour cloning: set learner.bc_init_steps "
                "or learner.demo_bc_coef with datasets" if v else
                "learner.bc_init_steps and learner.demo_bc_coef need demos to clone: add "
                "datasets"
            )  # fmt: skip
        return v

    @field_validator("local_robots")
    @classmethod
    def _local(cls, v: int | None, info: ValidationInfo) -> int | None:
        n = info.data.get("num_actors")
        if v is not None and n is not None and v > n:
            raise ValueError(f"{v} is more than the job's robots (num_actors {n})")
        return v

    @property
    def robots_here(self) -> int:
        """The robots the job starts on its own machine."""
        return self.num_actors if self.local_robots is None else self.local_robots

    @classmethod
    def load(cls, path: str | Path) -> JobConfig:
        """A ``job.json`` (or any ``--config`` file), with an error naming the file."""
        return parse_config(path)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.model_dump_json(indent=2))


class ConfigError(ValueError):
    """A configuration file or document that is not a valid :class:`JobConfig`; the message
    names every bad field by its path."""


def error_path(loc: tuple) -> str:
    """A validation error's location as a field path: ``learner.hiden`` (the learner's
    ``algo`` tag, which pydantic puts in the location, left out)."""
    parts = [str(p) for p in loc]
    if len(parts) > 1 and parts[0] == "learner" and parts[1] in ALGOS:
        del parts[1]
    return ".".join(parts) or "(top level)"


def describe_errors(e: ValidationError) -> str:
    """``field.path: message`` for each error of a validation failure."""
    return "; ".join(
        f"{error_path(err['loc'])}: "
        + ("unknown key" if err["type"] == "extra_forbidden" else err["msg"])
        for err in e.errors()
    )


def merged(base: dict, over: dict) -> dict:
    """``base`` with ``over`` laid on it, nested objects merged key by key (neither is
    changed)."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merged(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def with_overrides(cfg: JobConfig, over: dict) -> JobConfig:
    """``cfg`` with the fields of the (partial) JobConfig document ``over`` set over it;
    a bad key or value raises :class:`ConfigError` naming it."""
    try:
        return JobConfig.model_validate(merged(cfg.model_dump(mode="json"), over))
    except ValidationError as e:
        raise ConfigError(describe_errors(e)) from None


def parse_config(path: str | Path | None = None, **fields) -> JobConfig:
    """The :class:`JobConfig` of a JSON file (or defaults, with no file), with ``fields``
    (from command-line options: dotted names set nested fields, ``eval.every``) set over it.
    Raises :class:`ConfigError` naming the file and every bad field."""
    doc: dict = {}
    if path is not None:
        try:
            doc = json.loads(Path(path).read_text())
        except OSError as e:
            raise ConfigError(f"{path}: {e.strerror}") from None
        except json.JSONDecodeError as e:
            raise ConfigError(f"{path}: not JSON ({e})") from None
        if not isinstance(doc, dict):
            raise ConfigError(f"{path}: a JSON object is expected, not {type(doc).__name__}")
    for name, value in fields.items():
        *parents, leaf = name.split(".")
        d = doc
        for i, p in enumerate(parents):
            d = d.setdefault(p, {})
            if not isinstance(d, dict):
                where = ".".join(parents[: i + 1])
                raise ConfigError(f"{path}: {where}: an object is expected, not {d!r}")
        d[leaf] = value
    try:
        return JobConfig.model_validate(doc)
    except ValidationError as e:
        raise ConfigError(f"{path or 'options'}: {describe_errors(e)}") from None
