"""CPU placement (robot_io.cpus): the plan, CPU lists, and threads really moved."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from robot_io import cpus
from robot_io.link import Keys, free_port, open_router
from robot_io.liveness import LivenessMonitor

needs_two = pytest.mark.skipif(
    not cpus.supported() or len(cpus.available()) < 2, reason="needs sched_setaffinity, 2 CPUs"
)


def allowed(tid: int, pid: int | None = None) -> set[int]:
    path = f"/proc/{pid or os.getpid()}/task/{tid}/status"
    line = next(x for x in Path(path).read_text().splitlines() if x.startswith("Cpus_allowed_list"))
    return cpus.parse(line.split(":", 1)[1])


def test_plan_gives_robots_the_last_cores_and_needs_one_to_spare():
    if not cpus.supported():
        pytest.skip("no sched_setaffinity")
    assert cpus.plan(1, {0, 1}) == cpus.Placement(control=(1,), shared=(0,))
    assert cpus.plan(2, {0, 1, 2, 3}) == cpus.Placement(control=(3, 2), shared=(0, 1))
    assert cpus.plan(1, {0, 2, 5}) == cpus.Placement(control=(5,), shared=(0, 2))
    assert cpus.plan(1, {0}) is None
    assert cpus.plan(2, {0, 1}) is None
    assert cpus.plan(1, {0, 1}, shared_min=2) is None  # "auto": two cores left to share
    assert cpus.plan(1, {0, 1, 2}, shared_min=2) == cpus.Placement(control=(2,), shared=(0, 1))
    with pytest.raises(ValueError, match="num_robots must be >= 1"):
        cpus.plan(0, {0, 1})


def test_cpu_lists_parse_as_linux_writes_them_and_bad_ones_are_refused():
    assert cpus.parse("0") == {0}
    assert cpus.parse("0,2") == {0, 2}
    assert cpus.parse("0-3,6") == {0, 1, 2, 3, 6}
    assert cpus.format_cpus({3, 0, 1}) == "0,1,3"
    for bad in ("a", "3-1", "", "1,,2"):
        with pytest.raises(ValueError, match="not a CPU list"):
            cpus.parse(bad)
    with pytest.raises(ValueError, match="no such CPUs here: 4096"):
        cpus.restrict_process({4096})


@needs_two
def test_restricted_moves_every_thread_and_gives_them_back():
    before = cpus.available()
    go, done = threading.Event(), threading.Event()
    tids = []

    def worker():
        tids.append(threading.get_native_id())
        go.set()
        done.wait(10)

    t = threading.Thread(target=worker)
    t.start()
    go.wait(5)
    try:
        with cpus.restricted({0}):
            assert allowed(threading.get_native_id()) == {0}
            assert allowed(tids[0]) == {0}  # a thread that already ran moves too
        assert allowed(threading.get_native_id()) == before
        assert allowed(tids[0]) == before
    finally:
        done.set()
        t.join()


@needs_two
def test_pin_thread_moves_only_the_calling_thread():
    before = cpus.available()
    seen = {}

    def worker():
        cpus.pin_thread(1)
        seen["tid"] = threading.get_native_id()
        seen["own"] = allowed(seen["tid"])

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert seen["own"] == {1}
    assert allowed(threading.get_native_id()) == before


@needs_two
def test_a_placed_robot_runs_its_loop_alone_on_its_core(tmp_path):
    """A real robot process with the runner's arguments: once it serves, its loop thread
    may run on CPU 1 only, and each of its other threads (zenoh's, the inbox's waker) on
    CPU 0 only."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(endpoint)
    keys = Keys("cpus")
    monitor = LivenessMonitor(router, keys)
    argv = [
        sys.executable, "-m", "service.cli", "robot", "--job", "cpus", "--connect", endpoint,
        "--cpus", "0", "--control-cpu", "1",
    ]  # fmt: skip
    p = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # serving: its loop's heartbeats come
            assert p.poll() is None, p.stderr.read().decode()
            beat = monitor.heartbeat("robot/0")
            if beat is not None and "control_cpu" in beat.counters:
                break
            time.sleep(0.05)
        assert monitor.state("robot/0") == "alive"
        assert monitor.heartbeat("robot/0").counters["control_cpu"] == 1
        threads = [int(t) for t in os.listdir(f"/proc/{p.pid}/task")]
        assert len(threads) > 3  # zenoh's runtime threads as well as the loop
        assert allowed(p.pid, p.pid) == {1}
        assert all(allowed(t, p.pid) == {0} for t in threads if t != p.pid)
    finally:
        p.terminate()
        p.wait(30)
        monitor.close()
        router.close()


def test_the_robot_cli_refuses_a_cpu_it_does_not_have():
    for args, msg in (
        (["--control-cpu", "4096"], "--control-cpu 4096: this machine has CPUs"),
        (["--cpus", "x"], "--cpus x: not a CPU list"),
    ):
        out = subprocess.run(
            [sys.executable, "-m", "service.cli", "robot", "--job", "j", *args],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert out.returncode != 0
        assert msg in out.stdout + out.stderr
