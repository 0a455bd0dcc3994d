"""A Linux PM QoS request for CPU wake-up latency, held while a robot or actor process runs.

In lockstep the robot and actor processes take turns. Each waits while the other works:
the actor for about 6 ms of env step, the robot for less than a millisecond of link and
policy. An idle CPU sleeps, and on the 2-core VM these figures come from, it also runs
slowly after it wakes. Measured by ``python -m benchmarks.link`` (its idle-penalty and
actor-overhead parts; figures in docs/BENCHMARKS.md): ``env.step`` took 0.3-0.5 ms longer
after a sleep than back to back, the policy several times as long, and each zenoh transit
about twice as long as with the CPUs kept awake.

A process that writes a latency bound to ``/dev/cpu_dma_latency``, and keeps the file
open, stops the idle CPUs from entering states that take longer than that to leave. With
0 they poll instead of sleeping, which is what real-time control setups do
(``cyclictest`` does it by default). The kernel applies the smallest bound of all the
requests and drops a request when its file is closed, also when the process dies.

Writing the file needs root, or a udev rule that grants access. Without it,
:class:`CpuLatencyRequest` is inactive and says why; the process runs as before.
"""

from __future__ import annotations

import os
import struct

DEVICE = "/dev/cpu_dma_latency"


class CpuLatencyRequest:
    """Hold a CPU wake-up latency bound of ``us`` microseconds until :meth:`close`.

    ``us`` None makes no request. A request that cannot be made (no such device, no
    permission) leaves :attr:`active` False and the reason in :attr:`error`.
    """

    def __init__(self, us: int | None = 0, path: str = DEVICE):
        self.us, self.path = us, path
        self.error: str | None = None
        self._fd: int | None = None
        if us is None:
            return
        if us < 0:
            raise ValueError(f"cpu latency must be >= 0 us, not {us}")
        try:
            fd = os.open(path, os.O_WRONLY)
        except OSError as e:
            self.error = f"{path}: {e.strerror}"
            return
        try:
            os.write(fd, struct.pack("i", us))  # the kernel's binary form: a 32-bit int
        except OSError as e:
            os.close(fd)
            self.error = f"{path}: {e.strerror}"
            return
        self._fd = fd

    @property
    def active(self) -> bool:
        return self._fd is not None

    def describe(self) -> str:
        if self.us is None:
            return "cpu latency: no request"
        if self.active:
            return f"cpu latency: {self.us} us requested ({self.path})"
        return f"cpu latency: {self.us} us not requested ({self.error})"

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> CpuLatencyRequest:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def current(path: str = DEVICE) -> int | None:
    """The bound the kernel applies now (the smallest request), or None if unreadable."""
    try:
        with open(path, "rb") as f:
            return struct.unpack("i", f.read(4))[0]
    except OSError:
        return None
