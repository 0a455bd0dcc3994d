"""The actor process (``hilserve actor``): drives a robot over the link with the newest policy.

Per step: swap in newer weights if any arrived (the newest version wins), act (CPU, batch 1,
no autograd; stochastic while training, deterministic in evaluation), pass the action through
the :class:`SafetyLayer`, command the robot, and build the transition from the observation
the robot returns (with the action the robot says it executed). Weights that arrive while the
actor waits for a step's observation or a reset's reply wake the wait and are swapped in
there, while the arm moves; the transition keeps the version that chose its action.
Transitions go to the learner in batches whose ``first`` field numbers them, so the learner
can count losses.

The actor owns the episode schedule: training episodes until the job's ``steps`` env steps,
a deterministic evaluation of ``eval.episodes`` every ``eval.every`` steps (at the next
episode boundary; :class:`learners.evaluation.EvalSchedule`) on the same fixed seeds as the
single-process trainer, and a final one of ``eval.final_episodes`` once the learner has
consumed every transition sent.

It sits above both the link (:mod:`robot_io`) and the policy network (:mod:`learners`),
which is why it lives here and not beside the robot.
"""

from __future__ import annotations

import sys
import threading
import time
from collections import Counter

import numpy as np
import torch
import zenoh
from torch import nn

from learners.config import JobConfig
from learners.evaluation import Episode, EvalSchedule, eval_parts, eval_share, summarize
from learners.inference import fast_policy, load_policy
from learners.metrics import percentiles_ms
from learners.networks import build_actor
from robot_io.client import PolicySlot, RobotClient
from robot_io.link import Keys
from robot_io.liveness import Presence, process_usage
from robot_io.messages import Metrics, Observation, PolicyWeights, TransitionBatch, encode
from robot_io.safety import SafetyLayer
from robot_io.tasks import (
    EVAL_EPISODE_BASE,
    EVAL_SEED_BASE,
    TaskSpec,
    get_task,
    task_reward,
    train_seed_base,
)
from robot_io.teleop import TeleopArbiter


