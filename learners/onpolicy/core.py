"""The on-policy learner core of a job on a robot task (``"learner": {"algo": "ppo"}`` or
``"a2c"``),
however it runs: the single-process trainer (:mod:`learners.trainer`) feeds it its envs'
steps, the zenoh learner (:mod:`learners.onpolicy.link_learner`) the actors' transitions.

:class:`Rollout` keeps the steps of the policy version being collected, one column per env
(an actor over the link), each in its own order. When it holds ``n_steps x n_envs`` steps,
:meth:`OnPolicyCore.update` turns it into one :class:`RolloutBatch` and runs the family's
update loop (:meth:`learners.onpolicy.algos.OnPolicy.update`) on it. The log-probabilities
and values of the rollout are computed here, by the weights that acted: on-policy, nothing
changed them since. The steps arrive as transitions (``next_obs`` with each), so each step
bootstraps from ``V(next_obs)`` (0 when it terminated), and an episode's steps that do not
follow each other in the rollout (a column's last step, a dropped step) end their segment
there, as a truncation: GAE never crosses them.
"""

from __future__ import annotations

from collections import Counter
from functools import cached_property
from pathlib import Path

import numpy as np
import torch

from learners.checkpoint import latest_checkpoint
from learners.config import JobConfig
from learners.core import PRETRAIN_LOG_EVERY, JobCore, load_demos
from learners.networks import OBS_SCALE_FLOOR, set_obs_norm
from learners.onpolicy.algos import OnPolicy
from learners.onpolicy.returns import discounted_returns
from learners.onpolicy.rollout import RolloutBatch
from learners.onpolicy.train import LEARNERS, Episodes

FIELDS = ("obs", "u", "reward", "terminated", "truncated", "next_obs", "index")
"""A rollout step: observation, the policy's pre-squash draw ``u``, reward, terminated,
truncated, next observation, and its number in its column (consecutive within a run)."""


class Rollout:
    """The steps of one policy version, by column."""

    def __init__(self):
        self.cols: dict[int, list[dict[str, np.ndarray]]] = {}
        self.n = 0

    def __len__(self) -> int:
        return self.n

    def add(self, col: int, **rows: np.ndarray) -> None:
        """Rows of one column, in its order (arrays of one length, named as :data:`FIELDS`)."""
        self.cols.setdefault(col, []).append({k: np.asarray(rows[k]) for k in FIELDS})
        self.n += len(rows["reward"])

    def clear(self) -> None:
        self.cols, self.n = {}, 0

    def columns(self) -> dict[str, np.ndarray]:
        """Every column's rows one after the other, with ``ends``: the episode ended, or the
        next row is not the step after it (another column's, or a gap)."""
        parts = [
            {k: np.concatenate([p[k] for p in pieces]) for k in FIELDS}
            for _, pieces in sorted(self.cols.items())
        ]
        out = {k: np.concatenate([p[k] for p in parts]) for k in FIELDS}
        follows = np.concatenate([np.append(np.diff(p["index"]) == 1, False) for p in parts])
        out["ends"] = out["terminated"] | out["truncated"] | ~follows
        return out

    @torch.no_grad()
    def batch(self, algo: OnPolicy) -> RolloutBatch:
        """The rollout as one time-major column ``(T, 1, ...)``, with the log-probabilities
        and values of ``algo``'s policy and critic (the ones that acted)."""
        c = self.columns()
        f32 = {k: torch.from_numpy(np.asarray(c[k], np.float32)) for k in ("obs", "u", "next_obs")}
        logp, _ = algo.policy.log_prob_entropy(f32["obs"], f32["u"])
        values = algo.value(f32["obs"])
        next_values = algo.value(f32["next_obs"]) * torch.from_numpy(~c["terminated"])

        def col(x) -> torch.Tensor:
            x = x if isinstance(x, torch.Tensor) else torch.from_numpy(np.ascontiguousarray(x))
            return x.unsqueeze(1)

        return RolloutBatch(
            obs=col(f32["obs"]), actions=col(f32["u"]), log_probs=col(logp), values=col(values),
            rewards=col(np.asarray(c["reward"], np.float32)), ends=col(c["ends"]),
            next_values=col(next_values),
        )  # fmt: skip


