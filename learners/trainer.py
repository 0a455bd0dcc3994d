"""The single-process trainer (``hilserve train``): the learner core plus an env loop in the
same process.

It is the reference loop of the learning benchmarks: the same :class:`LearnerCore` as the
zenoh learner, fed one transition per env step; the same evaluation schedule and summary as
the actor (:mod:`learners.evaluation`), on an env of its own.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from learners.config import ONPOLICY_JOBS, JobConfig
from learners.core import JobCore, LearnerCore
from learners.evaluation import EvalSchedule, evaluate
from learners.inference import fast_policy
from learners.metrics import MetricsLog
from learners.onpolicy.core import OnPolicyCore
from learners.plots import plot_learning_curve
from robot_io.tasks import make_env, train_seed_base
from robot_io.transitions import Transitions

TRAIN_LOG_EVERY = 250
"""Env steps between two logged ``train`` rows (SAC); BC logs every 100 gradient steps."""


class _Progress:
    def __init__(self, total: int, desc: str, enabled: bool):
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=desc, unit="step", dynamic_ncols=True)

    def update(self, n: int = 1, **postfix) -> None:
        if self.bar is not None:
            self.bar.update(n)
            if postfix:
                self.bar.set_postfix(postfix, refresh=False)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def train(cfg: JobConfig, out_dir: str | Path, progress: bool = True) -> dict:
    """Run one job in this process; returns its summary. Leaves in ``out_dir``: ``job.json``,
    ``metrics.jsonl``, ``learning_curve.png``, ``checkpoints/``, ``policy/``,
    ``policy_best/`` and ``summary.json``."""
    torch.set_num_threads(1)  # 2 threads ran 8-70x slower beside a busy env (2-core machine)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg.save(out / "job.json")
    log = MetricsLog(out / "metrics.jsonl")
    onpolicy = cfg.learner.algo in ONPOLICY_JOBS
    core = (OnPolicyCore if onpolicy else LearnerCore)(cfg, out, resume=False)
    eval_env = make_env(core.spec, reward=cfg.reward, terminate_on_success=True)
    t0 = time.time()
    try:
        loop = _onpolicy_loop if onpolicy else _sac_loop if core.is_sac else _bc_loop
        timers = loop(core, eval_env, log, t0, progress)
    finally:
        log.close()
        eval_env.close()
    core.checkpoint()
    core.export()
    plot_learning_curve(
        out / "metrics.jsonl", out / "learning_curve.png", title=f"{cfg.learner.algo} on {cfg.task}"
    )
    summary = {**core.summary(), "wall_s": time.time() - t0, **timers}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _evaluate(core: JobCore, env, log: MetricsLog, t0: float, episodes: int, timers: dict):
    t = time.time()
    res = evaluate(core.actor, env, episodes)
    timers["eval_s"] += time.time() - t
    row = log.write("eval", core.step, wall_s=time.time() - t0, **res.to_dict(), **timers)
    core.record_eval(row, actor=core.actor)


def _after_step(core: JobCore, eval_env, log, t0, timers, schedule, step: int) -> float:
    """The evaluation due after env step ``step`` (the final one at the end of the budget)
    and a checkpoint when one is due; the last evaluation's success rate out."""
    cfg = core.cfg
    if step >= cfg.steps:
        if cfg.eval.final_episodes:
            _evaluate(core, eval_env, log, t0, cfg.eval.final_episodes, timers)
    elif schedule.due(step):
        _evaluate(core, eval_env, log, t0, cfg.eval.episodes, timers)
    if core.checkpoint_due() and step < cfg.steps:
        core.checkpoint()
    return core.evals[-1]["success_rate"] if core.evals else float("nan")


def _bc_loop(core: LearnerCore, eval_env, log: MetricsLog, t0: float, progress: bool) -> dict:
    cfg = core.cfg
    timers = {"eval_s": 0.0}
    schedule = EvalSchedule(cfg.eval.every, cfg.eval.episodes, cfg.steps)
    bar = _Progress(cfg.steps, f"bc {cfg.task}", progress)
    while core.due() > 0:
        stats = core.update()
        bar.update(1, loss=f"{stats['bc_loss']:.4f}")
        if core.updates % 100 == 0:
            log.write("train", core.step, **stats)
        if core.updates == cfg.steps:
            _evaluate(core, eval_env, log, t0, cfg.eval.final_episodes, timers)
        elif schedule.due(core.step):
            _evaluate(core, eval_env, log, t0, cfg.eval.episodes, timers)
    bar.close()
    return timers


def training_policy(core: LearnerCore, rng: np.random.Generator):
    """What collects SAC's training data: the actor's own sample (torch's RNG), or with
    ``explore_std`` its numpy form at that fixed std, drawing from ``rng`` (views of the
    module: updates show)."""
    if core.lc.explore_std is None:
        return core.actor
    return fast_policy(core.actor, rng, core.lc.explore_std)


