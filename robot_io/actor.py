"""The actor process: drives a robot over the link with the newest policy.

Per step: swap in newer weights if any arrived (the newest version wins), act (CPU, batch 1,
no autograd; stochastic while training, deterministic in evaluation), pass the action through
the :class:`SafetyLayer`, command the robot, and build the transition from the observation
the robot returns (with the action the robot says it executed). Weights that arrive while the
actor waits for a step's observation or a reset's reply wake the wait and are swapped in
there, while the arm moves; the transition keeps the version that chose its action.
Transitions go to the learner in batches whose ``first`` field numbers them, so the learner
can count losses.

The actor owns the episode schedule: training episodes until ``steps`` env steps, a
deterministic evaluation of ``eval_episodes`` every ``eval_every`` steps (at the next episode
boundary) on the same fixed seeds as :func:`learners.trainer.evaluate`, and a final one with
``final_eval_episodes`` once the learner has consumed every transition sent.
"""

from __future__ import annotations

import queue
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import torch
import zenoh
from torch import nn

from learners.inference import fast_policy
from robot_io.link import (
    Inbox,
    Keys,
    Presence,
    decode_counted,
    hot_inbox,
    process_usage,
)
from robot_io.messages import (
    ActionCommand,
    Metrics,
    Observation,
    PolicyWeights,
    ResetRequest,
    TransitionBatch,
    encode,
    floats,
)
from robot_io.safety import SafetyConfig, SafetyLayer
from robot_io.tasks import (
    EVAL_EPISODE_BASE,
    EVAL_SEED_BASE,
    TaskSpec,
    get_task,
    train_seed_base,
)
from robot_io.teleop import TeleopArbiter

REFRESH_S = 0.001
"""Realtime pacing: how often the actor looks for a newer human command while it waits for
the robot's next observation (a newer one is forwarded at once)."""


class RobotUnavailable(RuntimeError):
    pass


@dataclass
class ActorConfig:
    task: str = "lift"
    steps: int = 30_000
    """Training env steps (evaluation steps are not counted)."""
    seed: int = 0
    eval_every: int = 2_500
    eval_episodes: int = 20
    final_eval_episodes: int = 50
    eval_at_start: bool = True
    batch_size: int = 64
    """Transitions per batch sent to the learner (also flushed at each episode end)."""
    random_steps: int = 0
    """Uniform random actions for the first steps (also used while no policy has arrived)."""
    wait_for_policy: bool = True
    """Wait for the learner's first weights (after its demo pre-training) before acting."""
    policy_timeout_s: float = 600.0
    step_timeout_s: float = 10.0
    final_sync_timeout_s: float = 300.0
    """How long the final evaluation waits for weights that cover every transition sent."""
    teleop_hold_timeout_s: float = 0.3
    """A teleop client silent this long while intervening hands control back to the policy."""
    swap_while_stepping: bool = True
    """Weights that arrive while the actor waits for a step's observation (or a reset's
    reply) are loaded at once, while the arm moves. False: only between steps (hilserve
    before 2026-12-16)."""
    safety: SafetyConfig = field(default_factory=SafetyConfig)


class RobotClient:
    """The actor's view of one robot: ``reset`` (a query) and ``step`` (command -> obs)."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        index: int,
        counters: Counter,
        realtime: bool = False,
    ):
        self.session, self.keys, self.index = session, keys, index
        self.counters = counters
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
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for reply in self._query(encode(req), min(timeout, 5.0), idle):
                if reply.ok is None:
                    raise RobotUnavailable(f"reset refused: {reply.err.payload.to_string()}")
                obs, _ = decode_counted(Observation, reply.ok.payload.to_bytes(), self.counters)
                if obs is None:
                    continue
                if obs.episode == episode and obs.step == 0:
                    self.obs_in.drain()  # the published copy of this reply, and older ones
                    return obs
            self.counters["reset_retries"] += 1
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
            if obs.episode == episode and obs.step == step:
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

    def __init__(self, session: zenoh.Session, keys: Keys, counters: Counter, on_arrival=None):
        self.counters = counters
        self.on_arrival = on_arrival
        """Called (in zenoh's callback thread, without the lock) when newer weights arrive."""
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


def _percentiles(xs: list[float]) -> dict[str, float] | None:
    if not xs:
        return None
    a = np.asarray(xs) * 1e3
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "n": len(xs)}


