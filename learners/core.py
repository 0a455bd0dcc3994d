"""The learner core: one object owns a job's learning state, however the job runs.

:class:`LearnerCore` holds the algorithm (SAC or BC), the online and offline replay buffers,
demo pre-training, the update schedule, the record of evaluations with ``policy_best/``,
checkpoints and the exported policy. Two things feed it:

- the single-process trainer (:mod:`learners.trainer`): an env loop in the same process
  adds each step's transition and runs the updates that are due;
- the zenoh learner (:mod:`learners.learner`): transition batches from the link, weights
  published back, evaluations reported by the actors.

What does not depend on the algorithm (the evaluations and ``policy_best/``, checkpoints,
exports, the summary) is :class:`JobCore`'s, which the on-policy learners' core
(:class:`learners.onpolicy.core.OnPolicyCore`) shares.

Every transition goes to the online buffer and a human's (``is_intervention``) to the
offline one too, where demos are (HIL-SERL, LeRobot): :meth:`LearnerCore.add` is the one
place that rule lives. SAC updates follow the data: one update (``utd_ratio`` critic steps)
per transition after ``learning_starts``, the actor only after ``actor_warmup_steps``.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import torch

from learners.bc import BC
from learners.buffer import MixedSampler, ReplayBuffer
from learners.checkpoint import (
    BestPolicy,
    export_actor,
    latest_checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from learners.config import JobConfig
from learners.evaluation import steps_to_threshold
from learners.networks import obs_stats, set_obs_norm
from learners.sac import SAC
from robot_io.tasks import TaskSpec, get_task, import_robosuite
from robot_io.transitions import Transitions

PRETRAIN_LOG_EVERY = 500
"""Pre-training updates between two logged rows."""


def load_demos(paths: list[str], spec: TaskSpec, reward: str) -> Transitions | None:
    """The demos' transitions for ``spec``, with the job's reward (sparse: recomputed from
    ``next.success``; dense: as stored)."""
    from demos.dataset import load_transitions

    mode = "sparse" if reward == "sparse" else "dataset"
    parts = [load_transitions(p, spec, reward=mode) for p in paths]
    return Transitions.concat(parts) if parts else None


def read_warm_start(paths: list[str], spec: TaskSpec) -> Transitions | None:
    """The transitions recorded in earlier jobs' MCAP logs, checked against the task."""
    if not paths:
        return None
    from demos.export import read_log_transitions

    tr = read_log_transitions(paths).as_transitions()
    if tr.obs.shape[1] != spec.obs_dim or tr.action.shape[1] != spec.action_dim:
        raise ValueError(
            f"warm_start logs hold {tr.obs.shape[1]}-dim observations and "
            f"{tr.action.shape[1]}-dim actions; task {spec.name!r} has {spec.obs_dim}, "
            f"{spec.action_dim}"
        )
    return tr


def job_meta(cfg: JobConfig, step: int, **extra) -> dict:
    """What a checkpoint or an exported policy records about where it came from."""
    import lerobot

    return {
        "task": get_task(cfg.task).to_dict(),
        "job_config": cfg.model_dump(mode="json"),
        "step": step,
        "versions": {
            "torch": torch.__version__,
            "robosuite": import_robosuite().__version__,
            "lerobot": lerobot.__version__,
        },
        **extra,
    }


