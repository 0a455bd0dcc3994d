"""The benchmark-only process variants (:mod:`benchmarks.variants`): they behave as the
product options they replace did, and the launcher runs the real ``hilserve`` CLI."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

from mcap.reader import make_reader

from benchmarks import variants
from benchmarks.variants import ToggledRecorder, patch
from robot_io.link import Keys, open_session
from robot_io.messages import Observation, decode, encode

ROOT = Path(__file__).resolve().parents[2]


class DrivenRecorder(ToggledRecorder):
    """Listens while the test says so, instead of by windows of the wall clock."""

    on = True

    def listening(self) -> bool:
        return self.on


def test_a_toggled_recorder_logs_only_while_it_listens(router, tmp_path):
    """Not listening, the writer thread undeclares the subscriber, so nothing is sent to the
    recorder; listening again, it declares it again."""
    endpoint, _ = router
    keys = Keys("toggled")
    rec_session = open_session(endpoint, peer=True)
    rec = DrivenRecorder(rec_session, keys, tmp_path, drain_every_s=0.02)
    peer = open_session(endpoint, peer=True)
    pub = peer.declare_publisher(keys.obs(0))
    time.sleep(1.0)
    for step, listening in enumerate([True, False, True]):
        rec.on = listening
        time.sleep(0.5)  # the writer thread (un)declares its subscriber, the peers learn of it
        pub.put(encode(Observation(episode=0, step=step, obs=[0.0] * 42)))
        time.sleep(0.2)
    files = rec.close()
    pub.undeclare()
    peer.close()
    rec_session.close()
    with open(files[0], "rb") as fh:
        steps = [
            decode(Observation, msg.data).step
            for _, channel, msg in make_reader(fh).iter_messages()
            if channel.topic == keys.obs(0)
        ]
    assert steps == [0, 2]
    assert rec.counters["toggles"] == 2


def test_the_toggle_follows_windows_of_the_wall_clock(monkeypatch):
    rec = object.__new__(ToggledRecorder)  # the window rule alone: no session, no thread
    rec.toggle_s = 2.0
    for now, listening in [(10.0, False), (11.9, False), (12.0, True), (13.5, True)]:
        monkeypatch.setattr(variants, "time", SimpleNamespace(time=lambda now=now: now))
        assert rec.listening() is listening


def test_swapping_between_steps_wakes_no_wait(monkeypatch, router):
    import learners.actor
    import robot_io.recorder
    from learners.config import JobConfig

    monkeypatch.setattr(learners.actor, "Actor", learners.actor.Actor)  # undone after the test
    recorder = robot_io.recorder.Recorder
    monkeypatch.setattr(robot_io.recorder, "Recorder", recorder)
    product = learners.actor.Actor
    patch(swap_between_steps=True)
    assert learners.actor.Actor is not product
    assert robot_io.recorder.Recorder is recorder  # only what was asked for is patched
    endpoint, _ = router
    session = open_session(endpoint)
    try:
        for cls, wakes in [(product, True), (learners.actor.Actor, False)]:
            actor = cls(session, Keys("between"), JobConfig())
            try:
                assert (actor.slot.on_arrival is not None) is wakes
            finally:
                actor.close()
    finally:
        session.close()


def test_the_launcher_runs_the_cli():
    p = subprocess.run(
        [sys.executable, "-m", "benchmarks.variants", "--swap-between-steps", "tasks"],
        capture_output=True, text=True, timeout=300, cwd=ROOT,
    )  # fmt: skip
    assert p.returncode == 0, p.stdout + p.stderr
    assert "lift" in p.stdout and "obs dim" in p.stdout
