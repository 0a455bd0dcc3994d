"""The learner process: SAC fed by transition batches from the link.

- pre-trains on the demos (as :func:`learners.trainer.train` does), then publishes policy
  version 1; actors wait for it;
- consumes :class:`TransitionBatch` messages, counting transitions lost (gaps in each actor's
  numbering) and duplicates; interventions go to both buffers;
- runs one ``SAC.update`` (``utd_ratio`` critic steps) per received transition after
  ``learning_starts``, as the single-process trainer does, and waits for data instead of
  over-training when the actors are slower than the updates;
- publishes versioned weights every ``publish_every`` updates and whenever it runs out of
  data with unpublished updates (so actors always end up with the newest weights);
- writes atomic checkpoints (weights, optimizers, temperature, counters, buffers) every
  ``checkpoint_every`` updates and on shutdown, and resumes from the latest one with the
  same weights version.
"""

from __future__ import annotations

import collections
import queue
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import torch
import zenoh

from learners.buffer import MixedSampler, ReplayBuffer, SuccessReplay
from learners.checkpoint import (
    BestPolicy,
    export_actor,
    latest_checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from learners.sac import SAC
from learners.trainer import TrainConfig, _meta, add_success_bonus, apply_obs_norm, load_demos
from robot_io.link import Inbox, Keys, Presence
from robot_io.messages import Metrics, PolicyWeights, TransitionBatch, encode
from robot_io.tasks import get_task

RECENT_VERSIONS = 32
"""Published versions whose weights the learner keeps for ``policy_best/`` (~290 KB each)."""


def warm_start(paths: list[str], spec):
    """The transitions recorded in earlier jobs' MCAP logs, checked against the task."""
    from demos.export import read_log_transitions

    tr = read_log_transitions(paths).as_transitions()
    if tr.obs.shape[1] != spec.obs_dim or tr.action.shape[1] != spec.action_dim:
        raise ValueError(
            f"warm_start logs hold {tr.obs.shape[1]}-dim observations and "
            f"{tr.action.shape[1]}-dim actions; task {spec.name!r} has {spec.obs_dim}, "
            f"{spec.action_dim}"
        )
    return tr


def actor_bytes(actor: torch.nn.Module) -> bytes:
    from safetensors.torch import save

    return save({k: v.detach().contiguous() for k, v in actor.state_dict().items()})


class Learner:
    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        cfg: TrainConfig,
        out_dir: str | Path,
        publish_every: int = 50,
        checkpoint_every: int | None = None,
        resume: bool = True,
    ):
        torch.manual_seed(cfg.seed)
        self.cfg, self.out = cfg, Path(out_dir)
        self.publish_every = publish_every
        self.checkpoint_every = checkpoint_every or cfg.checkpoint_every
        self.spec = get_task(cfg.task)
        spec = self.spec
        self.counters: Counter = Counter({"lost": 0, "duplicates": 0, "transitions": 0})
        self.sac = SAC(spec.obs_dim, spec.action_dim, cfg.sac)
        demos = load_demos(cfg.demos, cfg.task, cfg.reward, cfg.success_bonus)
        apply_obs_norm(cfg, demos, self.sac.networks())
        warm = warm_start(cfg.warm_start, spec) if cfg.warm_start else None
        n_warm = len(warm) if warm is not None else 0
        cap = min(cfg.buffer_capacity, cfg.steps + 1 + n_warm)
        self.online = ReplayBuffer(cap, spec.obs_dim, spec.action_dim, seed=cfg.seed)
        n_demo = len(demos) if demos is not None else 0
        self.offline = ReplayBuffer(
            n_demo + n_warm + cfg.steps + 1, spec.obs_dim, spec.action_dim, seed=cfg.seed + 1
        )
        if demos is not None:
            self.offline.extend_transitions(demos)
        if warm is not None:
            self.online.extend_transitions(warm)
            m = warm.is_intervention.astype(bool)
            if m.any():
                self.offline.extend(warm.obs[m], warm.action[m], warm.reward[m],
                                    warm.next_obs[m], warm.done[m], warm.is_intervention[m])  # fmt: skip
            self.counters["warm_start"] = n_warm
            self.counters["warm_start_interventions"] = int(m.sum())
        self.sampler = MixedSampler(
            self.online, self.offline, cfg.sac.batch_size, cfg.sac.offline_ratio
        )
        self.replay = SuccessReplay(self.offline) if cfg.success_to_offline else None
        self.inbox = Inbox(session, keys.transitions, TransitionBatch, self.counters)
        self.policy_pub = session.declare_publisher(
            keys.policy, congestion_control=zenoh.CongestionControl.BLOCK
        )
        self.metrics_pub = session.declare_publisher(
            keys.metrics("learner"), congestion_control=zenoh.CongestionControl.BLOCK
        )
        # late-joining (or restarted) actors ask for the current weights on the same key
        self.queries: queue.Queue = queue.Queue()
        self._qbl = session.declare_queryable(keys.policy, self.queries.put)
        self._payload: bytes | None = None
        # the actors' evaluations name the version they ran: the recent versions' weights are
        # kept so the best evaluated one can be exported (policy_best/)
        self.best = BestPolicy(self.out)
        self._recent: collections.OrderedDict[int, bytes] = collections.OrderedDict()
        self.evals = Inbox(session, keys.metrics("actor"), Metrics, self.counters)
        self.presence = Presence(session, keys, "learner", 0, counters=self.counters)
        self.version = 0
        self.updates = 0
        self.transitions = 0
        self.next_index: dict[int, int] = {}
        self.pretrained = False
        self.published_at = (-1, -1)
        self._seq = 0
        self.resumed_from: Path | None = None
        if resume and (ckpt := latest_checkpoint(self.out / "checkpoints")) is not None:
            self._resume(ckpt)

    # -- state --------------------------------------------------------------------------
    def _state(self) -> dict:
        return {
            "version": self.version,
            "updates": self.updates,
            "transitions": self.transitions,
            "next_index": dict(self.next_index),
            "pretrained": self.pretrained,
            "counters": dict(self.counters),
            "online": self.online.state_dict(),
            "offline": self.offline.state_dict(),
            "rng": torch.get_rng_state(),
            "online_gen": self.online.generator.get_state(),
            "offline_gen": self.offline.generator.get_state(),
        }

    def checkpoint(self) -> Path:
        parts = self.sac.state_dicts()
        parts["learner_state"] = self._state()
        meta = _meta(self.cfg, self.transitions, algo="sac", version=self.version)
        meta.update(updates=self.updates, transitions=self.transitions)
        path = save_checkpoint(self.out / "checkpoints", f"update_{self.updates:08d}", parts, meta)
        self.counters["checkpoints"] += 1
        return path

    def _resume(self, path: Path) -> None:
        d = load_checkpoint(path, ("actor", "critic", "train_state", "reference", "learner_state"))
        self.sac.load_state_dicts({k: v for k, v in d.items() if k not in ("meta",)})
        st = d["learner_state"]
        self.version, self.updates, self.transitions = (
            st["version"],
            st["updates"],
            st["transitions"],
        )
        self.next_index = {int(k): v for k, v in st["next_index"].items()}
        self.pretrained = st["pretrained"]
        self.counters.update(st["counters"])
        self.online.load_state_dict(st["online"])
        self.offline.load_state_dict(st["offline"])
        torch.set_rng_state(st["rng"])
        self.online.generator.set_state(st["online_gen"])
        self.offline.generator.set_state(st["offline_gen"])
        self.counters["resumes"] += 1
        self.resumed_from = path

    # -- link ---------------------------------------------------------------------------
    def publish(self, new_version: bool = True) -> None:
        """Send the weights; ``new_version=False`` resends them under the current version
        (after a resume, so actors see the version the checkpoint had)."""
        if new_version:
            self.version += 1
        self._seq += 1
        data = actor_bytes(self.sac.actor)
        self._recent[self.version] = data
        while len(self._recent) > RECENT_VERSIONS:
            self._recent.popitem(last=False)
        msg = PolicyWeights(
            seq=self._seq,
            version=self.version,
            config=self.sac.actor.config(),
            data=data,
            updates=self.updates,
            transitions_seen=self.transitions,
            caught_up=self.due() <= 0,
            actor_next={str(k): v for k, v in self.next_index.items()},
        )
        self._payload = encode(msg)
        self.policy_pub.put(self._payload)
        self.published_at = (self.updates, self.transitions)
        self.counters["published"] += 1

    def serve_queries(self) -> None:
        while True:
            try:
                q = self.queries.get_nowait()
            except queue.Empty:
                return
            if self._payload is not None:
                q.reply(q.key_expr, self._payload)
                self.counters["policy_queries"] += 1
            else:
                q.reply_err(b"no weights yet: the learner is pre-training")
            q.drop()

    def take_evals(self) -> None:
        """Export the weights of the best version the actors have evaluated so far."""
        for m in self.evals.drain():
            v = m.values.get("policy_version")
            if m.row != "eval" or not isinstance(v, int) or v not in self._recent:
                continue
            row = {**m.values, "step": m.step}
            meta = _meta(self.cfg, m.step, algo="sac", version=v)
            meta["actor"] = self.sac.actor.config()
            if self.best.offer(row, meta, weights=self._recent[v]):
                self.counters["best_exports"] += 1

    def metrics(self, row: str, **values) -> None:
        self._seq += 1
        msg = Metrics(seq=self._seq, role="learner", row=row, step=self.transitions, values=values)
        self.metrics_pub.put(encode(msg))

    def ingest(self, batch: TransitionBatch) -> None:
        expected = self.next_index.get(batch.actor, 0)
        start = 0
        if batch.first > expected:
            self.counters["lost"] += batch.first - expected
        elif batch.first < expected:
            start = min(expected - batch.first, batch.n)
            self.counters["duplicates"] += start
        n = batch.n - start
        self.next_index[batch.actor] = max(expected, batch.first + batch.n)
        if n <= 0:
            return
        sl = slice(start, None)
        obs = np.asarray(batch.obs[sl], dtype=np.float32)
        nxt = np.asarray(batch.next_obs[sl], dtype=np.float32)
        act = np.asarray(batch.action[sl], dtype=np.float32)
        d = self.spec
        if obs.shape != (n, d.obs_dim) or nxt.shape != obs.shape or act.shape != (n, d.action_dim):
            self.counters["dropped"] += 1
            self.counters["dropped.bad_shape"] += 1
            return
        rew = np.asarray(batch.reward[sl], dtype=np.float32)
        done = np.asarray(batch.terminated[sl], dtype=np.float32)
        inter = np.asarray(batch.is_intervention[sl], dtype=np.float32)
        rew = add_success_bonus(rew, done, self.cfg.success_bonus)
        self.online.extend(obs, act, rew, nxt, done, inter)
        if self.replay is not None:
            trunc, eps = batch.truncated[sl], batch.episode[sl]
            for i in range(n):
                self.replay.add((batch.actor, eps[i]), obs[i], act[i], rew[i], nxt[i],
                                done[i], trunc[i], inter[i])  # fmt: skip
            self.counters["success_replay_episodes"] = self.replay.episodes
            self.counters["offline_size"] = len(self.offline)
        if inter.any():
            m = inter > 0
            self.offline.extend(obs[m], act[m], rew[m], nxt[m], done[m], inter[m])
            self.counters["interventions"] += int(m.sum())
            self.counters["offline_size"] = len(self.offline)
        self.transitions += n
        self.counters["transitions"] = self.transitions

    # -- loop ---------------------------------------------------------------------------
    def pretrain(self) -> None:
        cfg = self.cfg
        self.presence.beat("pretraining")
        if len(self.offline) and cfg.pretrain_steps:
            for i in range(cfg.pretrain_steps):
                self.presence.beat()
                log_now = (i + 1) % 500 == 0
                stats = self.sac.update([self.sampler.sample()], bc_only=True, metrics=log_now)
                if log_now:
                    self.metrics("pretrain", update=i + 1, **stats.to_dict())
            if cfg.sac.bc_proposal:
                self.sac.freeze_reference()
        if cfg.sac.residual_scale > 0:
            self.sac.start_residual()
        self.pretrained = True

    def due(self) -> int:
        return max(0, self.transitions - self.cfg.learning_starts + 1) - self.updates

    def run(self, stop: threading.Event) -> None:
        cfg = self.cfg
        if not self.pretrained:
            self.pretrain()
        self.publish(new_version=self.version == 0)  # a resumed learner keeps its version
        self.presence.beat("running")
        t_up = 0.0
        while not stop.is_set():
            self.presence.beat()
            self.serve_queries()
            self.take_evals()
            for b in self.inbox.drain():
                self.ingest(b)
            if self.due() <= 0:
                if self.published_at != (self.updates, self.transitions):
                    self.publish()
                b = self.inbox.get(timeout=0.05)
                if b is not None:
                    self.ingest(b)
                continue
            t = time.perf_counter()
            log_now = (self.updates + 1) % 250 == 0
            stats = self.sac.update(
                self.sampler.sample,
                update_actor=self.transitions > cfg.actor_warmup_steps,
                metrics=log_now,
            )
            t_up += time.perf_counter() - t
            self.updates += 1
            self.counters["updates"] = self.updates
            if log_now and stats is not None:
                self.metrics(
                    "train",
                    updates=self.updates,
                    version=self.version,
                    lost=self.counters["lost"],
                    updates_per_s=250 / max(t_up, 1e-9),
                    **stats.to_dict(),
                )
                t_up = 0.0
            if self.updates % self.publish_every == 0:
                self.publish()
            if self.checkpoint_every and self.updates % self.checkpoint_every == 0:
                self.checkpoint()

    def finish(self) -> None:
        self.take_evals()
        self.checkpoint()
        meta = _meta(self.cfg, self.transitions, algo="sac", version=self.version)
        export_actor(self.sac.actor, self.out / "policy", meta)

    def close(self, state: str = "stopped") -> None:
        self.presence.close(state)
        self.serve_queries()
        self._qbl.undeclare()
        self.inbox.close()
        self.evals.close()
        self.policy_pub.undeclare()
        self.metrics_pub.undeclare()


def main(job: str, connect: str, cfg: TrainConfig, out_dir: str, publish_every: int = 50) -> None:
    from robot_io.link import open_session
    from robot_io.robot import install_stop_handlers

    torch.set_num_threads(1)
    stop = install_stop_handlers()
    session = open_session(connect)
    learner = Learner(session, Keys(job), cfg, out_dir, publish_every=publish_every)
    try:
        learner.run(stop)
        learner.finish()
    finally:
        learner.close()
        session.close()
