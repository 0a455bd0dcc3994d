"""Single-process trainer: one robosuite env and one learner in the same process.

``hilserve train`` wires these pieces together; the zenoh-linked actor/learner processes of
the next stage reuse :func:`evaluate`, the metrics log and the plots.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from demos.dataset import Transitions, load_transitions
from learners.bc import BC, BCConfig
from learners.buffer import MixedSampler, ReplayBuffer, SuccessReplay, add_transition
from learners.checkpoint import BestPolicy, export_actor, save_checkpoint
from learners.networks import TanhGaussianActor, obs_stats, set_obs_norm
from learners.sac import SAC, SACConfig
from robot_io.tasks import (
    EVAL_SEED_BASE,
    TaskEnv,
    get_task,
    import_robosuite,
    make_env,
    train_seed_base,
)


@dataclass
class TrainConfig:
    """What one training run does."""

    task: str = "lift"
    """Registered task name."""
    algo: Literal["sac", "bc"] = "sac"
    """``sac`` (online, with demos mixed in RLPD-style) or ``bc`` (offline on the demos)."""
    demos: list[str] = field(default_factory=list)
    """LeRobot dataset roots that seed the offline buffer."""
    warm_start: list[str] = field(default_factory=list)
    """MCAP logs of earlier jobs whose recorded transitions fill the buffers before training
    (the learner process; interventions also go to the offline buffer)."""
    steps: int = 30_000
    """Env-step budget (SAC) or gradient steps (BC)."""
    seed: int = 0
    """Seeds torch, the buffers and the episode seeds."""
    reward: Literal["sparse", "dense"] = "sparse"
    """Reward the learner sees. Sparse (success = 1) with termination on success, as HIL-SERL."""
    eval_every: int = 2_500
    """Env steps (SAC) or gradient steps (BC) between evaluations; 0 = only at the end."""
    eval_episodes: int = 20
    """Deterministic evaluation episodes, on fixed seeds disjoint from training seeds."""
    final_eval_episodes: int = 50
    """Episodes of the last evaluation."""
    random_steps: int = 0
    """Uniform-random actions before the policy acts. SB3: 100, CleanRL: 5,000; with demos the
    (pre-trained) policy already acts sensibly, so 0."""
    learning_starts: int = 256
    """Env steps before the first update (one batch of online data)."""
    pretrain_steps: int = 2_000
    """Offline updates on the demos before any env step: the critics learn TD on the demos
    while the actor is behaviour-cloned (the BC-initialised actor of IBRL, Hu et al. 2023).
    0 disables."""
    actor_warmup_steps: int = 1_500
    """Online env steps during which only the critics learn (the actor keeps its pre-trained
    weights), so Q is calibrated on the policy's own failures before the actor follows it
    (the warm-up of WSRL, Zhou et al. 2024). 0 disables."""
    success_bonus: float = 0.0
    """Added to the reward of the step that reaches success (online and in the demos). With
    dense rewards of at most 1 per step and termination on success, a bonus of at least
    1 / (1 - gamma) makes finishing worth more than collecting shaped reward forever."""
    success_to_offline: bool = False
    """Also append every successful training episode to the offline buffer (self-imitation,
    Oh et al. 2018): the BC term and the demo half of each batch then cover the policy's own
    successes, not only the demos."""
    obs_norm: bool = True
    """Standardise observations, in actor and critics alike, by the demos' per-feature mean
    and std (std floored at ``OBS_SCALE_FLOOR``), as LeRobot normalises state by its
    dataset's stats. Raw, lift's grasp features (gripper-to-cube offset, finger positions)
    are centimetres in a vector of unit-scale joint cosines. No demos: no standardisation."""
    buffer_capacity: int = 1_000_000
    """Online buffer size (SB3/HIL-SERL default)."""
    checkpoint_every: int = 10_000
    """Env steps between checkpoints; a final one is always written."""
    sac: SACConfig = field(default_factory=SACConfig)
    bc: BCConfig = field(default_factory=BCConfig)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["sac"], d["bc"] = self.sac.to_dict(), self.bc.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        d = dict(d)
        sac = SACConfig.from_dict(d.pop("sac", {}))
        bc = BCConfig(**{k: tuple(v) if k == "hidden" else v for k, v in d.pop("bc", {}).items()})
        return cls(**d, sac=sac, bc=bc)


class MetricsLog:
    """Append-only JSON-lines metrics file: one object per line with ``kind`` and ``step``."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "a", buffering=1)  # noqa: SIM115 (closed by close())

    def write(self, kind: str, step: int, **values) -> dict:
        row = {"kind": kind, "step": step, "time": time.time(), **values}
        self._f.write(json.dumps(row) + "\n")
        return row

    def close(self) -> None:
        self._f.close()