class RunningStats:
    """Mean and variance of every observation folded in so far (Chan et al.'s parallel
    update, as SB3's ``RunningMeanStd`` and gymnasium's ``NormalizeObservation``)."""

    def __init__(self, dim: int):
        self.mean, self.var, self.count = np.zeros(dim), np.ones(dim), 1e-4

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float64)
        n, mean, var = len(x), x.mean(0), x.var(0)
        delta, total = mean - self.mean, self.count + n
        self.mean = self.mean + delta * n / total
        self.var = (self.var * self.count + var * n + delta**2 * self.count * n / total) / total
        self.count = total

    def loc_scale(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, max(std, floor)) as :func:`learners.networks.obs_stats` gives them."""
        scale = np.maximum(np.sqrt(self.var), OBS_SCALE_FLOOR)
        return torch.tensor(self.mean, dtype=torch.float32), torch.tensor(
            scale, dtype=torch.float32
        )

    def state_dict(self) -> dict:
        return {"mean": self.mean.tolist(), "var": self.var.tolist(), "count": self.count}

    def load_state_dict(self, d: dict) -> None:
        self.mean, self.var, self.count = np.array(d["mean"]), np.array(d["var"]), d["count"]


class OnPolicyCore(JobCore):
    """An on-policy learning state for one job on a robot task (its ``learner`` a
    :class:`~learners.onpolicy.configs.RobotOnPolicy`: PPO or A2C); arguments as
    :class:`~learners.core.LearnerCore`'s. A resumed core has no rollout: the one being
    collected when its checkpoint was written is not in it."""

    def __init__(self, cfg: JobConfig, out_dir, resume=True, counters: Counter | None = None):
        super().__init__(cfg, out_dir, counters)
        s, lc = self.spec, self.lc
        self.algo: OnPolicy = LEARNERS[lc.algo](lc, s.obs_dim, s.action_dim, False,
                                                s.action_low, s.action_high)  # fmt: skip
        self.rollout = Rollout()
        self.rollout_size = lc.n_steps * lc.n_envs
        self.episodes = Episodes(cfg.num_actors)
        self.transitions = 0
        """Env steps seen (the job's budget counts them): trained on, or dropped."""
        self.updates = 0
        self.stats = RunningStats(s.obs_dim) if lc.obs_norm == "running" else None
        self.demos = load_demos(cfg.datasets, s, cfg.reward) if cfg.datasets else None
        if self.stats is not None and self.demos is not None:
            self.stats.update(self.demos.obs)
            self._set_obs_norm()
        self.pretrained = not lc.bc_init_steps  # behaviour cloning first, if asked
        if lc.demo_bc_coef > 0 and self.demos is not None and len(self.demos):
            self._demo_gen = torch.Generator().manual_seed(cfg.seed + 1)
            obs, target = self.demo_targets
            self._demo_tensors = obs, torch.atanh(target.clamp(-DEMO_CLIP, DEMO_CLIP))
            self.algo.aux_loss = self.demo_bc
        for k in ("transitions", "trained", "stale", "updates", "short_updates"):
            self.counters[k] += 0  # in every heartbeat from the start
        if resume and (ckpt := latest_checkpoint(self.out / "checkpoints")) is not None:
            self.resume(ckpt)

    def _set_obs_norm(self) -> None:
        set_obs_norm([m for m in (self.algo.policy, self.algo.critic) if m is not None],
                     *self.stats.loc_scale())  # fmt: skip

    @property
    def actor(self) -> torch.nn.Module:
        return self.algo.policy

    @property
    def step(self) -> int:
        return self.transitions

    def seen(self, col: int, reward: np.ndarray, ends: np.ndarray) -> None:
        """Env steps of column ``col`` that happened, whether or not they are trained on:
        the budget and the episodes' returns count them."""
        for r, e in zip(reward, ends, strict=True):
            self.episodes.step(np.array([r]), np.array([e]), self.transitions, None, envs=[col])
            self.transitions += 1
        self.counters["transitions"] = self.transitions

    def add(self, col: int, **rows) -> None:
        """Steps of the current version (:data:`FIELDS`) for the next update."""
        self.rollout.add(col, **rows)

    @property
    def full(self) -> bool:
        return len(self.rollout) >= self.rollout_size

    def due(self) -> int:
        """Updates due now: 1 once the rollout is full."""
        return int(self.full)

    def update(self, metrics: bool = True) -> dict | None:
        """One update on the rollout (full, or the last part of the budget), which then
        starts empty; the update's statistics with the return percentiles of the last
        finished episodes. None: fewer than 2 steps to update on."""
        n = len(self.rollout)
        if n < 2:
            return None
        # where the run was when the rollout began (CleanRL's annealing: never 0 in an update)
        self.algo.set_progress((self.transitions - n) / self.cfg.steps)
        batch = self.rollout.batch(self.algo)
        stats = self.algo.update(batch)
        if self.stats is not None:  # for the next version: this one acted with the old ones
            self.stats.update(batch.obs.reshape(n, -1).numpy())
            self._set_obs_norm()
        self.rollout.clear()
        self.updates += 1
        self.counters["updates"] = self.updates
        self.counters["trained"] += n
        return {**stats, "rollout": n, **self.episodes.percentiles()}

    # -- behaviour cloning on the demos -----------------------------------------------------
    @cached_property
    def demo_targets(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The demos' observations and their actions mapped onto the policy's [-1, 1] (once:
        the demo term and the cloning both use them)."""
        policy, d = self.algo.policy, self.demos
        low, high = policy.low, policy.high
        target = 2 * (torch.as_tensor(d.action, dtype=torch.float32) - low) / (high - low) - 1
        return torch.as_tensor(d.obs, dtype=torch.float32), target.clamp(-1, 1)

    def bc_loss(self, obs: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Squared error of the policy's mean action (squashed) to ``target``, summed over
        action dims, averaged over rows (:mod:`learners.bc`'s)."""
        return (torch.tanh(self.algo.policy.greedy(obs)) - target).pow(2).sum(-1).mean()

    @property
    def demo_bc_weight(self) -> float:
        """``demo_bc_coef`` x ``demo_bc_decay`` ** updates done."""
        return self.lc.demo_bc_coef * self.lc.demo_bc_decay**self.updates

    def demo_bc(self, n: int) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The weighted BC term on ``n`` demo steps drawn at random, for a minibatch's loss
        (:attr:`~learners.onpolicy.configs.RobotOnPolicy.demo_bc_coef`): the demo actions'
        negative log-likelihood under the policy (their pre-squash ``atanh(a)``, ``a``
        clipped to +-:data:`DEMO_CLIP`), whose gradient has the scale of the policy
        gradient's own (both grow as 1/std^2 when the std shrinks)."""
        obs, u = self._demo_tensors
        idx = torch.randint(len(obs), (n,), generator=self._demo_gen)
        logp, _ = self.algo.policy.log_prob_entropy(obs[idx], u[idx])
        nll = -logp.mean()
        w = self.demo_bc_weight
        return w * nll, {"demo_nll": nll.detach(), "demo_bc_weight": torch.tensor(w)}

    # -- behaviour cloning before the first rollout ------------------------------------------
    def pretrain(self, beat=None, log=None) -> None:
        """``bc_init_steps`` steps of behaviour cloning on the demos: the policy's mean action
        onto theirs (squared error in [-1, 1]) and the critic onto their discounted returns,
        one Adam of its own (the update loop's optimizer starts fresh at the first rollout);
        then, with ``bc_init_std`` ``fit``, the log std onto the demos' spread about the cloned
        mean (:func:`fitted_std`, logged as ``bc_std``). ``beat()`` every step,
        ``log(step, stats)`` every :data:`PRETRAIN_LOG_EVERY` and at the last."""
        lc, d = self.lc, self.demos
        if self.pretrained or d is None or not len(d):
            self.pretrained = True
            return
        policy, critic = self.algo.policy, self.algo.critic
        obs, target = self.demo_targets
        returns = torch.as_tensor(demo_returns(d.reward, d.done, d.episode_index, lc.gamma),
                                  dtype=torch.float32)  # fmt: skip
        params = list(policy.net.parameters()) + list(critic.parameters())
        opt = torch.optim.Adam(params, lr=lc.bc_init_lr)
        gen = torch.Generator().manual_seed(self.cfg.seed)
        for i in range(lc.bc_init_steps):
            if beat is not None:
                beat()
            idx = torch.randint(len(obs), (min(lc.bc_init_batch, len(obs)),), generator=gen)
            bc = self.bc_loss(obs[idx], target[idx])
            v = (critic(obs[idx]) - returns[idx]).pow(2).mean()
            opt.zero_grad(set_to_none=True)
            (bc + lc.vf_coef * v).backward()
            opt.step()
            last = i + 1 == lc.bc_init_steps
            fit = last and lc.bc_init_std == "fit" and not policy.discrete
            if fit:
                with torch.no_grad():
                    std = fitted_std(policy.greedy(obs), target)
                    policy.log_std.copy_(std.log())
            if log is not None and ((i + 1) % PRETRAIN_LOG_EVERY == 0 or last):
                stats = {"bc_loss": float(bc.detach()), "value_loss": float(v.detach())}
                if fit:
                    stats["bc_std"] = [round(float(x), 4) for x in std]
                log(i + 1, stats)
        self.counters["bc_init_steps"] = lc.bc_init_steps
        self.pretrained = True

    # -- checkpoints ---------------------------------------------------------------------------
    def checkpoint(self, extra: dict | None = None) -> Path:
        """Also the observation statistics, and whether behaviour cloning is done."""
        obs_stats = None if self.stats is None else self.stats.state_dict()
        return super().checkpoint(extra, obs_stats=obs_stats, pretrained=self.pretrained)

    def resume(self, path: Path) -> dict:
        st = super().resume(path)
        self.pretrained = st.get("pretrained", True)
        if self.stats is not None and st.get("obs_stats") is not None:
            self.stats.load_state_dict(st["obs_stats"])  # the weights hold the same, set
        return st


DEMO_CLIP = 0.995
"""Demo actions in [-1, 1] are clipped to this before ``atanh`` (a saturated gripper command
would be infinite): at most +-3.0 before the squash."""


def fitted_std(mean_u: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per action dim, the maximum-likelihood std of a Gaussian on the pre-squash actions
    ``atanh(target)`` (``target`` in [-1, 1], clipped to +-:data:`DEMO_CLIP`) about the means
    ``mean_u``, kept within [0.05, 1] (1: the from-scratch std)."""
    u = torch.atanh(target.clamp(-DEMO_CLIP, DEMO_CLIP))
    return (u - mean_u).pow(2).mean(0).sqrt().clamp(0.05, 1.0)


def demo_returns(reward, done, episode, gamma: float) -> np.ndarray:
    """Each demo step's discounted return to its episode's end (``done``, or the last step
    of its episode in the dataset: a truncated demo bootstraps nothing): the reward-to-go of
    :func:`learners.onpolicy.returns.discounted_returns` with nothing to bootstrap from."""
    reward, episode = np.asarray(reward, np.float64), np.asarray(episode)
    ends = (np.asarray(done) > 0) | np.append(episode[1:] != episode[:-1], True)
    return discounted_returns(reward, np.zeros_like(reward), ends, gamma)
