"""Evaluation, written once: when it is due, what an evaluation reports, and how its rows
are read. The single-process trainer runs its episodes on an env in its own process
(:func:`env_episode`); the actor runs them on a robot over the link. Both summarise them with
:func:`summarize` on the same fixed seeds (``EVAL_SEED_BASE`` up) and follow the same
:class:`EvalSchedule`."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from robot_io.tasks import EVAL_SEED_BASE, TaskEnv


@dataclass
class Episode:
    """One finished episode: its return, length in steps and whether it succeeded."""

    ret: float
    length: int
    success: bool


@dataclass
class EvalResult:
    success_rate: float
    mean_return: float
    mean_length: float
    cycle_time_s: float | None
    """Mean seconds to success over the successful episodes (None: no success)."""
    episodes: int

    def to_dict(self) -> dict:
        return asdict(self)


class EvalRow(BaseModel):
    """An evaluation as an actor reports it over the link (its metrics row's values): what
    the runner and the learner believe before they record it or export a policy for it."""

    model_config = ConfigDict(extra="allow", allow_inf_nan=False)

    success_rate: float = Field(ge=0, le=1)
    mean_return: float
    mean_length: float = Field(ge=0, le=1_000_000)
    cycle_time_s: float | None = Field(None, ge=0)
    episodes: int = Field(ge=1, le=100_000)
    policy_version: int = Field(ge=0)

    @classmethod
    def check(cls, values: dict) -> EvalRow | None:
        """The row, or None when its values are not a believable evaluation."""
        try:
            return cls.model_validate(values)
        except ValidationError:
            return None


def summarize(episodes: list[Episode], control_freq: float) -> EvalResult:
    """An evaluation's figures from its episodes."""
    ok = [e for e in episodes if e.success]
    return EvalResult(
        success_rate=len(ok) / len(episodes),
        mean_return=float(np.mean([e.ret for e in episodes])),
        mean_length=float(np.mean([e.length for e in episodes])),
        cycle_time_s=float(np.mean([e.length for e in ok])) / control_freq if ok else None,
        episodes=len(episodes),
    )


def evaluate_episodes(
    run: Callable[[int], Episode], episodes: int, control_freq: float, seed_base=EVAL_SEED_BASE
) -> EvalResult:
    """``run(seed)`` for ``episodes`` fixed seeds from ``seed_base``, summarised."""
    return summarize([run(seed_base + k) for k in range(episodes)], control_freq)


def env_episode(env: TaskEnv, act: Callable, seed: int) -> Episode:
    """One deterministic episode on an env in this process: ``act(obs)`` until the episode
    ends (success terminates it, the horizon truncates it)."""
    obs = env.reset(seed=seed)
    ret = 0.0
    while True:
        r = env.step(act(obs))
        ret += r.reward
        obs = r.obs
        if r.terminated or r.truncated:
            return Episode(ret, env.t, r.success)


def evaluate(actor, env: TaskEnv, episodes: int, seed_base: int = EVAL_SEED_BASE) -> EvalResult:
    """The deterministic policy (tanh of the mean) of ``actor`` on ``episodes`` fixed seeds."""
    return evaluate_episodes(
        lambda seed: env_episode(env, actor.act, seed), episodes, env.spec.control_freq, seed_base
    )


class EvalSchedule:
    """When periodic evaluations are due: at step 0 (when ``episodes`` > 0), then at the
    first check at or past each multiple of ``every`` env steps before the end of the budget
    (the trainer checks every step; the actor at episode ends, so its evaluations land a few
    steps past each multiple). The final evaluation, with its own episode count, is the
    caller's, once the budget is spent."""

    def __init__(self, every: int, episodes: int, steps: int):
        self.every, self.episodes, self.steps = every, episodes, steps
        self.next = every if every else None

    @property
    def at_start(self) -> bool:
        return self.episodes > 0

    def due(self, step: int) -> bool:
        """Whether a periodic evaluation is due at ``step``; the schedule moves past it."""
        if self.next is None or not self.episodes or step < self.next or step >= self.steps:
            return False
        while self.next <= step:
            self.next += self.every
        return True


def steps_to_threshold(evals: list[dict], threshold: float) -> int | None:
    """First evaluated env step whose success rate reaches ``threshold``."""
    for e in evals:
        if e["success_rate"] >= threshold:
            return e["step"]
    return None