def read_metrics(path: str | Path) -> list[dict]:
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


@dataclass
class EvalResult:
    success_rate: float
    mean_return: float
    mean_length: float
    cycle_time_s: float | None  # mean seconds to success over successful episodes
    episodes: int

    def to_dict(self) -> dict:
        return asdict(self)


@torch.no_grad()
def evaluate(
    actor: TanhGaussianActor, env: TaskEnv, episodes: int, seed_base: int = EVAL_SEED_BASE
) -> EvalResult:
    """Deterministic policy (tanh of the mean) on ``episodes`` fixed seeds."""
    successes, returns, lengths, cycle = 0, [], [], []
    for k in range(episodes):
        obs = env.reset(seed=seed_base + k)
        ret = 0.0
        while True:
            r = env.step(actor.act(obs))
            ret += r.reward
            obs = r.obs
            if r.terminated or r.truncated:
                break
        returns.append(ret)
        lengths.append(env.t)
        if r.success:
            successes += 1
            cycle.append(env.t / env.spec.control_freq)
    return EvalResult(
        success_rate=successes / episodes,
        mean_return=float(np.mean(returns)),
        mean_length=float(np.mean(lengths)),
        cycle_time_s=float(np.mean(cycle)) if cycle else None,
        episodes=episodes,
    )


def add_success_bonus(reward, terminated, bonus: float):
    """``reward + bonus`` on the steps that reached success (``terminated``: episodes end on
    success), for one step's float or a batch's arrays alike (``TrainConfig.success_bonus``)."""
    return reward + np.float32(bonus) * terminated if bonus else reward


def load_demos(
    paths: list[str], task: str, reward: str, success_bonus: float = 0.0
) -> Transitions | None:
    """The demos' transitions with the learner's reward (``TrainConfig.reward`` and
    ``success_bonus`` on the terminal, i.e. successful, transitions)."""
    parts = [
        load_transitions(p, task, reward="sparse" if reward == "sparse" else "dataset")
        for p in paths
    ]
    if not parts:
        return None
    demos = Transitions.concat(parts)
    demos.reward = add_success_bonus(demos.reward, demos.done, success_bonus)
    return demos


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


def _meta(cfg: TrainConfig, step: int, **extra) -> dict:
    import lerobot

    robosuite = import_robosuite()
    spec = get_task(cfg.task)
    return {
        "task": spec.to_dict(),
        "train_config": cfg.to_dict(),
        "step": step,
        "versions": {
            "torch": torch.__version__,
            "robosuite": robosuite.__version__,
            "lerobot": lerobot.__version__,
        },
        **extra,
    }


