"""The client side of the robot protocol and of the weights channel: what an actor (or any
other program that drives a robot) holds on the link.

- :class:`RobotClient`: ``reset`` (a query on ``robot/<i>/reset``) and ``step`` (a command
  on ``robot/<i>/cmd``, then the observation of that step on ``robot/<i>/obs``);
- :class:`PolicySlot`: the newest :class:`PolicyWeights` that arrived on ``policy`` (the
  newest version wins, as LeRobot's ``get_last_item_from_queue``).
"""

from __future__ import annotations

import queue
import threading
import time
from collections import Counter

import numpy as np
import zenoh

from robot_io.link import Inbox, Keys, decode_counted, hot_inbox
from robot_io.messages import (
    ActionCommand,
    Observation,
    PolicyWeights,
    ResetRequest,
    encode,
    floats,
)

REFRESH_S = 0.001
"""Realtime pacing: how often the actor looks for a newer human command while it waits for
the robot's next observation (a newer one is forwarded at once)."""


class RobotUnavailable(RuntimeError):
    pass


RETRY_S = 0.1
"""How long a reset waits before asking again when its query ended at once."""


class RobotClient:
    """The actor's view of one robot: ``reset`` (a query) and ``step`` (command -> obs)."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        index: int,
        counters: Counter,
        realtime: bool = False,
        obs_dim: int | None = None,
        first_timeout: float = 0.0,
    ):
        """``obs_dim``: observations of another length are dropped and counted (a robot of
        another task, or a forged message, must not reach the policy). ``first_timeout``:
        the least a reset waits until the robot has answered one (a robot process started
        beside its actor is still importing its simulator and building its model)."""
        self.session, self.keys, self.index = session, keys, index
        self.counters = counters
        self.first_timeout = first_timeout
        self.answered = False
        """Whether the robot has answered a reset yet."""
        self.obs_dim = obs_dim
        # lockstep: each step waits on its observation, so the wait blocks on a channel (one
        # wake-up per observation); realtime polls its teleop refresh every REFRESH_S
        inbox = Inbox if realtime else hot_inbox
        self.obs_in = inbox(session, keys.obs(index), Observation, counters)
        self.cmd_pub = session.declare_publisher(
            keys.cmd(index), congestion_control=zenoh.CongestionControl.BLOCK
        )
        self._seq = 0
        self._replies: queue.SimpleQueue | None = None  # a reset's, while it waits for them

    def reset(self, episode: int, seed: int, timeout: float, idle=None) -> Observation:
        """Ask the robot to reset (a query) and wait for its first observation. ``idle()``
        is called whenever :meth:`wake` is called while no reply has come."""
        self._seq += 1
        req = ResetRequest(seq=self._seq, robot=self.index, episode=episode, seed=seed)
        if not self.answered:
            timeout = max(timeout, self.first_timeout)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            asked = time.monotonic()
            for reply in self._query(encode(req), min(timeout, 5.0), idle):
                if reply.ok is None:
                    raise RobotUnavailable(f"reset refused: {reply.err.payload.to_string()}")
                obs, _ = decode_counted(Observation, reply.ok.payload.to_bytes(), self.counters)
                if obs is None:
                    continue
                if obs.episode == episode and obs.step == 0 and self._fits(obs):
                    self.obs_in.drain()  # the published copy of this reply, and older ones
                    self.answered = True
                    return obs
            self.counters["reset_retries"] += 1
            if time.monotonic() - asked < RETRY_S:
                # zenoh ends a query at once while this session knows no robot's queryable
                # (its declaration still on the way): wait, and keep the caller's loop alive
                if idle is not None:
                    idle()
                time.sleep(RETRY_S)
        raise RobotUnavailable(f"robot {self.index}: no reply to reset within {timeout:.0f} s")

    def _query(self, payload: bytes, timeout: float, idle):
        """The reset query's replies as they come, until zenoh ends the query. They arrive
        in a queue (put by zenoh's callback, no zenoh call in it), which :meth:`wake` can
        end a wait in."""
        done = object()
        replies: queue.SimpleQueue = queue.SimpleQueue()
        self._replies = replies
        try:
            self.session.get(
                self.keys.reset(self.index),
                zenoh.handlers.Callback(replies.put, lambda: replies.put(done)),
                payload=payload,
                timeout=timeout,
            )
            end = time.monotonic() + timeout + 5.0  # zenoh ends it at ``timeout``
            while (left := end - time.monotonic()) > 0:
                try:
                    reply = replies.get(timeout=left)
                except queue.Empty:
                    return
                if reply is done:
                    return
                if reply is None:  # woken
                    if idle is not None:
                        idle()
                    continue
                yield reply
        finally:
            self._replies = None

    def _fits(self, obs: Observation) -> bool:
        if self.obs_dim is None or len(obs.obs) == self.obs_dim:
            return True
        self.counters["dropped"] += 1
        self.counters["dropped.observation.shape"] += 1
        return False

    def _send(self, episode, step, action, source, version) -> None:
        self._seq += 1
        cmd = ActionCommand(
            seq=self._seq,
            robot=self.index,
            episode=episode,
            step=step,
            action=floats(action),
            source=source,
            policy_version=version,
        )
        self.cmd_pub.put(encode(cmd))

    def step(
        self,
        episode: int,
        step: int,
        action: np.ndarray,
        source: str,
        version: int,
        timeout: float,
        refresh=None,
        idle=None,
    ) -> Observation:
        """Command ``step`` and wait for its observation. ``refresh()`` (realtime pacing) is
        called every ``REFRESH_S`` while waiting; a newer action it returns is sent at once,
        and the robot, holding the newest command, executes it at its next control slot.
        ``idle()`` is called whenever the wait is woken without an observation: by the
        ``REFRESH_S`` tick, or by :meth:`wake` (the actor's, when new weights arrive)."""
        self._send(episode, step, action, source, version)
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            obs = self.obs_in.get(timeout=min(left, REFRESH_S) if refresh else left)
            if obs is None:
                if idle is not None:
                    idle()
                if refresh is not None and (newer := refresh()) is not None:
                    self._send(episode, step, newer[0], newer[1], version)
                    self.counters["refreshed_cmds"] += 1
                continue
            if obs.episode == episode and obs.step == step and self._fits(obs):
                # published (robot clock) -> in this loop: the link's one-way cost
                self.counters["obs_transit_us"] += int((time.time() - obs.stamp) * 1e6)
                return obs
            self.counters["stale_obs"] += 1
        raise RobotUnavailable(f"robot {self.index}: no observation for step {step}")

    def wake(self) -> None:
        """End the current (or next) wait in :meth:`step`, or the current one in
        :meth:`reset`, for a call of its ``idle`` (safe from a zenoh callback)."""
        self.obs_in.wake()
        if (replies := self._replies) is not None:
            replies.put(None)

    def close(self) -> None:
        self.obs_in.close()
        self.cmd_pub.undeclare()


class PolicySlot:
    """Keeps only the newest :class:`PolicyWeights` that arrived (decoded in the callback)."""

    def __init__(
        self, session: zenoh.Session, keys: Keys, counters: Counter, on_arrival=None, accept=None
    ):
        self.counters = counters
        self.on_arrival = on_arrival
        """Called (in zenoh's callback thread, without the lock) when newer weights arrive."""
        self.accept = accept
        """``accept(msg) -> bool``: weights that do not fit the job's actor are dropped and
        counted (``dropped.policy_weights.unfit``), never kept as the newest."""
        self._lock = threading.Lock()
        self._latest: PolicyWeights | None = None
        self._arrived = 0.0
        self.session, self.key = session, keys.policy
        self._sub = session.declare_subscriber(keys.policy, self._on_sample)

    def query(self, timeout: float = 1.0) -> None:
        """Ask the learner for its current weights (for an actor that joined late)."""
        for reply in self.session.get(self.key, timeout=timeout):
            if reply.ok is not None:
                self.offer(reply.ok.payload.to_bytes())

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self.offer(sample.payload.to_bytes())

    def offer(self, payload: bytes) -> None:
        msg, _ = decode_counted(PolicyWeights, payload, self.counters)
        if msg is None:
            return
        if self.accept is not None and not self.accept(msg):
            self.counters["dropped"] += 1
            self.counters["dropped.policy_weights.unfit"] += 1
            return
        with self._lock:
            newer = self._latest is None or msg.version > self._latest.version
            if newer:
                self._latest, self._arrived = msg, time.time()
            else:
                self.counters["policy_superseded"] += 1
        if newer and self.on_arrival is not None:
            self.on_arrival()

    def take(self, newer_than: int) -> PolicyWeights | None:
        got = self.take_timed(newer_than)
        return None if got is None else got[0]

    def take_timed(self, newer_than: int) -> tuple[PolicyWeights, float] | None:
        """The newest weights if newer than ``newer_than``, with the wall-clock time they
        arrived here (decoded)."""
        with self._lock:
            if self._latest is not None and self._latest.version > newer_than:
                return self._latest, self._arrived
        return None

    def close(self) -> None:
        self._sub.undeclare()
