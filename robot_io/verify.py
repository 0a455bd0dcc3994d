"""``hilserve logs verify``: is a log a faithful record? Re-simulate every recorded episode.

For each robot episode in the log (its ``robot/<i>/obs`` messages), the task is reset with the
recorded seed and the actions the robot reported executing (``Observation.action``) are
stepped in order; the largest absolute difference between the simulated and the recorded
observation vectors, and any disagreement of reward, success and termination, is reported per
episode. A lockstep run on the same MuJoCo/robosuite build gives zero up to float32 rounding;
a large deviation means the log misses messages, was recorded on a different build or model,
or the robot was not the simulator this code builds.

Episodes are independent (each starts from its recorded seed), so ``workers`` > 1 checks them
in that many processes, each with its own simulator; ``progress(done, total)`` is called
with the env steps checked so far as each episode finishes.
"""

from __future__ import annotations

import multiprocessing as mp
from collections import defaultdict
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from itertools import pairwise

import numpy as np

from robot_io.logs import LogFiles, spec_setting
from robot_io.messages import DecodeError, Observation, decode


@dataclass
class EpisodeCheck:
    robot: int
    episode: int
    seed: int | None
    steps: int
    max_obs_dev: float | None
    """Largest |simulated - recorded| over every observation element and step."""
    worst_step: int | None
    flag_mismatches: int
    """Steps whose reward, success or terminated/truncated flags differ."""
    problem: str | None = None
    """Why (part of) the episode could not be checked: no seed, a gap in the steps."""


@dataclass
class VerifyReport:
    files: list[str]
    task: str
    episodes: list[EpisodeCheck] = field(default_factory=list)
    truncated: bool = False
    undecodable: int = 0

    @property
    def max_dev(self) -> float | None:
        devs = [e.max_obs_dev for e in self.episodes if e.max_obs_dev is not None]
        return max(devs) if devs else None


def _episodes(paths, report: VerifyReport) -> tuple[dict, dict]:
    """Observations by (robot, episode), in step order; and the job spec from the metadata."""
    eps: dict[tuple[int, int], dict[int, Observation]] = defaultdict(dict)
    logs = LogFiles(paths)
    for m in logs:
        if not m.topic.endswith("/obs") or "/robot/" not in m.topic:
            continue
        try:
            o = decode(Observation, m.data)
        except DecodeError:
            report.undecodable += 1
            continue
        eps[(o.robot, o.episode)][o.step] = o  # a re-sent step keeps its last copy
    report.truncated = bool(logs.truncated)
    return {k: [v[s] for s in sorted(v)] for k, v in sorted(eps.items())}, logs.job_spec or {}


def verify_logs(
    paths,
    task: str | None = None,
    reward: str | None = None,
    workers: int = 1,
    progress: Callable[[int, int], None] | None = None,
) -> VerifyReport:
    """Re-simulate every episode of the logs ``paths`` (one job's files); ``task`` and
    ``reward`` default to the job spec stored in the log's metadata. ``workers`` processes
    check episodes side by side; the report lists them in (robot, episode) order either way."""
    report = VerifyReport(files=[str(p) for p in paths], task=task or "")
    episodes, job_spec = _episodes(paths, report)
    report.task = report.task or spec_setting(job_spec, "task", "")
    if not report.task:
        raise ValueError("the log names no task (no job spec in its metadata): pass a task")
    reward = reward or spec_setting(job_spec, "reward", "sparse")
    total, done = sum(len(o) for o in episodes.values()), 0
    checks: dict[tuple[int, int], EpisodeCheck] = {}
    if progress:
        progress(0, total)
    if workers <= 1 or len(episodes) < 2:
        from robot_io.tasks import make_env

        env = make_env(report.task, reward=reward)
        try:
            for key, obs in episodes.items():
                checks[key] = _check(env, *key, obs)
                done += len(obs)
                if progress:
                    progress(done, total)
        finally:
            env.close()
    else:
        ctx = mp.get_context("spawn")  # no fork: the caller may hold zenoh sessions, threads
        n = min(workers, len(episodes))
        with ProcessPoolExecutor(
            n, ctx, initializer=_init_worker, initargs=(report.task, reward)
        ) as ex:
            futs = {ex.submit(_check_in_worker, *key, obs): (key, len(obs))
                    for key, obs in episodes.items()}  # fmt: skip
            for f in as_completed(futs):
                key, steps = futs[f]
                checks[key] = f.result()
                done += steps
                if progress:
                    progress(done, total)
    report.episodes = [checks[k] for k in episodes]
    return report


_ENV = None
"""A worker process's simulator for :func:`_check` (the caller's own process keeps none)."""


def _init_worker(task: str, reward: str) -> None:
    global _ENV
    from robot_io.tasks import make_env

    _ENV = make_env(task, reward=reward)


def _check_in_worker(robot: int, episode: int, obs: list[Observation]) -> EpisodeCheck:
    return _check(_ENV, robot, episode, obs)


def _check(env, robot: int, episode: int, obs: list[Observation]) -> EpisodeCheck:
    first = obs[0]
    if first.step != 0 or first.seed is None:
        why = "no reset observation (step 0) in the log" if first.step != 0 else "no seed"
        return EpisodeCheck(robot, episode, first.seed, len(obs), None, None, 0, why)
    sim = env.reset(seed=first.seed)
    dev, worst, flags = float(np.max(np.abs(sim - first.obs_array()))), 0, 0
    problem = None
    for prev, o in pairwise(obs):
        if o.step != prev.step + 1:
            problem = f"steps {prev.step + 1}..{o.step - 1} are missing; checked up to {prev.step}"
            break
        if o.action is None:
            problem = f"step {o.step} has no executed action"
            break
        r = env.step(np.asarray(o.action, dtype=np.float32))
        d = float(np.max(np.abs(r.obs - o.obs_array())))
        if d > dev:
            dev, worst = d, o.step
        flags += (
            abs(r.reward - o.reward) > 1e-5
            or r.success != o.success
            or r.terminated != o.terminated
            or r.truncated != o.truncated
        )
    return EpisodeCheck(robot, episode, first.seed, len(obs) - 1, dev, worst, flags, problem)
