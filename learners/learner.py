"""The learner process (``hilserve learner``): the learner core fed from the link.

- pre-trains on the demos, then publishes policy version 1; actors wait for it;
- consumes :class:`TransitionBatch` messages, counting transitions lost (gaps in each actor's
  numbering) and duplicates, and adds them to the core (:meth:`LearnerCore.add`);
- runs the updates the core says are due, and waits for data instead of over-training when
  the actors are slower than the updates;
- publishes versioned weights every ``publish_every`` updates and whenever it runs out of
  data with unpublished updates (so actors always end up with the newest weights), and
  answers queries for the current ones;
- exports ``policy_best/`` from the actors' evaluation rows, which name the version they ran;
- checkpoints every ``checkpoint_every`` env steps and on shutdown, and resumes from the
  latest checkpoint with the same weights version;
- loses no recorded work: a restarted learner (after a crash, a ``kill -9``, a service
  restart) refills its buffers from the job's MCAP log with every transition recorded after
  its checkpoint, interventions included, before it trains on (:meth:`Learner.refill`); a
  gap in an actor's numbering (batches sent while no learner listened) waits ``GAP_WAIT_S``
  for the recorder's next flush and is filled from the log too, before it counts as lost.
"""

from __future__ import annotations

import collections
import queue
import threading
import time
from pathlib import Path

import numpy as np
import torch
import zenoh

from learners.config import JobConfig
from learners.core import LearnerCore
from learners.evaluation import EvalMerge, EvalRow
from robot_io.link import Inbox, Keys, from_actor_key, from_index_key
from robot_io.liveness import Presence
from robot_io.logs import LogFiles, job_record
from robot_io.messages import Metrics, PolicyWeights, TransitionBatch, encode

RECENT_VERSIONS = 32
"""Published versions whose weights the learner keeps for ``policy_best/`` (~290 KB each)."""
TRAIN_LOG_EVERY = 250
"""Updates between two published ``train`` metrics rows."""
GAP_WAIT_S = 3.0
"""How long batches behind a gap wait for the log to fill it: the recorder closes a chunk
every 2 s (``flush_every_s``)."""


def actor_bytes(actor: torch.nn.Module) -> bytes:
    from safetensors.torch import save

    return save({k: v.detach().contiguous() for k, v in actor.state_dict().items()})


