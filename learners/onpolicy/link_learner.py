"""The learner of an on-policy job (``"learner": {"algo": "ppo"}`` or ``"a2c"``) on the
link: the link's learner (:class:`learners.learner.Learner`: intake and its numbering
checks, weights, queries, evaluations, checkpoints, exports) fed into an
:class:`OnPolicyCore`.

On-policy, one rollout per policy version:

- every step an actor sends counts towards the job's budget and its episodes' returns;
- the steps of the learner's current version go into the rollout; those of an older version
  are dropped and counted (``stale``), and so are a human's (``off_policy``: the policy did
  not choose them) and a version it never published (``dropped.transition_batch.version``);
- once the rollout holds ``n_steps x n_envs`` steps (mid-batch, if that is where it fills)
  the learner updates, publishes the next version and writes a ``train`` metrics row
  (entropy, KL, clip fraction, value loss, explained variance, return percentiles, and the
  ``stale`` and ``trained`` counts); the rest of that batch is stale;
- when the job's budget has arrived it updates on what the last rollout holds and publishes,
  so the actors' final evaluation runs the last weights;
- when the rollout has not grown for ``rollout_timeout_s`` (a robot left, or hangs) it
  updates on what it holds (``short_updates``), so the other robots, waiting with their
  share sent, go on;
- a restart resumes from the last checkpoint (written after an update, at the end of its
  batch) and takes what the log holds past it (:meth:`OnPolicyLearner.run`).
"""

from __future__ import annotations

import threading
import time

import numpy as np

from learners.learner import Learner
from learners.learner import main as learner_main
from learners.onpolicy.core import OnPolicyCore
from robot_io.messages import TransitionBatch


class OnPolicyLearner(Learner):
    """The link's learner for an on-policy job (arguments as :class:`Learner`)."""

    core_cls = OnPolicyCore
    core: OnPolicyCore
    _refilling = False  # ingesting a restart's log
    _grew_at = 0.0  # monotonic time the rollout last grew

    @property
    def rollout_timeout_s(self) -> float:
        """:attr:`RobotOnPolicy.rollout_timeout_s`, at least three of an actor's batches at
        the task's rate in a realtime job."""
        t = self.cfg.learner.rollout_timeout_s
        if self.cfg.pacing == "realtime":
            t = max(t, 3 * self.cfg.actor.batch_size / self.core.spec.control_freq)
        return t

    def _unbelievable(self, batch: TransitionBatch, tr) -> str | None:
        why = super()._unbelievable(batch, tr)
        if why is not None:
            return why
        try:  # the policy's draws: one row of the action's size per transition, finite
            u = np.asarray(batch.policy_sample, np.float32)
        except (TypeError, ValueError):  # none, or ragged rows
            return "policy_sample"
        if u.shape != tr.action.shape or not np.isfinite(u).all():
            return "policy_sample"
        return None

    def add(self, batch: TransitionBatch, tr, start: int) -> None:
        rows, i = tr[start:], batch.actor
        versions = np.asarray(batch.policy_version[start:])
        human = np.asarray(batch.is_intervention[start:], bool)
        u = np.asarray(batch.policy_sample[start:], np.float32)
        terminated = rows.done > 0
        truncated = np.asarray(batch.truncated[start:], bool)
        index = np.arange(batch.first + start, batch.first + batch.n)
        self.core.seen(i, rows.reward, terminated | truncated)
        k, m, updates = 0, len(rows), self.updates
        while k < m:
            v = versions[k]
            if v != self.version or human[k]:
                if v > self.version and not self._refilling:  # a version it never published
                    self.counters["dropped"] += 1
                    self.counters["dropped.transition_batch.version"] += 1
                else:  # older, a human's, or in a restart's log: not these weights' choice
                    self.counters["off_policy" if human[k] else "stale"] += 1
                k += 1
                continue
            room = self.core.rollout_size - len(self.core.rollout)
            if room <= 0:  # a restart's log fills it only after the refill (below)
                self.counters["stale"] += 1
                k += 1
                continue
            j = k + 1
            while j < m and j - k < room and versions[j] == v and not human[j]:
                j += 1
            self.core.add(i, obs=rows.obs[k:j], u=u[k:j], reward=rows.reward[k:j],
                          terminated=terminated[k:j], truncated=truncated[k:j],
                          next_obs=rows.next_obs[k:j], index=index[k:j])  # fmt: skip
            self._grew_at = time.monotonic()
            k = j
            if self.core.full and not self._refilling:
                self.train()
        # after an update the rest of its batch is stale and the rollout empty: a checkpoint
        # then holds every step's account (the rollout under way is not in checkpoints)
        if self.updates != updates and self.core.checkpoint_due():
            self.checkpoint()

    def train(self) -> None:
        """Update on the rollout (if it holds 2 steps or more), publish the next version."""
        t = time.perf_counter()
        stats = self.core.update()
        if stats is not None:
            self.metrics("train", updates=self.updates, version=self.version,
                         stale=self.counters["stale"], trained=self.counters["trained"],
                         update_s=time.perf_counter() - t, **stats)  # fmt: skip
        self.publish()

    def stalled(self) -> bool:
        """The rollout holds steps but has not grown for :attr:`rollout_timeout_s`."""
        waited = time.monotonic() - self._grew_at
        return len(self.core.rollout) >= 2 and waited > self.rollout_timeout_s

    def run(self, stop: threading.Event) -> None:
        # a restart: the steps the log holds past the checkpoint count towards the budget;
        # those of the checkpoint's version (its weights, this learner's) go into the
        # rollout, later ones (chosen by weights it never had) are stale. Nothing is
        # published until the refill has numbered the weights past the log's versions.
        if not self.core.pretrained:  # behaviour cloning on the demos, before version 1
            self.pretrain()
        self._refilling = True
        try:
            self.refill()
        finally:
            self._refilling = False
        if self.core.full:
            self.train()
        self.publish()  # version 1, or a new one past the checkpoint's and the log's
        self.presence.beat("running")
        while not stop.is_set():
            self.poll()
            spent = self.transitions >= self.cfg.steps
            if spent and self.published_at != (self.updates, self.transitions):
                self.train()  # the budget's last steps
            elif self.stalled():
                self.counters["short_updates"] += 1
                self.train()  # a robot's share will not come
            b = self.inbox.get(timeout=0.05)
            if b is not None:
                self.take(b)


def main(*args, **kwargs) -> None:
    """``hilserve learner`` for an on-policy job (arguments as :func:`learners.learner.main`)."""
    learner_main(*args, learner_cls=OnPolicyLearner, **kwargs)
