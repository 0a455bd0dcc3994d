"""Benchmark-only variants of a job's processes, kept out of the product: this launcher
patches the product's classes, then runs the ``hilserve`` command line with the remaining
arguments, so that a benchmark row can start one process of a job otherwise unchanged.

- ``--swap-between-steps``: the actor loads new weights only between steps, as hilserve did
  before it loaded them while waiting for the robot (:func:`between_steps`): their arrival no
  longer wakes the wait for an observation or a reset's reply.
- ``--record-toggle-s S``: the recorder listens only in alternate windows of ``S`` seconds
  of the wall clock (:class:`ToggledRecorder`), so that one run measures its cost, window
  against window (:mod:`benchmarks.link_recorder`).

A job's argv (:func:`service.runner.role_commands`) starts with ``base``; a benchmark passes
``base=[sys.executable, "-m", "benchmarks.variants", *options]`` for the process it varies.

    .venv/bin/python -m benchmarks.variants [--swap-between-steps] [--record-toggle-s S]
        <hilserve command and args...>
"""

from __future__ import annotations

import argparse
import functools
import time

from robot_io.recorder import Recorder


def between_steps(actor_cls: type) -> type:
    """A subclass of the actor class ``actor_cls`` whose weights wake no wait: in lockstep
    its waits end only with an observation or a reply, and weights are swapped in between
    steps."""

    class BetweenSteps(actor_cls):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.slot.on_arrival = None

    BetweenSteps.__name__ = BetweenSteps.__qualname__ = f"{actor_cls.__name__}BetweenSteps"
    return BetweenSteps


class ToggledRecorder(Recorder):
    """A recorder that listens in even windows of ``toggle_s`` seconds of the wall clock
    (``time.time() // toggle_s``) and not in the odd ones: out of them its subscriber is
    undeclared, so the job's peers send it nothing. The writer thread, the only one that
    touches the subscriber, flips it at each drain that finds the window changed, after
    writing what had arrived; ``counters["toggles"]`` counts the flips."""

    def __init__(self, *args, toggle_s: float = 2.0, **kwargs):
        self.toggle_s = toggle_s  # before the writer thread starts, in super().__init__
        super().__init__(*args, **kwargs)

    def listening(self) -> bool:
        """Whether this window of the wall clock is one to listen in."""
        return int(time.time() // self.toggle_s) % 2 == 0

    def drain(self) -> int:
        n = super().drain()
        if self.listening() != (self._sub is not None):
            if self._sub is None:
                self._sub = self._subscribe()
            else:
                sub, self._sub = self._sub, None
                sub.undeclare()
            self.counters["toggles"] += 1
        return n


def patch(swap_between_steps: bool = False, record_toggle_s: float | None = None) -> None:
    """Replace the product's classes, where the processes build them by their module-global
    names (:func:`learners.actor.main`, :func:`robot_io.recorder.main`)."""
    if swap_between_steps:
        import learners.actor

        learners.actor.Actor = between_steps(learners.actor.Actor)
    if record_toggle_s:
        import robot_io.recorder

        robot_io.recorder.Recorder = functools.partial(ToggledRecorder, toggle_s=record_toggle_s)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.variants",
        description=__doc__,
        formatter_class=argparse.RawTextHelpFormatter,
    )
    ap.add_argument("--swap-between-steps", action="store_true")
    ap.add_argument("--record-toggle-s", type=float, default=None, metavar="S")
    ap.add_argument("command", nargs=argparse.REMAINDER, help="hilserve's command and args")
    args = ap.parse_args(argv)
    patch(args.swap_between_steps, args.record_toggle_s)
    from service.cli import app

    app(args=args.command, prog_name="hilserve")


if __name__ == "__main__":
    main()
