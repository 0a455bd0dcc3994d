"""What a job's runner believes of the metrics rows its processes put on the link
(:class:`MetricsGate`): rows with an absurd step or a robot index the job does not have are
dropped and counted, and so are evaluations that are no evaluation, that are not split over
the job's robots, or that name weights the learner never sent. An evaluation of weights
newer than the learner's last heartbeat shows is held, not dropped: on a fast env the actor
evaluates the final weights before the learner's next heartbeat (every 0.5 s) says it sent
them."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable

from learners.config import JobConfig
from learners.evaluation import EvalRow, eval_parts
from robot_io.messages import Metrics

STEP_SLACK = 100
"""A metrics row's step is believed up to this many times the job's budget (a simulated
human counts evaluation observations too); beyond, it is dropped as absurd."""
MAX_HELD_EVALS = 64
"""Evaluations held for the learner's heartbeat to confirm their weights version (more are
judged at once: a flood of rows naming versions never sent cannot grow memory)."""


class MetricsGate:
    """Judges a job's metrics rows. ``published()``: the newest weights version the job's
    learner says (in its heartbeats) it sent; ``counters``: where drops are counted
    (``dropped``, ``dropped.metrics.<why>``)."""

    def __init__(self, spec: JobConfig, published: Callable[[], int], counters: Counter):
        self.spec, self.published, self.counters = spec, published, counters
        self.held: list[Metrics] = []
        """Evaluations of versions the heartbeats do not show yet."""

    def accept(self, m: Metrics, final: bool = False) -> bool:
        """Whether ``m`` is believable; the others are dropped and counted, and never reach
        metrics.jsonl or the job's evaluations. An evaluation of a version the heartbeats do
        not show yet is held (:attr:`held`; False for now) to be judged again by
        :meth:`release`; ``final``: at the job's end, after the last heartbeats, for good."""
        spec, why = self.spec, None
        if not 0 <= m.step <= STEP_SLACK * spec.steps * spec.num_actors:
            why = "step"
        elif not 0 <= m.index < spec.num_actors:
            why = "index"
        elif m.row == "eval" and m.role == "actor":
            row = EvalRow.check(m.values)
            if row is None:
                why = "eval"  # not an evaluation
            elif row.policy_version > self.published():
                if not final and len(self.held) < MAX_HELD_EVALS:
                    self.held.append(m)
                    return False
                why = "eval"  # of a version the learner never sent
            elif row.parts != eval_parts(
                spec.eval.final_episodes if row.final else spec.eval.episodes, spec.num_actors
            ):
                why = "eval"  # not split over this job's robots
        if why is not None:
            self.counters["dropped"] += 1
            self.counters[f"dropped.metrics.{why}"] += 1
        return why is None

    def release(self, final: bool = False) -> list[Metrics]:
        """The held rows that are believable now (``final``: the rest dropped)."""
        held, self.held = self.held, []
        return [m for m in held if self.accept(m, final)]
