"""The actor's side of teleoperation: who controls the robot, and what the human commands.

:class:`TeleopArbiter` reads :class:`TeleopCommand` messages on ``teleop/<i>`` and decides:

- one client controls a robot at a time: a command from another client while the controller
  is still active (heard from within ``release_after_s``) is refused, with the reason on
  ``teleop/<i>/status``, unless it sets ``takeover``;
- ``intervene`` held = the human's action is executed (through the safety layer, by the
  actor); if the controller goes silent for ``hold_timeout_s`` while intervening, control
  returns to the policy: the arm never keeps executing a stale human command;
- episode events (``success``, ``failure``, ``reset``) are handed to the actor, which ends
  the episode with that label.

It is polled from the actor's loop (no zenoh calls from callbacks).
"""

from __future__ import annotations

import time
from collections import Counter

import numpy as np
import zenoh

from robot_io.link import Inbox, Keys
from robot_io.messages import TeleopCommand, TeleopStatus, encode


class _ArrivalInbox(Inbox):
    """An inbox whose queue holds ``(arrival time, command)``: a command that waited in the
    queue (the actor was busy, e.g. resetting) must not count as fresh when it is read."""

    def _item(self, msg: TeleopCommand) -> tuple[float, TeleopCommand]:
        return time.monotonic(), msg


class TeleopArbiter:
    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        index: int,
        action_dim: int,
        counters: Counter,
        hold_timeout_s: float = 0.3,
        release_after_s: float = 2.0,
        status_every_s: float = 0.2,
    ):
        self.index, self.action_dim = index, action_dim
        self.counters = counters
        self.hold_timeout_s, self.release_after_s = hold_timeout_s, release_after_s
        self.status_every_s = status_every_s
        self.inbox = _ArrivalInbox(session, keys.teleop(index), TeleopCommand, counters)
        self.status_pub = session.declare_publisher(keys.teleop_status(index))
        self.controller: str | None = None
        self.intervening = False
        self.action: np.ndarray | None = None
        self._last_heard = 0.0
        self._last_cmd = 0.0
        self._last_status = 0.0
        self._seq = 0
        self.episode, self.step = -1, 0
        self.answered: tuple[int, int] | None = None  # (episode, step) of the last answer

    def _status(self, refused: str | None = None, client: str | None = None) -> None:
        self._seq += 1
        msg = TeleopStatus(
            seq=self._seq, robot=self.index, controller=self.controller,
            intervening=self.intervening, episode=self.episode, step=self.step,
            refused=refused, refused_client=client,
        )  # fmt: skip
        self.status_pub.put(encode(msg))
        self._last_status = time.monotonic()

    def poll(self, episode: int = -1, step: int = 0) -> list[str]:
        """Apply the commands that arrived; returns the episode events among them."""
        self.episode, self.step = episode, step
        events: list[str] = []
        changed = False
        for now, cmd in self.inbox.drain():  # `now`: when the command arrived
            if cmd.robot != self.index:
                self.counters["teleop.wrong_robot"] += 1
                continue
            active = self.controller is not None and now - self._last_heard < self.release_after_s
            if active and cmd.client != self.controller and not cmd.takeover:
                self.counters["teleop.refused"] += 1
                self._status(
                    refused=f"robot {self.index} is controlled by {self.controller!r}; "
                    "send takeover=true to take control",
                    client=cmd.client,
                )
                continue
            if cmd.client != self.controller:
                if active:
                    self.counters["teleop.forced_takeovers"] += 1
                self.controller, changed = cmd.client, True
            self._last_heard = now
            a = np.asarray(cmd.action, dtype=np.float32)
            if cmd.intervene and (a.shape != (self.action_dim,) or not np.isfinite(a).all()):
                self.counters["dropped"] += 1
                self.counters["dropped.bad_teleop_action"] += 1
                continue
            if cmd.obs_step is not None:
                self.answered = (cmd.obs_episode, cmd.obs_step)
            if cmd.intervene:
                if not self.intervening:
                    self.counters["teleop.takeovers"] += 1
                    changed = True
                self.intervening, self.action, self._last_cmd = True, a, now
            elif self.intervening:
                self.intervening, self.action, changed = False, None, True
            if cmd.event is not None:
                events.append(cmd.event)
        now = time.monotonic()
        if self.intervening and now - self._last_cmd > self.hold_timeout_s:  # stale: let go
            self.intervening, self.action, changed = False, None, True
            self.counters["teleop.timeouts"] += 1
        if self.controller is not None and now - self._last_heard > self.release_after_s:
            self.controller, changed = None, True
        if changed or now - self._last_status >= self.status_every_s:
            self._status()
        return events

    def wait_answer(self, episode: int, step: int) -> list[str]:
        """Lockstep: while a client that answers observations intervenes, wait (at most the
        hold timeout, after which control returns to the policy) for its answer to
        ``(episode, step)``. Returns the episode events that arrived meanwhile."""
        events: list[str] = []
        t0 = time.monotonic()
        while self.intervening and self.answered is not None and self.answered != (episode, step):
            if time.monotonic() - t0 > self.hold_timeout_s:
                self.counters["teleop.answer_timeouts"] += 1
                break
            time.sleep(0.0002)
            events += self.poll(episode, step)
        return events

    def human_action(self) -> np.ndarray | None:
        return self.action if self.intervening else None

    def close(self) -> None:
        self.inbox.close()
        self.status_pub.undeclare()