def _sac_loop(core: LearnerCore, eval_env, log: MetricsLog, t0: float, progress: bool) -> dict:
    cfg, spec = core.cfg, core.spec
    timers = {"env_s": 0.0, "update_s": 0.0, "eval_s": 0.0, "pretrain_s": 0.0}
    t = time.time()
    core.pretrain(log=lambda i, stats: log.write("pretrain", 0, update=i, **stats))
    timers["pretrain_s"] = time.time() - t
    schedule = EvalSchedule(cfg.eval.every, cfg.eval.episodes, cfg.steps)
    if schedule.at_start:
        _evaluate(core, eval_env, log, t0, cfg.eval.episodes, timers)

    env = make_env(spec, reward=cfg.reward, terminate_on_success=True)
    rng = np.random.default_rng(cfg.seed)
    policy = training_policy(core, rng)
    bar = _Progress(cfg.steps, f"sac {spec.name}", progress)
    episode, ep_seed = 0, train_seed_base(cfg.seed)
    obs = env.reset(seed=ep_seed)
    ep_ret = 0.0
    for step in range(1, cfg.steps + 1):
        t = time.time()
        if step <= core.lc.random_steps:
            action = rng.uniform(spec.action_low, spec.action_high, spec.action_dim)
        else:
            action = policy.act(obs, deterministic=False)
        r = env.step(action)
        core.add(Transitions.one(obs, action, r.reward, r.obs, r.terminated, False, episode))
        ep_ret += r.reward
        obs = r.obs
        if r.terminated or r.truncated:
            log.write("episode", step, episode=episode, ret=ep_ret, length=env.t, success=r.success)
            episode += 1
            ep_ret = 0.0
            obs = env.reset(seed=ep_seed + episode)
        timers["env_s"] += time.time() - t
        t = time.time()
        for _ in range(core.due()):
            stats = core.update(metrics=step % TRAIN_LOG_EVERY == 0)
            if stats is not None:
                log.write("train", step, **stats)
        timers["update_s"] += time.time() - t
        last = _after_step(core, eval_env, log, t0, timers, schedule, step)
        bar.update(1, success=f"{last:.2f}", ep=episode)
    bar.close()
    env.close()
    return timers


def _onpolicy_loop(core: OnPolicyCore, eval_env, log, t0: float, progress: bool) -> dict:
    """PPO, A2C: ``n_envs`` envs (the job's robots) stepped in turn, each step handed to the core
    as a transition, as the actors' arrive over the link; an update once the core holds
    ``n_steps x n_envs`` steps, and a last one on what remains at the end of the budget."""
    cfg, spec, n = core.cfg, core.spec, core.lc.n_envs
    timers = {"env_s": 0.0, "update_s": 0.0, "eval_s": 0.0, "pretrain_s": 0.0}
    t = time.time()
    core.pretrain(log=lambda i, stats: log.write("pretrain", 0, update=i, **stats))
    timers["pretrain_s"] = time.time() - t
    schedule = EvalSchedule(cfg.eval.every, cfg.eval.episodes, cfg.steps)
    if schedule.at_start:
        _evaluate(core, eval_env, log, t0, cfg.eval.episodes, timers)
    envs = [make_env(spec, reward=cfg.reward, terminate_on_success=True) for _ in range(n)]
    policy = fast_policy(core.actor, np.random.default_rng(cfg.seed))  # views: updates show
    seeds = [train_seed_base(cfg.seed, i) for i in range(n)]
    obs = [env.reset(seed=seeds[i]) for i, env in enumerate(envs)]
    ep, ret, taken = [0] * n, [0.0] * n, [0] * n
    bar = _Progress(cfg.steps, f"{cfg.learner.algo} {spec.name}", progress)
    step = 0
    while step < cfg.steps:
        t = time.time()
        todo = envs[: cfg.steps - step]
        for i, env in enumerate(todo):
            u, action = policy.sample(obs[i])
            r = env.step(action)
            end = r.terminated or r.truncated
            core.seen(i, [r.reward], [end])
            core.add(i, obs=obs[i][None], u=u[None], reward=[r.reward], terminated=[r.terminated],
                     truncated=[r.truncated], next_obs=r.obs[None], index=[taken[i]])  # fmt: skip
            step, taken[i], ret[i], obs[i] = step + 1, taken[i] + 1, ret[i] + r.reward, r.obs
            if end:
                log.write("episode", step, episode=ep[i], robot=i, ret=ret[i], length=env.t,
                          success=r.success)  # fmt: skip
                ep[i], ret[i] = ep[i] + 1, 0.0
                obs[i] = env.reset(seed=seeds[i] + ep[i])
        timers["env_s"] += time.time() - t
        if core.full or step >= cfg.steps:
            t = time.time()
            stats = core.update()
            timers["update_s"] += time.time() - t
            if stats is not None:
                log.write("train", step, updates=core.updates, **stats)
        last = _after_step(core, eval_env, log, t0, timers, schedule, step)
        bar.update(len(todo), success=f"{last:.2f}", updates=core.updates)
    bar.close()
    for env in envs:
        env.close()
    return timers