class Learner:
    core_cls: type[LearnerCore] = LearnerCore
    """The learning state it feeds (an on-policy learner brings its own)."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        cfg: JobConfig,
        out_dir: str | Path,
        resume: bool = True,
    ):
        self.cfg, self.out = cfg, Path(out_dir)
        self.counters: collections.Counter = collections.Counter(
            {"lost": 0, "duplicates": 0, "transitions": 0}
        )
        self.core = self.core_cls(cfg, out_dir, resume=resume, counters=self.counters)
        self.spec = self.core.spec
        # each actor's batches on its own key, with its own index (the link's rules let only
        # actor i put on transitions/i; a batch naming another actor is dropped)
        self.inbox = Inbox(session, keys.transitions, TransitionBatch, self.counters,
                           check=from_actor_key)  # fmt: skip
        self.policy_pub = session.declare_publisher(
            keys.policy, congestion_control=zenoh.CongestionControl.BLOCK
        )
        self.metrics_pub = session.declare_publisher(
            keys.metrics("learner", 0), congestion_control=zenoh.CongestionControl.BLOCK
        )
        # late-joining (or restarted) actors ask for the current weights on the same key
        self.queries: queue.Queue = queue.Queue()
        self._qbl = session.declare_queryable(keys.policy, self.queries.put)
        self._payload: bytes | None = None
        # the actors' evaluations name the version they ran: the recent versions' weights are
        # kept so the best evaluated one can be exported (policy_best/)
        self._recent: collections.OrderedDict[int, bytes] = collections.OrderedDict()
        self.evals = Inbox(session, keys.metrics("actor"), Metrics, self.counters,
                           check=from_index_key)  # fmt: skip
        self.eval_parts = EvalMerge()  # the robots' parts of each evaluation, joined
        self.lag: dict[int, list[int]] = {}
        """Per actor: the policy lag of its transitions in versions (the learner's version
        when they arrive minus the one that chose them): min, max, sum, count."""
        self.presence = Presence(session, keys, "learner", 0, counters=self.counters)
        link = self.core.extra_state  # what the last checkpoint kept of the link's state
        self.version: int = link.get("version", 0)
        self.next_index: dict[int, int] = {int(k): v for k, v in link.get("next_index", {}).items()}
        self.published_at = (-1, -1)
        self._seq = 0
        self.logs = self.out / "logs"
        self._renumbered = False
        self._held: list[TransitionBatch] = []  # live batches behind a gap, waiting on the log
        self._gap_since = 0.0

    @property
    def sac(self):
        return self.core.algo

    @property
    def updates(self) -> int:
        return self.core.updates

    @property
    def transitions(self) -> int:
        return self.core.transitions

    def checkpoint(self) -> Path:
        return self.core.checkpoint({"version": self.version, "next_index": self.next_index})

    # -- link ---------------------------------------------------------------------------
    def publish(self, new_version: bool = True) -> None:
        """Send the weights; ``new_version=False`` resends them under the current version
        (after a resume, so actors see the version the checkpoint had)."""
        if new_version:
            self.version += 1
        self._seq += 1
        data = actor_bytes(self.core.actor)
        self._recent[self.version] = data
        while len(self._recent) > RECENT_VERSIONS:
            self._recent.popitem(last=False)
        msg = PolicyWeights(
            seq=self._seq,
            version=self.version,
            config=self.core.actor.config(),
            data=data,
            updates=self.updates,
            transitions_seen=self.transitions,
            caught_up=self.core.due() <= 0,
            backlog=max(self.core.due(), 0),
            actor_next={str(k): v for k, v in self.next_index.items()},
        )
        self._payload = encode(msg)
        self.policy_pub.put(self._payload)
        self.published_at = (self.updates, self.transitions)
        self.counters["published"] += 1
        self.counters["version"] = self.version  # the runner believes evaluations up to it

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

    def take_evals(self, everything: bool = False) -> None:
        """Record the actors' evaluations (each robot's parts joined into one); export the
        best version evaluated so far. ``everything``: the job has ended, evaluations some
        robots did not finish are recorded from the parts that came."""
        done = []
        for m in self.evals.drain():
            if m.row != "eval":
                continue
            row = EvalRow.check(m.values)
            ok = 0 <= m.index < self.cfg.num_actors and m.step >= 0
            if row is None or row.policy_version not in self._recent or not ok:
                self.counters["dropped.eval"] += 1  # not a version this learner published
                continue
            done += self.eval_parts.add(m.index, m.step, row.model_dump())
        if everything:
            done += self.eval_parts.flush(everything=True)
        for row in done:
            weights = self._recent.get(row["policy_version"])
            if weights is not None:
                self.core.record_eval(row, weights=weights)

    def metrics(self, row: str, **values) -> None:
        self._seq += 1
        msg = Metrics(seq=self._seq, role="learner", row=row, step=self.transitions, values=values)
        self.metrics_pub.put(encode(msg))

    def _unbelievable(self, batch: TransitionBatch, tr) -> str | None:
        """Why a batch cannot be an actor's of this job (None: it can): an actor index the
        job has not, numbering past the actor's budget (an actor numbers its transitions
        0 .. steps - 1), rows of another shape than the task's, or non-finite values."""
        d, n = self.spec, len(tr)
        if not 0 <= batch.actor < self.cfg.num_actors:
            return "actor"
        if batch.first < 0 or batch.first + batch.n > self.cfg.steps:
            return "numbering"
        if (
            tr.obs.shape != (n, d.obs_dim)
            or tr.next_obs.shape != tr.obs.shape
            or (tr.action.shape != (n, d.action_dim))
        ):
            return "shape"
        if not all(np.isfinite(c).all() for c in (tr.obs, tr.action, tr.reward, tr.next_obs)):
            return "nonfinite"
        return None

    def ingest(self, batch: TransitionBatch) -> None:
        """Count the batch's place in its actor's numbering (gaps are lost transitions,
        repeats duplicates) and add what is new to the core; a batch that cannot be the
        actor's is dropped whole and counted, and leaves the numbering alone."""
        try:
            tr = batch.transitions()
        except ValueError:  # ragged rows: not arrays of one shape
            tr = None
        why = "shape" if tr is None else self._unbelievable(batch, tr)
        if why is not None:
            self.counters["dropped"] += 1
            self.counters[f"dropped.transition_batch.{why}"] += 1
            return
        i = batch.actor
        expected = self.next_index.get(i, 0)
        start = 0
        if batch.first > expected:
            self.counters["lost"] += batch.first - expected
            self.counters[f"actor.{i}.lost"] += batch.first - expected
        elif batch.first < expected:
            start = min(expected - batch.first, batch.n)
            self.counters["duplicates"] += start
            self.counters[f"actor.{i}.duplicates"] += start
        self.next_index[i] = max(expected, batch.first + batch.n)
        if batch.n - start > 0:
            self._note_lag(i, batch.policy_version[start:])  # before an update can publish
            self.add(batch, tr, start)
            self.counters[f"actor.{i}.transitions"] += batch.n - start

    def add(self, batch: TransitionBatch, tr, start: int) -> None:
        """The batch's new rows (``tr[start:]``, its :class:`Transitions`) to the core."""
        self.core.add(tr[start:])

    def _note_lag(self, actor: int, versions: list[int]) -> None:
        """Count the policy lag of an actor's new transitions (:attr:`lag`), also as
        counters ``actor.<i>.lag_min`` / ``lag_max`` / ``lag_sum`` / ``lag_n``."""
        lags = [max(self.version - int(v), 0) for v in versions]
        lo, hi, total, n = self.lag.get(actor, [min(lags), max(lags), 0, 0])
        self.lag[actor] = st = [min(lo, *lags), max(hi, *lags), total + sum(lags), n + len(lags)]
        for name, v in zip(("lag_min", "lag_max", "lag_sum", "lag_n"), st, strict=True):
            self.counters[f"actor.{actor}.{name}"] = v

    def per_actor(self) -> dict[int, dict]:
        """Per actor: transitions, lost, duplicates and policy lag (min/mean/max)."""
        return per_actor(self.counters)

    def refill(self) -> int:
        """Ingest every transition the job's log holds beyond what this learner has (each
        actor's numbering tells), and number the next weights past every version the log
        holds (a learner that published after its checkpoint must not be undercut: actors
        keep the newest version they saw). Returns how many transitions it took."""
        files = sorted(self.logs.glob("*.mcap")) if self.logs.is_dir() else []
        if not files:
            return 0
        record = job_record(LogFiles(files))
        before = self.transitions
        for b in record.batches:
            if b.first + b.n > self.next_index.get(b.actor, 0):
                self.ingest(b)
        if record.policy_version > self.version:
            self.version = record.policy_version  # the next publication is one past it
            self._renumbered = True
        self.counters["refilled"] += self.transitions - before
        return self.transitions - before

    def take(self, batch: TransitionBatch) -> None:
        """A batch from the link: ingested, or held behind a gap in its actor's numbering
        until the log can fill it (:data:`GAP_WAIT_S`)."""
        if not self._held and batch.first <= self.next_index.get(batch.actor, 0):
            self.ingest(batch)
            return
        if not self._held:
            self._gap_since = time.monotonic()
        self._held.append(batch)

    def release_held(self, force: bool = False) -> None:
        """Fill the gap from the log, then ingest the held batches (what is still missing
        counts as lost)."""
        if self._held and (force or time.monotonic() - self._gap_since > GAP_WAIT_S):
            self.refill()
            held, self._held = sorted(self._held, key=lambda b: (b.actor, b.first)), []
            for b in held:
                self.ingest(b)

    # -- loop ---------------------------------------------------------------------------
    def pretrain(self) -> None:
        self.presence.beat("pretraining")
        self.core.pretrain(
            beat=self.presence.beat,
            log=lambda i, stats: self.metrics("pretrain", update=i, **stats),
        )

    def poll(self) -> None:
        """One turn of the loop's link work: heartbeat, weight queries, the actors'
        evaluations, the batches that arrived."""
        self.presence.beat()
        self.serve_queries()
        self.take_evals()
        for b in self.inbox.drain():
            self.take(b)
        self.release_held()

    def run(self, stop: threading.Event) -> None:
        if not self.core.pretrained:
            self.pretrain()
        self.refill()  # what was recorded after the checkpoint (a restart loses none of it)
        # a resumed learner keeps its version, unless the log says it had gone further
        self.publish(new_version=self.version == 0 or self._renumbered)
        self.presence.beat("running")
        t_up = 0.0
        while not stop.is_set():
            self.poll()
            if self.core.due() <= 0:
                if self.published_at != (self.updates, self.transitions):
                    self.publish()
                b = self.inbox.get(timeout=0.05)
                if b is not None:
                    self.take(b)
                continue
            t = time.perf_counter()
            stats = self.core.update(metrics=(self.updates + 1) % TRAIN_LOG_EVERY == 0)
            t_up += time.perf_counter() - t
            if stats is not None:
                self.metrics(
                    "train",
                    updates=self.updates,
                    version=self.version,
                    lost=self.counters["lost"],
                    updates_per_s=TRAIN_LOG_EVERY / max(t_up, 1e-9),
                    **stats,
                )
                t_up = 0.0
            if self.updates % self.cfg.publish_every == 0:
                self.publish()
            if self.core.checkpoint_due():
                self.checkpoint()

    def finish(self) -> None:
        self.release_held(force=True)
        self.take_evals(everything=True)
        self.checkpoint()
        self.core.export(version=self.version)

    def close(self, state: str = "stopped") -> None:
        self.presence.close(state)
        self.serve_queries()
        self._qbl.undeclare()
        self.inbox.close()
        self.evals.close()
        self.policy_pub.undeclare()
        self.metrics_pub.undeclare()


def per_actor(counters: dict) -> dict[int, dict]:
    """A learner's per-actor account from its counters (as its heartbeats carry them):
    transitions, lost, duplicates, policy lag min/mean/max in versions."""
    out: dict[int, dict] = {}
    for k, v in counters.items():
        parts = k.split(".")
        if len(parts) == 3 and parts[0] == "actor" and parts[1].isdigit():
            out.setdefault(int(parts[1]), {})[parts[2]] = v
    for row in out.values():
        n = row.pop("lag_n", 0)
        total = row.pop("lag_sum", 0)
        row["lag_mean"] = total / n if n else None
        for k in ("transitions", "lost", "duplicates"):
            row.setdefault(k, 0)
    return dict(sorted(out.items()))


def main(job: str, connect: str, cfg: JobConfig, out_dir: str, creds=None,
         learner_cls: type[Learner] = Learner) -> None:  # fmt: skip
    from robot_io.link import open_session
    from robot_io.robot import install_stop_handlers

    torch.set_num_threads(1)
    stop = install_stop_handlers()
    session = open_session(connect, creds=creds)
    learner = learner_cls(session, Keys(job), cfg, out_dir)
    try:
        learner.run(stop)
        learner.finish()
    finally:
        learner.close()
        session.close()