def train(cfg: TrainConfig, out_dir: str | Path, progress: bool = True) -> dict:
    """Run one training job; returns a summary. Leaves in ``out_dir``: ``metrics.jsonl``,
    ``learning_curve.png``, ``checkpoints/`` and ``policy/`` (the exported actor)."""
    torch.set_num_threads(1)  # see README: 2 threads ran 8-70x slower beside a busy env
    torch.manual_seed(cfg.seed)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
    spec = get_task(cfg.task)
    log = MetricsLog(out / "metrics.jsonl")
    demos = load_demos(cfg.demos, cfg.task, cfg.reward, cfg.success_bonus)
    eval_env = make_env(spec, reward=cfg.reward, terminate_on_success=True)
    try:
        if cfg.algo == "bc":
            summary = _train_bc(cfg, spec, demos, eval_env, log, out, progress)
        else:
            summary = _train_sac(cfg, spec, demos, eval_env, log, out, progress)
    finally:
        log.close()
        eval_env.close()
    from learners.plots import plot_learning_curve

    plot_learning_curve(
        out / "metrics.jsonl", out / "learning_curve.png", title=f"{cfg.algo} on {cfg.task}"
    )
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def apply_obs_norm(cfg: TrainConfig, demos: Transitions | None, modules) -> None:
    """Set the demos' observation standardisation in ``modules`` (``cfg.obs_norm``)."""
    if cfg.obs_norm and demos is not None and len(demos) > 0:
        set_obs_norm(modules, *obs_stats(demos.obs))


def _eval_row(log: MetricsLog, step: int, res: EvalResult, t0: float, **extra) -> dict:
    return log.write("eval", step, wall_s=time.time() - t0, **res.to_dict(), **extra)


def _train_bc(cfg, spec, demos, eval_env, log, out, progress) -> dict:
    if demos is None or len(demos) == 0:
        raise ValueError("BC needs demonstrations (--demos)")
    bc = BC(spec.obs_dim, spec.action_dim, cfg.bc)
    apply_obs_norm(cfg, demos, [bc.actor])
    buf = ReplayBuffer(len(demos), spec.obs_dim, spec.action_dim, seed=cfg.seed)
    buf.extend_transitions(demos)
    t0 = time.time()
    bar = _Progress(cfg.steps, f"bc {spec.name}", progress)
    evals = []
    best = BestPolicy(out)
    for step in range(1, cfg.steps + 1):
        stats = bc.update(buf.sample(cfg.bc.batch_size))
        bar.update(1, loss=f"{stats['bc_loss']:.4f}")
        if step % 100 == 0:
            log.write("train", step, **stats)
        last = step == cfg.steps
        if last or (cfg.eval_every and step % cfg.eval_every == 0):
            n = cfg.final_eval_episodes if last else cfg.eval_episodes
            evals.append(_eval_row(log, step, evaluate(bc.actor, eval_env, n), t0))
            best.offer(evals[-1], _meta(cfg, step, algo="bc"), actor=bc.actor)
    bar.close()
    meta = _meta(cfg, cfg.steps, algo="bc")
    save_checkpoint(
        out / "checkpoints", f"step_{cfg.steps:07d}", {"actor": bc.actor.state_dict()}, meta
    )
    export_actor(bc.actor, out / "policy", meta)
    return {
        "algo": "bc",
        "final_eval": evals[-1],
        "best_eval": best.best,
        "wall_s": time.time() - t0,
    }


