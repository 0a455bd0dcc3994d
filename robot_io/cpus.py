"""CPU placement for a job's processes: each robot's control loop on a core of its own.

In lockstep the robot's loop thread steps the simulation about 85% of the time, and every
other thread of a job (the actor, the recorder, zenoh's I/O threads, the learner) wakes up
around it. Left to the scheduler, those threads land on the robot's core between and
during its steps, and its ``env.step`` ran 0.5-1.5 ms (10-25%) slower than in a bare loop
(``benchmarks.link``, figures in docs/BENCHMARKS.md). A real arm's driver is placed the
same way: its servo thread gets a core, and everything else shares the rest.

:func:`plan` picks the cores. With placement on, the runner passes ``--cpus`` (the shared
cores) to every process and ``--control-cpu`` to each robot. A process restricts all of its
threads to the shared cores before it opens zenoh (:func:`restrict_process`), so zenoh's
threads start there. A robot then moves its control loop alone onto its own core
(:func:`pin_thread`) just before the loop starts.

Linux only (``os.sched_setaffinity``). Elsewhere, or with fewer cores than the robots plus
the shared cores a placement asks for (:data:`SHARED_MIN`), :func:`plan` returns None and
nothing is placed.
"""

from __future__ import annotations

import os
from contextlib import contextmanager, suppress
from dataclasses import dataclass

PLACEMENTS = ("auto", "isolate", "none")
"""A job's ``cpu_placement``. "isolate": each robot's control loop gets a core of its own
where the machine has at least robots + 1 cores. "auto" (the default): the same where it
has robots + 2, so that the job's other threads, the learner's among them, share at least
two cores. "none": the scheduler places every thread.

Why "auto" leaves a 2-core machine alone: there the learner would share one core with the
actor, recorder and router. In the demo job (30,000 steps, 2026-12-16) the actor finished
its steps 46 s sooner placed than unplaced, but the learner fell behind: 2m04s from the
last step to the job's end, against 1m05s. The job took 8m00s against 7m47s."""

SHARED_MIN = {"isolate": 1, "auto": 2}
"""Cores each placement wants left to share, beyond the robots' own."""


@dataclass(frozen=True)
class Placement:
    control: tuple[int, ...]
    """Robot i's control loop runs alone on ``control[i]``."""
    shared: tuple[int, ...]
    """Every other thread of the job runs on these."""


def supported() -> bool:
    return hasattr(os, "sched_setaffinity") and os.path.isdir("/proc/self/task")


def available() -> set[int]:
    """The CPUs this process may run on."""
    if hasattr(os, "sched_getaffinity"):
        return set(os.sched_getaffinity(0))
    return set(range(os.cpu_count() or 1))


def needed(num_robots: int, shared_min: int = 1) -> int:
    """How many CPUs :func:`plan` needs to place ``num_robots`` robots."""
    return num_robots + max(shared_min, 1)


def plan(num_robots: int, cpus: set[int] | None = None, shared_min: int = 1) -> Placement | None:
    """The highest-numbered CPUs for the robots' control loops, the rest shared; None where
    placement is unsupported or fewer than ``num_robots + shared_min`` CPUs are available."""
    if num_robots < 1:
        raise ValueError(f"num_robots must be >= 1, not {num_robots}")
    if not supported():
        return None
    cpus = sorted(available() if cpus is None else cpus)
    if len(cpus) < needed(num_robots, shared_min):
        return None
    return Placement(control=tuple(cpus[::-1][:num_robots]), shared=tuple(cpus[:-num_robots]))


def parse(text: str) -> set[int]:
    """A CPU list as Linux writes them: ``"0"``, ``"0,2"``, ``"0-3,6"``."""
    out: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        try:
            if "-" in part:
                lo, hi = (int(x) for x in part.split("-", 1))
                if lo > hi:
                    raise ValueError
                out.update(range(lo, hi + 1))
            else:
                out.add(int(part))
        except ValueError:
            raise ValueError(f"not a CPU list: {text!r} (e.g. 0 or 0,2 or 0-3)") from None
    if any(c < 0 for c in out):
        raise ValueError(f"not a CPU list: {text!r} (CPUs are numbered from 0)")
    return out


def format_cpus(cpus) -> str:
    return ",".join(str(c) for c in sorted(cpus))


def _threads() -> list[int]:
    return [int(t) for t in os.listdir("/proc/self/task")]


def restrict_process(cpus: set[int]) -> None:
    """Run every thread of this process, and the threads they start, on ``cpus``."""
    cpus = set(cpus)
    missing = cpus - set(range(os.cpu_count() or 1))
    if not cpus or missing:
        raise ValueError(f"no such CPUs here: {format_cpus(missing) or 'none given'}")
    for tid in _threads():
        with suppress(ProcessLookupError):  # the thread ended meanwhile
            os.sched_setaffinity(tid, cpus)


def pin_thread(cpu: int) -> None:
    """Run the calling thread on ``cpu`` only; the process's other threads keep theirs."""
    os.sched_setaffinity(0, {cpu})


@contextmanager
def restricted(cpus: set[int] | None):
    """Restrict this process's threads to ``cpus`` (None: no change) for the block, then let
    every thread run on the CPUs the process had before."""
    if cpus is None:
        yield
        return
    before = available()
    restrict_process(cpus)
    try:
        yield
    finally:
        restrict_process(before)