class JobCore:
    """What every learner core shares, whatever its algorithm: the job, the record of
    evaluations with ``policy_best/``, the exported policy, the summary and where
    checkpoints go. A core sets ``algo`` (with its ``actor``), ``step`` and ``transitions``.

    Args:
        cfg: the job.
        out_dir: the run directory (``checkpoints/``, ``policy/``, ``policy_best/``).
        counters: where to count (the learner process shares its link counters).
    """

    def __init__(self, cfg: JobConfig, out_dir: str | Path, counters: Counter | None = None):
        torch.manual_seed(cfg.seed)
        self.cfg, self.lc, self.out = cfg, cfg.learner, Path(out_dir)
        self.spec = get_task(cfg.task)
        self.counters: Counter = counters if counters is not None else Counter()
        self.evals: list[dict] = []
        self.best = BestPolicy(self.out)
        self._checkpointed_at = 0
        self.resumed_from: Path | None = None
        self.extra_state: dict = {}
        """What the caller stored with the last checkpoint it resumed from."""

    @property
    def actor(self) -> torch.nn.Module:
        """What acts, is published and exported: the algorithm's ``policy`` where it has one
        (SAC with a grasp critic: the actor and the grasp critic), else its actor."""
        return getattr(self.algo, "policy", self.algo.actor)

    @property
    def step(self) -> int:
        raise NotImplementedError

    # -- evaluations --------------------------------------------------------------------
    def record_eval(self, row: dict, actor=None, weights: bytes | None = None) -> bool:
        """Keep an evaluation row (with ``step`` and the figures of
        :class:`~learners.evaluation.EvalResult`) and export the policy it scored to
        ``policy_best/`` when it is the best so far: ``actor`` itself, or the safetensors
        ``weights`` of this core's actor shape. Returns whether it was exported."""
        self.evals.append(row)
        meta = self.meta(row["step"], policy_version=row.get("policy_version"))
        meta["actor"] = self.actor.config()
        if self.best.offer(row, meta, actor=actor, weights=weights):
            self.counters["best_exports"] += 1
            return True
        return False

    def summary(self) -> dict:
        return {
            "algo": self.lc.algo,
            "final_eval": self.evals[-1] if self.evals else None,
            "steps_to_90": steps_to_threshold(self.evals, 0.9),
            "best_eval": self.best.best,
        }

    # -- checkpoints and exports --------------------------------------------------------
    def meta(self, step: int, **extra) -> dict:
        return job_meta(self.cfg, step, algo=self.lc.algo, **extra)

    def checkpoint_due(self) -> bool:
        return self.step - self._checkpointed_at >= self.cfg.checkpoint_every

    def checkpoint(self, extra: dict | None = None, **state) -> Path:
        """Write everything needed to continue atomically under ``checkpoints/`` (the
        job's ``checkpoints_kept`` newest are kept): the algorithm's state, the core's
        counts, evaluations, counters and torch's RNG, a core's own ``state`` and ``extra``
        (the caller's own)."""
        parts = self.algo.state_dicts()
        parts["core"] = {"transitions": self.transitions, "updates": self.updates,
                         "evals": self.evals, "counters": dict(self.counters),
                         "rng": torch.get_rng_state(), "extra": extra or {}, **state}  # fmt: skip
        meta = self.meta(self.step, updates=self.updates, transitions=self.transitions)
        path = save_checkpoint(self.out / "checkpoints", f"step_{self.step:08d}", parts, meta,
                               keep=self.cfg.checkpoints_kept)  # fmt: skip
        self._checkpointed_at = self.step
        self.counters["checkpoints"] += 1
        return path

    def resume(self, path: Path) -> dict:
        """Continue from the checkpoint ``path``: the algorithm's state, counts, evaluations,
        counters as they were (not added to this start's), torch's RNG, the caller's extra
        state. Returns the core's state (a core takes its own parts from it)."""
        d = load_checkpoint(path, ("actor", "critic", "train_state", "core"))
        self.algo.load_state_dicts(d)
        st = d["core"]
        self.transitions, self.updates, self.evals = st["transitions"], st["updates"], st["evals"]
        for k, v in st["counters"].items():
            self.counters[k] = v
        torch.set_rng_state(st["rng"])
        self.extra_state = st["extra"]
        self._checkpointed_at = self.step
        self.counters["resumes"] += 1
        self.resumed_from = path
        return st

    def export(self, **extra) -> Path:
        """``policy/``: the actor alone, as it is now."""
        return export_actor(self.actor, self.out / "policy", self.meta(self.step, **extra))


