"""The CPU wake-up latency request the robot and actor processes hold (Linux PM QoS)."""

import os
import struct

import pytest

from robot_io.latency import DEVICE, CpuLatencyRequest, current


def test_a_request_that_cannot_be_made_is_inactive_and_says_why(tmp_path):
    req = CpuLatencyRequest(0, path=str(tmp_path / "missing"))
    assert not req.active
    assert "missing" in req.error and "No such file" in req.error
    assert "not requested" in req.describe()
    req.close()  # nothing to release


def test_no_request_and_bad_bounds():
    req = CpuLatencyRequest(None)
    assert not req.active and req.error is None
    assert req.describe() == "cpu latency: no request"
    with pytest.raises(ValueError, match=">= 0"):
        CpuLatencyRequest(-5)


def test_the_bound_is_written_in_the_kernels_binary_form_and_held_until_closed(tmp_path):
    f = tmp_path / "qos"
    f.write_bytes(b"")
    with CpuLatencyRequest(25, path=str(f)) as req:
        assert req.active and req.error is None
        assert f.read_bytes() == struct.pack("i", 25)
        fd = req._fd
        os.fstat(fd)  # still open
    assert not req.active
    with pytest.raises(OSError):
        os.fstat(fd)


@pytest.mark.skipif(not os.access(DEVICE, os.W_OK), reason=f"{DEVICE} is not writable here")
def test_the_kernel_applies_the_request_while_it_is_held():
    before = current()
    assert before is not None
    with CpuLatencyRequest(7) as req:
        assert req.active
        assert current() == min(before, 7)
    assert current() == before
