"""Waiting on something another thread or process does: poll a condition until a deadline."""

from __future__ import annotations

import time


def wait_for(cond, timeout: float = 30.0, what: str = "the condition", every: float = 0.02):
    """Poll ``cond()`` every ``every`` s until it is truthy and return its value; fail the
    test naming ``what`` (a string, or a callable giving one, e.g. the state seen) after
    ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:g} s waiting for "
                                 f"{what() if callable(what) else what}")  # fmt: skip
        time.sleep(every)