class LearnerCore(JobCore):
    """The learning state of one job (SAC or BC).

    Args:
        cfg: the job.
        out_dir: the run directory (``checkpoints/``, ``policy/``, ``policy_best/``).
        resume: continue from the latest checkpoint in ``out_dir`` if there is one.
        counters: where to count (the learner process shares its link counters).
    """

    def __init__(
        self,
        cfg: JobConfig,
        out_dir: str | Path,
        resume: bool = True,
        counters: Counter | None = None,
    ):
        super().__init__(cfg, out_dir, counters)
        spec = self.spec
        self.is_sac = self.lc.algo == "sac"
        demos = load_demos(cfg.datasets, spec, cfg.reward)
        if not self.is_sac and not demos:
            raise ValueError("bc needs demonstrations (datasets)")
        if self.is_sac:
            gripper = (spec.gripper, spec.obs_slices()) if spec.gripper else None
            self.algo: SAC | BC = SAC(spec.obs_dim, spec.action_dim, self.lc, gripper=gripper)
        else:
            self.algo = BC(spec.obs_dim, spec.action_dim, self.lc)
        if self.lc.obs_norm and demos is not None and len(demos):
            set_obs_norm(self.algo.networks(), *obs_stats(demos.obs))
        warm = read_warm_start(cfg.warm_start, spec) if self.is_sac else None
        n_demo, n_warm = (len(demos) if demos else 0), (len(warm) if warm else 0)
        budget = cfg.steps * cfg.num_actors if self.is_sac else 0
        online_cap = min(self.lc.buffer_capacity, budget + n_warm) if self.is_sac else 0
        # every online transition may be an intervention, which the offline buffer also keeps
        self.online = ReplayBuffer(max(online_cap, 1), spec.obs_dim, spec.action_dim, seed=cfg.seed)
        self.offline = ReplayBuffer(
            n_demo + n_warm + budget + 1, spec.obs_dim, spec.action_dim, seed=cfg.seed + 1
        )
        ratio = self.lc.offline_ratio if self.is_sac else 1.0
        self.sampler = MixedSampler(self.online, self.offline, self.lc.batch_size, ratio)
        if demos is not None:
            self.offline.add_batch(demos)
        if warm is not None:
            self._route(warm)
            self.counters["warm_start"] = n_warm
            self.counters["warm_start_interventions"] = int((warm.is_intervention > 0).sum())
        self.transitions = 0
        """Online transitions added (the job's env steps so far)."""
        self.updates = 0
        self.pretrained = False
        if resume and (ckpt := latest_checkpoint(self.out / "checkpoints")) is not None:
            self.resume(ckpt)

    @property
    def step(self) -> int:
        """Progress in the budget's unit: env steps (SAC), gradient steps (BC)."""
        return self.transitions if self.is_sac else self.updates

    # -- data ---------------------------------------------------------------------------
    def _route(self, tr: Transitions) -> None:
        self.online.add_batch(tr)
        human = tr.is_intervention > 0
        if human.any():
            self.offline.add_batch(tr[human])
            self.counters["interventions"] += int(human.sum())
            self.counters["offline_size"] = len(self.offline)

    def add(self, tr: Transitions) -> None:
        """New online transitions: every one goes to the online buffer; a human's
        (``is_intervention``) also to the offline buffer, so corrections are replayed at the
        rate of the demos, as in HIL-SERL and LeRobot."""
        self._route(tr)
        self.transitions += len(tr)
        self.counters["transitions"] = self.transitions

    # -- updates ------------------------------------------------------------------------
    def pretrain(self, beat=None, log=None) -> None:
        """SAC: ``pretrain_steps`` offline updates on the demos (the actor behaviour-cloned,
        the critics learning TD) before any env step. ``beat()`` is called every update,
        ``log(update, stats)`` every :data:`PRETRAIN_LOG_EVERY`."""
        if self.is_sac and len(self.offline) and self.lc.pretrain_steps:
            for i in range(self.lc.pretrain_steps):
                if beat is not None:
                    beat()
                log_now = (i + 1) % PRETRAIN_LOG_EVERY == 0
                stats = self.algo.update([self.sampler.sample()], bc_only=True, metrics=log_now)
                if log_now and log is not None:
                    log(i + 1, stats.to_dict())
        self.pretrained = True

    def due(self) -> int:
        """Updates due now: SAC, one per transition after ``learning_starts``; BC, the rest
        of the job's gradient steps."""
        if not self.is_sac:
            return self.cfg.steps - self.updates
        return max(0, self.transitions - self.lc.learning_starts + 1) - self.updates

    def update(self, metrics: bool = False) -> dict | None:
        """One update; its metrics (with ``metrics``, and always for BC), else None."""
        if self.is_sac:
            stats = self.algo.update(
                self.sampler.sample,
                update_actor=self.transitions > self.lc.actor_warmup_steps,
                metrics=metrics,
            )
            out = stats.to_dict() if stats is not None else None
        else:
            out = self.algo.update(self.sampler.sample())
        self.updates += 1
        self.counters["updates"] = self.updates
        return out

    # -- checkpoints --------------------------------------------------------------------
    def checkpoint(self, extra: dict | None = None) -> Path:
        """Also both buffers and their RNG states, and whether pre-training is done."""
        return super().checkpoint(
            extra, pretrained=self.pretrained, online=self.online.state_dict(),
            offline=self.offline.state_dict(), online_gen=self.online.generator.get_state(),
            offline_gen=self.offline.generator.get_state(),
        )  # fmt: skip

    def resume(self, path: Path) -> dict:
        st = super().resume(path)
        self.pretrained = st["pretrained"]
        self.online.load_state_dict(st["online"])
        self.offline.load_state_dict(st["offline"])
        self.online.generator.set_state(st["online_gen"])
        self.offline.generator.set_state(st["offline_gen"])
        return st