def _train_sac(cfg, spec, demos, eval_env, log, out, progress) -> dict:
    sac = SAC(spec.obs_dim, spec.action_dim, cfg.sac)
    apply_obs_norm(cfg, demos, sac.networks())
    online = ReplayBuffer(
        min(cfg.buffer_capacity, cfg.steps + 1), spec.obs_dim, spec.action_dim, seed=cfg.seed
    )
    offline_cap = (len(demos) if demos is not None else 0) + cfg.steps + 1
    offline = ReplayBuffer(offline_cap, spec.obs_dim, spec.action_dim, seed=cfg.seed + 1)
    if demos is not None:
        offline.extend_transitions(demos)
    sampler = MixedSampler(online, offline, cfg.sac.batch_size, cfg.sac.offline_ratio)
    env = make_env(spec, reward=cfg.reward, terminate_on_success=True)
    rng = np.random.default_rng(cfg.seed)
    t0 = time.time()
    timers = {"env_s": 0.0, "update_s": 0.0, "eval_s": 0.0, "pretrain_s": 0.0}
    evals: list[dict] = []
    best = BestPolicy(out)

    def run_eval(step: int, episodes: int) -> None:
        t = time.time()
        res = evaluate(policy, eval_env, episodes)
        timers["eval_s"] += time.time() - t
        evals.append(_eval_row(log, step, res, t0, **timers))
        best.offer(evals[-1], _meta(cfg, step, algo="sac"), actor=sac.actor)

    if len(offline) and cfg.pretrain_steps:
        t = time.time()
        for i in range(cfg.pretrain_steps):
            log_now = (i + 1) % 500 == 0
            stats = sac.update([sampler.sample()], bc_only=True, metrics=log_now)
            if log_now:
                log.write("pretrain", 0, update=i + 1, **stats.to_dict())
        timers["pretrain_s"] = time.time() - t
        if cfg.sac.bc_proposal:
            sac.freeze_reference()
    if cfg.sac.residual_scale > 0:
        sac.start_residual()
    policy = sac.policy()
    run_eval(0, cfg.eval_episodes)

    bar = _Progress(cfg.steps, f"sac {spec.name}", progress)
    episode, ep_seed = 0, train_seed_base(cfg.seed)
    obs = env.reset(seed=ep_seed)
    ep_ret = 0.0
    replay = SuccessReplay(offline) if cfg.success_to_offline else None
    for step in range(1, cfg.steps + 1):
        t = time.time()
        if step <= cfg.random_steps:
            action = rng.uniform(spec.action_low, spec.action_high, spec.action_dim).astype(
                np.float32
            )
        else:
            action = policy.act(obs, deterministic=False)
        r = env.step(action)
        reward = float(add_success_bonus(r.reward, r.terminated, cfg.success_bonus))
        add_transition(online, offline, obs, action, reward, r.obs, float(r.terminated), False)
        if replay is not None:
            replay.add(episode, obs, action, reward, r.obs, r.terminated, r.truncated, False)
        ep_ret += r.reward
        obs = r.obs
        if r.terminated or r.truncated:
            log.write("episode", step, episode=episode, ret=ep_ret, length=env.t, success=r.success)
            episode += 1
            ep_ret = 0.0
            obs = env.reset(seed=ep_seed + episode)
        timers["env_s"] += time.time() - t
        if step >= cfg.learning_starts:
            t = time.time()
            log_now = step % 250 == 0
            stats = sac.update(
                sampler.sample, update_actor=step > cfg.actor_warmup_steps, metrics=log_now
            )
            timers["update_s"] += time.time() - t
            if log_now:
                log.write("train", step, **stats.to_dict())
        last = step == cfg.steps
        if last or (cfg.eval_every and step % cfg.eval_every == 0):
            run_eval(step, cfg.final_eval_episodes if last else cfg.eval_episodes)
        if last or (cfg.checkpoint_every and step % cfg.checkpoint_every == 0):
            save_checkpoint(
                out / "checkpoints",
                f"step_{step:07d}",
                sac.state_dicts(),
                _meta(cfg, step, algo="sac"),
            )
        bar.update(1, success=f"{evals[-1]['success_rate']:.2f}", ep=episode)
    bar.close()
    env.close()
    export_actor(sac.actor, out / "policy", _meta(cfg, cfg.steps, algo="sac"))
    return {
        "algo": "sac",
        "final_eval": evals[-1],
        "steps_to_90": steps_to_threshold(evals, 0.9),
        "best_eval": best.best,
        "wall_s": time.time() - t0,
        **timers,
    }


def steps_to_threshold(evals: list[dict], threshold: float) -> int | None:
    """First evaluated env step whose success rate reaches ``threshold``."""
    for e in evals:
        if e["success_rate"] >= threshold:
            return e["step"]
    return None