class Actor:
    """One robot's actor.

    Args:
        session: an open zenoh session.
        keys: the job's key expressions.
        job: the job (task, budget, seed, evaluation schedule, reward, ``actor`` settings).
        index: this actor's index (its transitions are numbered per actor).
        robot: the robot it drives (default: its own index).
        realtime: the robot free-runs (realtime pacing) instead of stepping on commands.
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        job: JobConfig,
        index: int = 0,
        robot: int | None = None,
        realtime: bool = False,
    ):
        self.job, self.cfg = job, job.actor
        self.index, self.realtime = index, realtime
        self.spec: TaskSpec = get_task(job.task)
        self.counters: Counter = Counter()
        self.robot = RobotClient(
            session, keys, index if robot is None else robot, self.counters, realtime,
            obs_dim=self.spec.obs_dim, first_timeout=self.cfg.robot_wait_s,
        )  # fmt: skip
        self.safety = SafetyLayer(self.spec, self.cfg.safety, self.counters)
        self.teleop = TeleopArbiter(
            session, keys, self.robot.index, self.spec.action_dim, self.counters,
            hold_timeout_s=self.cfg.teleop_hold_timeout_s,
        )  # fmt: skip
        # weights that arrive while a step is under way wake its wait and are swapped in
        # there, while the arm moves, instead of after the step
        self.slot = PolicySlot(
            session, keys, self.counters, on_arrival=self.robot.wake, accept=self._fits
        )
        # the only actor this job's weights may build: the learner's shape for this task
        self._expected = self.expected_policy()
        self._shapes = {k: tuple(v.shape) for k, v in self._expected.state_dict().items()}
        self.tr_pub = session.declare_publisher(
            keys.transitions_of(index), congestion_control=zenoh.CongestionControl.BLOCK
        )
        self.metrics_pub = session.declare_publisher(
            keys.metrics("actor", index), congestion_control=zenoh.CongestionControl.BLOCK
        )
        self.presence = Presence(session, keys, "actor", index, counters=self.counters)
        self.policy = None  # what acts: the module, or its numpy form (learners.inference)
        self._module: nn.Module | None = None
        self.version = 0
        # publish -> in use, and publish -> arrived here (decoded); the rest is the wait for
        # the actor's thread: the end of an action's computation, a reset or an evaluation
        self.swap_latencies: list[float] = []
        self.swap_delivery: list[float] = []
        self.rng = np.random.default_rng(job.seed + 7919 * index)
        # the policy's exploration noise (at SAC's explore_std if set), one stream across swaps
        self.noise_rng = np.random.default_rng([job.seed, index, 1])
        self.explore_std = getattr(job.learner, "explore_std", None)
        self.random_steps = getattr(job.learner, "random_steps", 0)
        self.train_steps = 0
        self.sent = 0  # transitions numbered 0 .. sent-1 have been published
        self._batch: TransitionBatch | None = None
        self._seq = Counter()
        self._stop: threading.Event | None = None  # run()'s: an episode ends early on it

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

    def expected_policy(self) -> nn.Module:
        """An untrained policy of the shape the job's learner publishes for this task."""
        lc, d = self.job.learner, self.spec
        return build_actor({"kind": "tanh_gaussian", "obs_dim": d.obs_dim,
                            "action_dim": d.action_dim, "hidden": list(lc.hidden),
                            "layer_norm": getattr(lc, "actor_layer_norm", False)})  # fmt: skip

    def _fits(self, msg: PolicyWeights) -> bool:
        """Weights are built only when they are the job's actor: its configuration, every
        tensor of its shape, all finite (checked where they arrive, before they are kept)."""
        from safetensors.torch import load

        if msg.config != self._expected.config():
            return False
        try:
            tensors = load(msg.data)
        except Exception:  # not safetensors: whatever the library raises
            return False
        return {k: tuple(v.shape) for k, v in tensors.items()} == self._shapes and all(
            bool(torch.isfinite(v).all()) for v in tensors.values()
        )

    def maybe_swap(self) -> None:
        got = self.slot.take_timed(self.version)
        if got is None:
            return
        msg, arrived = got
        module = load_policy(msg, into=self._module)
        if module is not self._module:
            self._module = module
            self.policy = fast_policy(module, self.noise_rng, self.explore_std)
        self.version = msg.version
        self.counters["policy_swaps"] += 1
        self.swap_latencies.append(time.time() - msg.stamp)
        self.swap_delivery.append(arrived - msg.stamp)

    def _record(self, obs, action, reward, next_obs, terminated, truncated, human, version,
                episode, step) -> None:  # fmt: skip
        """Append one transition to the batch being filled (the wire message itself)."""
        b = self._batch
        if b is None:
            b = self._batch = TransitionBatch(
                actor=self.index, first=self.sent, obs=[], action=[], reward=[], next_obs=[],
                terminated=[], truncated=[], is_intervention=[], policy_version=[], episode=[],
                step=[],
            )  # fmt: skip
        b.obs.append(obs)
        b.action.append(action)
        b.reward.append(reward)
        b.next_obs.append(next_obs)
        b.terminated.append(terminated)
        b.truncated.append(truncated)
        b.is_intervention.append(human)
        b.policy_version.append(version)
        b.episode.append(episode)
        b.step.append(step)
        if b.n >= self.cfg.batch_size:
            self.flush()

    def flush(self) -> None:
        b = self._batch
        if b is None or not b.n:
            return
        b.seq, b.stamp = self._next_seq("transitions"), time.time()
        self.tr_pub.put(encode(b))
        self.sent += b.n
        self.counters["transitions_sent"] = self.sent
        self._batch = None

    def _act(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        if self.policy is None or (not deterministic and self.train_steps < self.random_steps):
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
        swap = self.maybe_swap if train else None

        def idle() -> None:  # while the reset waits: heartbeats go on, weights swap in
            self.presence.beat()
            if swap is not None:
                swap()

        o = self.robot.reset(episode, seed, cfg.step_timeout_s, idle=idle)
        ret, steps = 0.0, 0
        interventions, takeovers0 = 0, self.counters["teleop.takeovers"]
        label: str | None = None
        while True:
            self.presence.beat()
            if self._stop is not None and self._stop.is_set():
                break  # shutting down: the episode ends here, its transitions are sent
            events = self.teleop.poll(episode, o.step)
            if train and not self.realtime:  # a human in the loop: wait for its answer
                events += self.teleop.wait_answer(episode, o.step)
            human = self.teleop.human_action() if train else None
            if train:
                self.before_step()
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
                reward = task_reward(self.job.reward, True, nxt.dense_reward)
                terminated, truncated = True, False
            elif label in ("failure", "reset"):
                terminated, truncated = False, True
            ret += reward
            steps += 1
            if train:
                self.train_steps += 1
                self._record(o.obs, nxt.action, reward, nxt.obs, terminated, truncated,
                             human is not None, version, episode, nxt.step)  # fmt: skip
            o = nxt
            if terminated or truncated or (train and self.budget_spent()):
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

    def before_step(self) -> None:
        """Before a training step's action: newer weights swap in."""
        self.maybe_swap()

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

    def job_steps(self) -> int:
        """The job's env steps as this actor knows them: its own with one robot; with
        several, the learner's count of every robot's transitions (in its newest weights)
        where that is more."""
        if self.job.num_actors == 1:
            return self.train_steps
        newest = self.slot.take(-1)
        return max(self.train_steps, newest.transitions_seen if newest is not None else 0)

    def budget_spent(self) -> bool:
        """The job's env-step budget is spent (every robot's steps count), or this actor's
        own numbering reached it."""
        return self.train_steps >= self.job.steps or self.job_steps() >= self.job.steps

    def evaluate(self, episodes: int, round: int = 0, final: bool = False) -> dict | None:
        """Run this robot's share of an evaluation (:func:`eval_share`: all of it with one
        robot) and report it as an ``eval`` row naming its ``round`` and ``parts``; the
        runner and the learner join the robots' parts (:class:`EvalMerge`). None: this
        robot has no share (fewer episodes than robots)."""
        n = self.job.num_actors
        share = eval_share(episodes, self.index, n)
        if not share:
            return None
        self.presence.beat("evaluating")
        rows = [
            self.episode(
                EVAL_EPISODE_BASE + self._next_seq("eval_ep"), EVAL_SEED_BASE + k, train=False
            )
            for k in share
        ]
        eps = [Episode(r["ret"], r["length"], r["success"]) for r in rows]
        res = {**summarize(eps, self.spec.control_freq).to_dict(), "policy_version": self.version,
               "round": round, "final": final, "parts": eval_parts(episodes, n)}  # fmt: skip
        self.publish_metrics("eval", self.job_steps(), **res)
        self.presence.beat("running")
        return res

    def wait_learner(self, stop: threading.Event) -> None:
        """Between episodes: wait while the learner owes more than ``max_update_lag`` updates
        (its newest weights say); counted in ``learner_waits`` and ``learner_wait_ms``."""
        limit, newest = self.cfg.max_update_lag, self.slot.take(-1)
        if limit is not None and newest is not None and newest.backlog > limit:
            self.wait_until(lambda: self.slot.take(-1).backlog <= limit, stop, "learner_wait", 0.02)

    def wait_until(self, done, stop, counter: str, poll_s: float, timeout_s=None, why="") -> None:
        """Wait until ``done()`` or ``stop``, heartbeats (``waiting_learner``) and weight swaps
        going on; counted in ``<counter>s``, ``<counter>_ms``; TimeoutError past ``timeout_s``."""
        t0 = time.monotonic()
        self.presence.beat("waiting_learner")
        while not done() and not stop.is_set():
            if timeout_s is not None and time.monotonic() - t0 > timeout_s:
                raise TimeoutError(why)
            self.presence.beat()
            self.maybe_swap()
            time.sleep(poll_s)
        self.counters[f"{counter}s"] += 1
        self.counters[f"{counter}_ms"] += int((time.monotonic() - t0) * 1e3)
        self.presence.beat("running")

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
                and msg.actor_next.get(str(self.index), 0) >= min_seen
                and (msg.caught_up or not min_seen)
            ):
                self.maybe_swap()
                return True
            time.sleep(0.02)
        return False

    def run(self, stop: threading.Event) -> dict:
        cfg, job = self.cfg, self.job
        self._stop = stop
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
        schedule = EvalSchedule(job.eval.every, job.eval.episodes, job.steps)
        # a robot that joins a job under way takes no part in the evaluation at step 0
        if schedule.at_start and self.train_steps == 0 and self.job_steps() < (job.eval.every or 1):
            self.evaluate(job.eval.episodes)
        schedule.due(self.job_steps())  # a resumed actor does not repeat passed evaluations
        ep_base = train_seed_base(job.seed, self.index)  # the trainer's seeds
        episode = self.train_steps  # after a restart: fresh episode numbers and seeds
        t0, usage0, steps0 = time.time(), process_usage(), self.train_steps
        while not self.budget_spent() and not stop.is_set():
            row = self.episode(episode, ep_base + episode, train=True)
            episode += 1
            # the first swap is of the weights it asked for at its start (not pushed)
            recent = percentiles_ms(self.swap_latencies[1:][-200:]) or {}
            self.publish_metrics(
                "episode",
                self.train_steps,
                **row,
                steps_per_s=(self.train_steps - steps0) / max(time.time() - t0, 1e-9),
                swap_p50_ms=recent.get("p50"),
                swap_p99_ms=recent.get("p99"),
                **{k: v for k, v in self.counters.items() if k.startswith("safety.")},
            )
            if schedule.due(self.job_steps()):
                self.evaluate(job.eval.episodes, round=schedule.round)
            self.wait_learner(stop)
        self.flush()
        train_wall = time.time() - t0
        usage = {k: v - usage0[k] for k, v in process_usage().items()}
        if stop.is_set():
            return {"stopped": True, "train_steps": self.train_steps}
        self.presence.beat("syncing")
        synced = self.wait_policy(stop, min_seen=self.sent, timeout=cfg.final_sync_timeout_s)
        if not synced:
            self.counters["final_sync_timeout"] += 1
        final = (
            self.evaluate(job.eval.final_episodes, final=True) if job.eval.final_episodes else None
        )
        self.presence.beat("done")
        return {
            "train_steps": self.train_steps,
            "episodes": episode,
            "train_wall_s": train_wall,
            "steps_per_s": (self.train_steps - steps0) / max(train_wall, 1e-9),
            "train_usage": usage,  # this process's CPU ms and context switches while training
            "final_eval": final,
            "synced": synced,
            "policy_swaps": len(self.swap_latencies),
            "swap_latency_ms": percentiles_ms(self.swap_latencies),
            "swap_delivery_ms": percentiles_ms(self.swap_delivery),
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


def main(job_id: str, connect: str, job: JobConfig, index: int = 0, peer: bool = False,
         creds=None, actor_cls: type[Actor] = Actor) -> dict:  # fmt: skip
    from robot_io.latency import CpuLatencyRequest
    from robot_io.link import open_session
    from robot_io.robot import install_stop_handlers

    torch.set_num_threads(1)
    stop = install_stop_handlers()
    latency = CpuLatencyRequest(job.cpu_latency_us)
    print(f"actor/{index}: {latency.describe()}", file=sys.stderr, flush=True)
    session = open_session(connect, peer=peer, creds=creds)
    actor = actor_cls(session, Keys(job_id), job, index=index, realtime=job.pacing == "realtime")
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