def load_policy(msg: PolicyWeights, into: nn.Module | None = None):
    """The actor module ``msg`` carries. With ``into``, a module of the same configuration,
    its weights are overwritten in place instead, so views of them, as
    :mod:`learners.inference` holds, stay valid. No module is built: for the default actor,
    0.22 ms instead of 1.09 ms back to back (and 1.6-1.8 ms a swap inside the actor loop)."""
    from safetensors.torch import load

    from learners.networks import build_actor

    if into is not None and into.config() == msg.config:
        with torch.no_grad():
            into.load_state_dict(load(msg.data))
        return into
    actor = build_actor(msg.config)
    actor.load_state_dict(load(msg.data))
    actor.eval().requires_grad_(False)
    return actor


class Actor:
    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        cfg: ActorConfig,
        index: int = 0,
        robot: int | None = None,
        realtime: bool = False,
    ):
        self.cfg, self.index, self.realtime = cfg, index, realtime
        self.spec: TaskSpec = get_task(cfg.task)
        self.counters: Counter = Counter()
        self.robot = RobotClient(
            session, keys, index if robot is None else robot, self.counters, realtime
        )
        self.safety = SafetyLayer(self.spec, cfg.safety, self.counters)
        self.teleop = TeleopArbiter(
            session, keys, self.robot.index, self.spec.action_dim, self.counters,
            hold_timeout_s=cfg.teleop_hold_timeout_s,
        )  # fmt: skip
        # weights that arrive while a step is under way wake its wait and are swapped in
        # there, while the arm moves, instead of after the step
        wake = self.robot.wake if cfg.swap_while_stepping else None
        self.slot = PolicySlot(session, keys, self.counters, on_arrival=wake)
        self.tr_pub = session.declare_publisher(
            keys.transitions, congestion_control=zenoh.CongestionControl.BLOCK
        )
        self.metrics_pub = session.declare_publisher(
            keys.metrics("actor"), congestion_control=zenoh.CongestionControl.BLOCK
        )
        self.presence = Presence(session, keys, "actor", index, counters=self.counters)
        self.policy = None  # what acts: the module, or its numpy form (learners.inference)
        self._module: nn.Module | None = None
        self.version = 0
        # publish -> in use, and publish -> arrived here (decoded); the rest is the wait for
        # the actor's thread: the end of an action's computation, a reset or an evaluation
        self.swap_latencies: list[float] = []
        self.swap_delivery: list[float] = []
        self.rng = np.random.default_rng(cfg.seed + 7919 * index)
        # the policy's exploration noise, one stream across weight swaps
        self.noise_rng = np.random.default_rng([cfg.seed, index, 1])
        self.train_steps = 0
        self.sent = 0  # transitions numbered 0 .. sent-1 have been published
        self._batch: list[tuple] = []
        self._seq = Counter()

    # -- plumbing -----------------------------------------------------------------------
    def _next_seq(self, what: str) -> int:
        self._seq[what] += 1
        return self._seq[what]

    def publish_metrics(self, row: str, step: int, **values) -> None:
        msg = Metrics(
            seq=self._next_seq("metrics"),
            role="actor",
            index=self.index,
            row=row,
            step=step,
            values=values,
        )
        self.metrics_pub.put(encode(msg))

    def maybe_swap(self) -> None:
        got = self.slot.take_timed(self.version)
        if got is None:
            return
        msg, arrived = got
        module = load_policy(msg, into=self._module)
        if module is not self._module:
            self._module, self.policy = module, fast_policy(module, self.noise_rng)
        self.version = msg.version
        self.counters["policy_swaps"] += 1
        self.swap_latencies.append(time.time() - msg.stamp)
        self.swap_delivery.append(arrived - msg.stamp)

    def flush(self) -> None:
        if not self._batch:
            return
        cols = list(zip(*self._batch, strict=True))
        msg = TransitionBatch(
            seq=self._next_seq("transitions"),
            actor=self.index,
            first=self.sent,
            obs=list(cols[0]),
            action=list(cols[1]),
            reward=list(cols[2]),
            next_obs=list(cols[3]),
            terminated=list(cols[4]),
            truncated=list(cols[5]),
            is_intervention=list(cols[6]),
            policy_version=list(cols[7]),
            episode=list(cols[8]),
            step=list(cols[9]),
        )
        self.tr_pub.put(encode(msg))
        self.sent += len(self._batch)
        self.counters["transitions_sent"] = self.sent
        self._batch.clear()

    def _act(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        if self.policy is None or (not deterministic and self.train_steps < self.cfg.random_steps):
            return self.rng.uniform(-1.0, 1.0, self.spec.action_dim).astype(np.float32)
        if isinstance(self.policy, nn.Module):  # no numpy form (learners.inference)
            with torch.inference_mode():
                return self.policy.act(obs, deterministic=deterministic)
        return self.policy.act(obs, deterministic=deterministic)

    # -- episodes -----------------------------------------------------------------------
    def episode(self, episode: int, seed: int, train: bool) -> dict:
        """One episode. In training episodes a teleop client may take over: its actions are
        executed (through the safety layer) and recorded with ``is_intervention``; its
        episode labels override the task's success flag and end the episode."""
        cfg = self.cfg
        t0 = time.time()
        swap = self.maybe_swap if train and cfg.swap_while_stepping else None
        o = self.robot.reset(episode, seed, cfg.step_timeout_s, idle=swap)
        ret, steps = 0.0, 0
        interventions, takeovers0 = 0, self.counters["teleop.takeovers"]
        label: str | None = None
        while True:
            self.presence.beat()
            events = self.teleop.poll(episode, o.step)
            if train and not self.realtime:  # a human in the loop: wait for its answer
                events += self.teleop.wait_answer(episode, o.step)
            human = self.teleop.human_action() if train else None
            if train:
                self.maybe_swap()
                label = next((e for e in events if e in ("success", "failure", "reset")), None)
            obs = np.asarray(o.obs, dtype=np.float32)
            if human is not None:
                action, source = self.safety(obs, human), "human"
                interventions += 1
            else:
                action = self.safety(obs, self._act(obs, deterministic=not train))
                source = "policy" if train else "eval"
            t = time.perf_counter()
            refresh = self._teleop_refresh(episode, o, action) if self.realtime and train else None
            version = self.version  # the step's wait may swap in newer weights
            nxt = self.robot.step(
                episode, o.step + 1, action, source, version, cfg.step_timeout_s, refresh,
                idle=swap,
            )  # fmt: skip
            self.counters["robot_wait_us"] += int((time.perf_counter() - t) * 1e6)
            reward, terminated, truncated = nxt.reward, nxt.terminated, nxt.truncated
            if label == "success":  # the human's label wins over the task's flag
                reward, terminated, truncated = 1.0, True, False
            elif label in ("failure", "reset"):
                terminated, truncated = False, True
            ret += reward
            steps += 1
            if train:
                self.train_steps += 1
                self._batch.append(
                    (
                        o.obs,
                        nxt.action,
                        reward,
                        nxt.obs,
                        terminated,
                        truncated,
                        human is not None,
                        version,
                        episode,
                        nxt.step,
                    )
                )
                if len(self._batch) >= cfg.batch_size:
                    self.flush()
            o = nxt
            if terminated or truncated or (train and self.train_steps >= cfg.steps):
                break
        if train:
            self.flush()
        success = {"success": True, "failure": False}.get(label, bool(o.success))
        hz = self.spec.control_freq
        self.counters["intervention_steps"] += interventions
        return {
            "episode": episode,
            "seed": seed,
            "ret": ret,
            "length": steps,
            "success": success,
            "label": label,
            "cycle_time_s": steps / hz if success else None,
            "wall_s": time.time() - t0,
            "interventions": interventions,
            "intervention_rate": interventions / max(steps, 1),
            "takeovers": self.counters["teleop.takeovers"] - takeovers0,
            "policy_version": self.version,
        }

    def _teleop_refresh(self, episode: int, o: Observation, sent: np.ndarray):
        """While a realtime robot runs its control slot, pick up new human commands."""
        last = [np.asarray(sent)]
        obs = np.asarray(o.obs, dtype=np.float32)

        def refresh():
            self.teleop.poll(episode, o.step)  # events wait for the next step's poll
            human = self.teleop.human_action()
            if human is None:
                return None
            a = self.safety(obs, human)
            if np.array_equal(a, last[0]):
                return None
            last[0] = a
            return a, "human"

        return refresh

    def evaluate(self, episodes: int) -> dict:
        self.presence.beat("evaluating")
        rows = [
            self.episode(
                EVAL_EPISODE_BASE + self._next_seq("eval_ep"), EVAL_SEED_BASE + k, train=False
            )
            for k in range(episodes)
        ]
        ok = [r for r in rows if r["success"]]
        res = {
            "success_rate": len(ok) / episodes,
            "mean_return": float(np.mean([r["ret"] for r in rows])),
            "mean_length": float(np.mean([r["length"] for r in rows])),
            "cycle_time_s": float(np.mean([r["cycle_time_s"] for r in ok])) if ok else None,
            "episodes": episodes,
            "policy_version": self.version,
        }
        self.publish_metrics("eval", self.train_steps, **res)
        self.presence.beat("running")
        return res

    def wait_policy(self, stop: threading.Event, min_seen: int = 0, timeout: float = 600.0):
        """Wait for weights; with ``min_seen``, for weights trained on at least ``min_seen``
        transitions with every update they are due (the learner caught up)."""
        deadline = time.monotonic() + timeout
        asked = 0.0
        while not stop.is_set() and time.monotonic() < deadline:
            self.presence.beat()
            if time.monotonic() - asked > 1.0:
                self.slot.query(timeout=1.0)
                asked = time.monotonic()
            msg = self.slot.take(-1)  # the newest that arrived, whatever its version
            if (
                msg is not None
                and msg.transitions_seen >= min_seen
                and (msg.caught_up or not min_seen)
            ):
                self.maybe_swap()
                return True
            time.sleep(0.02)
        return False

    def run(self, stop: threading.Event) -> dict:
        cfg = self.cfg
        if cfg.wait_for_policy:
            self.presence.beat("waiting_policy")
            if not self.wait_policy(stop, timeout=cfg.policy_timeout_s):
                raise TimeoutError("no policy weights arrived from the learner")
            self.maybe_swap()
            # a restarted actor (or a resumed job) continues where the learner's data ends
            first = self.slot.take(-1)
            self.sent = self.train_steps = first.actor_next.get(str(self.index), 0)
            if self.sent:
                self.counters["resumed_at"] = self.sent
        self.presence.beat("running")
        if cfg.eval_at_start and cfg.eval_episodes:
            self.evaluate(cfg.eval_episodes)
        next_eval = cfg.eval_every or None
        ep_base = train_seed_base(cfg.seed, self.index)  # the trainer's seeds
        episode = self.train_steps  # after a restart: fresh episode numbers and seeds
        t0, usage0 = time.time(), process_usage()
        while self.train_steps < cfg.steps and not stop.is_set():
            row = self.episode(episode, ep_base + episode, train=True)
            episode += 1
            self.publish_metrics(
                "episode",
                self.train_steps,
                **row,
                steps_per_s=self.train_steps / max(time.time() - t0, 1e-9),
                **{k: v for k, v in self.counters.items() if k.startswith("safety.")},
            )
            due = next_eval and self.train_steps >= next_eval and self.train_steps < cfg.steps
            if due and cfg.eval_episodes:
                self.evaluate(cfg.eval_episodes)
                while next_eval <= self.train_steps:
                    next_eval += cfg.eval_every
        self.flush()
        train_wall = time.time() - t0
        usage = {k: v - usage0[k] for k, v in process_usage().items()}
        if stop.is_set():
            return {"stopped": True, "train_steps": self.train_steps}
        self.presence.beat("syncing")
        synced = self.wait_policy(stop, min_seen=self.sent, timeout=cfg.final_sync_timeout_s)
        if not synced:
            self.counters["final_sync_timeout"] += 1
        final = self.evaluate(cfg.final_eval_episodes) if cfg.final_eval_episodes else None
        self.presence.beat("done")
        return {
            "train_steps": self.train_steps,
            "episodes": episode,
            "train_wall_s": train_wall,
            "steps_per_s": self.train_steps / max(train_wall, 1e-9),
            "train_usage": usage,  # this process's CPU ms and context switches while training
            "final_eval": final,
            "synced": synced,
            "policy_swaps": len(self.swap_latencies),
            "swap_latency_ms": _percentiles(self.swap_latencies),
            "swap_delivery_ms": _percentiles(self.swap_delivery),
            "swaps_ms": [  # each swap: (publish -> in use, publish -> arrived)
                (round(a * 1e3, 3), round(b * 1e3, 3))
                for a, b in zip(self.swap_latencies, self.swap_delivery, strict=True)
            ],
            "counters": dict(self.counters),
        }

    def close(self, state: str = "stopped") -> None:
        self.presence.close(state)
        self.teleop.close()
        self.robot.close()
        self.slot.close()
        self.tr_pub.undeclare()
        self.metrics_pub.undeclare()


def main(
    job: str,
    connect: str,
    cfg: ActorConfig,
    index: int = 0,
    realtime: bool = False,
    peer: bool = False,
    cpu_latency_us: int | None = 0,
) -> dict:
    from robot_io.latency import CpuLatencyRequest
    from robot_io.link import open_session
    from robot_io.robot import install_stop_handlers

    torch.set_num_threads(1)
    stop = install_stop_handlers()
    latency = CpuLatencyRequest(cpu_latency_us)
    print(f"actor/{index}: {latency.describe()}", file=sys.stderr, flush=True)
    session = open_session(connect, peer=peer)
    actor = Actor(session, Keys(job), cfg, index=index, realtime=realtime)
    actor.counters["cpu_latency_request"] = int(latency.active)
    state = "stopped"
    try:
        out = actor.run(stop)
        state = "done" if not out.get("stopped") else "stopped"
        return out
    finally:
        actor.close(state)
        session.close()
        latency.close()
