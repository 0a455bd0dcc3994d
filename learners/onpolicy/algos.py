"""The on-policy family's one update loop, and the variants that differ only in their targets.

:class:`OnPolicy` holds the policy head, the critic and one optimizer, and runs the loop every
variant shares (:meth:`OnPolicy.update`): targets from the rollout, then ``epochs`` passes of
``minibatches`` minibatches, each a loss, a global gradient clip and an optimizer step, an
approximate-KL early stop, and named statistics. A variant overrides only what differs, as
in SB3: :meth:`~OnPolicy.targets` (its advantage and value target), its critic, and, for the
trace-based ones (:mod:`learners.onpolicy.traces`), :meth:`~OnPolicy.minibatch_step`. How
much data each update gets is the config's :meth:`schedule`.

The loss terms are small named functions: :func:`clipped_surrogate_loss` (PPO),
:func:`policy_gradient_loss` (the rest), :func:`value_loss`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor, nn

from learners.onpolicy import grads
from learners.onpolicy import returns as R
from learners.onpolicy.configs import (
    A2CConfig,
    OnPolicyConfig,
    PPOConfig,
    QACConfig,
    REINFORCEConfig,
)
from learners.onpolicy.heads import CategoricalHead, QHead, TanhGaussianHead, ValueHead
from learners.onpolicy.rollout import RolloutBatch

# -- loss terms -------------------------------------------------------------------------------


def clipped_surrogate_loss(ratio: Tensor, adv: Tensor, clip_range: float) -> Tensor:
    """PPO's clipped surrogate, negated: ``-mean(min(r A, clip(r, 1-eps, 1+eps) A))``.

    Inside the trust region its gradient is the policy gradient (weighted by the ratio);
    where the ratio has moved past 1+eps with A > 0 (or below 1-eps with A < 0) the clipped
    term is the minimum and constant: no gradient pushes the ratio further out."""
    clipped = ratio.clamp(1.0 - clip_range, 1.0 + clip_range)
    return -torch.min(ratio * adv, clipped * adv).mean()


def policy_gradient_loss(log_probs: Tensor, adv: Tensor) -> Tensor:
    """``-mean(log pi(a|s) A)``: the score-function (REINFORCE) estimator's loss."""
    return -(log_probs * adv).mean()


def value_loss(pred: Tensor, target: Tensor, old: Tensor, clip_range: float | None) -> Tensor:
    """Mean squared error of the critic (SB3's, no 1/2); with ``clip_range``, the larger of
    the errors of the prediction and of the prediction clipped within ``clip_range`` of the
    rollout's ``old`` one (the PPO2 value clip)."""
    if clip_range is None:
        return ((pred - target) ** 2).mean()
    clipped = old + (pred - old).clamp(-clip_range, clip_range)
    return torch.max((pred - target) ** 2, (clipped - target) ** 2).mean()


def normalize(adv: Tensor) -> Tensor:
    """Mean 0, std 1 (left as it is for fewer than two elements)."""
    if adv.numel() < 2:
        return adv
    std, mean = torch.std_mean(adv)
    return (adv - mean) / (std + 1e-8)


class Minibatch(NamedTuple):
    """Flat rows of one minibatch, with the targets of their rollout."""

    obs: Tensor
    actions: Tensor
    old_log_probs: Tensor
    old_values: Tensor
    advantages: Tensor
    returns: Tensor | None
    """Value targets; None where the variant's critic learns no regression (or has none)."""


def make_optimizer(name: str, groups: list[dict]) -> torch.optim.Optimizer:
    """One optimizer over parameter groups (each with its own ``lr``)."""
    if name == "adam":  # eps: SB3, CleanRL; fused: the same maths in one kernel per group
        return torch.optim.Adam(groups, eps=1e-5, fused=True)
    if name == "rmsprop":
        return torch.optim.RMSprop(groups, alpha=0.99, eps=1e-5, foreach=True)  # SB3's A2C
    return torch.optim.SGD(groups, foreach=True)


def make_policy(cfg: OnPolicyConfig, obs_dim, action_dim, discrete, low=-1.0, high=1.0):
    kw = {"hidden": cfg.hidden, "activation": cfg.activation, "ortho_init": cfg.ortho_init}
    if discrete:
        return CategoricalHead(obs_dim, action_dim, **kw)
    return TanhGaussianHead(obs_dim, action_dim, low=low, high=high, **kw)


# -- the loop ---------------------------------------------------------------------------------


class OnPolicy:
    """An on-policy learner: policy head, critic, optimizer, and the update loop.

    Args:
        cfg: the variant's config.
        obs_dim: observation size.
        action_dim: number of actions (discrete) or action size.
        discrete: categorical policy (else tanh-Gaussian).
        low, high: continuous action bounds.
    """

    def __init__(self, cfg: OnPolicyConfig, obs_dim: int, action_dim: int, discrete: bool,
                 low=-1.0, high=1.0):  # fmt: skip
        self.cfg = cfg
        self.obs_dim, self.action_dim, self.discrete = obs_dim, action_dim, discrete
        self.policy = make_policy(cfg, obs_dim, action_dim, discrete, low, high)
        self.critic = self.make_critic()
        self.actor_params = list(self.policy.parameters())
        self.critic_params = [] if self.critic is None else list(self.critic.parameters())
        groups = [{"params": self.actor_params, "lr": cfg.actor_lr}]
        if self.critic_params:
            groups.append({"params": self.critic_params, "lr": cfg.critic_lr})
        groups += self.extra_param_groups()
        for g in groups:
            g["initial_lr"] = g["lr"]
        self.opt = make_optimizer(cfg.optimizer, groups)
        self.params = [p for g in groups for p in g["params"]]
        self.explicit_grads = grads.supported(self)
        self.progress = 0.0
        self.num_updates = 0
        self.aux_loss: Callable[[int], tuple[Tensor, dict[str, Tensor]]] | None = None
        """A term its owner adds to every minibatch's loss (autograd path only): called with
        the minibatch's size, it returns (weighted loss, named terms to log). A robot job's
        BC term on its demos (:attr:`~learners.onpolicy.configs.RobotOnPolicy.demo_bc_coef`)."""

    # -- what a variant may override -------------------------------------------------------
    def make_critic(self) -> nn.Module | None:
        """The critic: V(s) by default."""
        c = self.cfg
        return ValueHead(self.obs_dim, c.hidden, c.activation, c.ortho_init)

    def extra_param_groups(self) -> list[dict]:
        return []

    def critic_prediction(self, obs: Tensor, actions: Tensor) -> Tensor:
        """What the value loss regresses onto the targets: V(s)."""
        return self.critic(obs)

    @torch.no_grad()
    def value(self, obs: Tensor) -> Tensor:
        """The state value bootstrapped from (V(s); 0 without a critic)."""
        return self.critic(obs) if self.critic is not None else torch.zeros(len(obs))

    def targets(self, batch: RolloutBatch) -> tuple[np.ndarray, np.ndarray | None]:
        """(advantages, value targets or None), time-major ``(T, N)``."""
        raise NotImplementedError

    # -- acting ------------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Sampled actions, their log-probs and the states' values, for the rollout."""
        a, logp = self.policy.sample(obs)
        return a, logp, self.value(obs)

    # -- schedules ---------------------------------------------------------------------------
    def set_progress(self, fraction: float) -> None:
        """Where the run is (0 at the start, 1 at the end of the budget): the learning rates
        anneal and the entropy coefficient decays along it."""
        self.progress = min(max(fraction, 0.0), 1.0)
        if self.cfg.anneal_lr:
            for g in self.opt.param_groups:
                g["lr"] = g["initial_lr"] * (1.0 - self.progress)

    @property
    def ent_coef(self) -> float:
        c = self.cfg
        if c.ent_coef_final is None:
            return c.ent_coef
        return c.ent_coef + self.progress * (c.ent_coef_final - c.ent_coef)

    @property
    def clip_range(self) -> float | None:
        """The surrogate's clip (PPO); None: the plain policy-gradient loss."""
        return None

    @property
    def value_clip_range(self) -> float | None:
        return None

    @property
    def target_kl(self) -> float | None:
        return None

    # -- one minibatch -----------------------------------------------------------------------
    def losses(self, mb: Minibatch) -> dict[str, Tensor]:
        """The named loss terms of a minibatch (``loss`` is their weighted sum)."""
        logp, entropy = self.policy.log_prob_entropy(mb.obs, mb.actions)
        log_ratio = logp - mb.old_log_probs
        ratio = log_ratio.exp()
        adv = normalize(mb.advantages) if self.cfg.normalize_advantage else mb.advantages
        clip = self.clip_range
        if clip is None:
            pg = policy_gradient_loss(logp, adv)
        else:
            pg = clipped_surrogate_loss(ratio, adv, clip)
        v_loss = torch.zeros(())
        if mb.returns is not None and self.critic is not None:
            pred = self.critic_prediction(mb.obs, mb.actions)
            v_loss = value_loss(pred, mb.returns, mb.old_values, self.value_clip_range)
        ent = entropy.mean()
        loss = pg - self.ent_coef * ent + self.cfg.vf_coef * v_loss
        extra: dict[str, Tensor] = {}
        if self.aux_loss is not None:
            aux, extra = self.aux_loss(len(mb.obs))
            loss = loss + aux
        with torch.no_grad():
            kl = ((ratio - 1.0) - log_ratio).mean()  # Schulman's k3 estimator, >= 0
            frac = ((ratio - 1.0).abs() > clip).float().mean() if clip else torch.zeros(())
        return {"loss": loss, "policy_loss": pg, "value_loss": v_loss, "entropy": ent,
                "approx_kl": kl, "clip_fraction": frac, **extra}  # fmt: skip

    def minibatch_step(self, mb: Minibatch) -> dict[str, Tensor]:
        """Loss, backward (or the hand-written gradients), global gradient-norm clip,
        optimizer step; the loss terms out."""
        if self.explicit_grads and self.aux_loss is None:
            adv = normalize(mb.advantages) if self.cfg.normalize_advantage else mb.advantages
            terms, gs = grads.minibatch_grads(self, mb, adv)
            for p, g in zip(self.params, gs, strict=True):
                p.grad = g
        else:
            terms = self.losses(mb)
            self.opt.zero_grad(set_to_none=True)
            terms["loss"].backward()
        terms["grad_norm"] = clip_or_measure(self.params, self.cfg.max_grad_norm)
        self.opt.step()
        return terms

    # -- the update --------------------------------------------------------------------------
    def update(self, batch: RolloutBatch) -> dict[str, float]:
        """One update on a filled rollout; named statistics out (floats)."""
        sched = self.cfg.schedule()
        adv, ret = self.targets(batch)
        n = batch.steps
        flat = Minibatch(
            batch.obs.reshape(n, -1),
            batch.actions.reshape(n, *batch.actions.shape[2:]),
            batch.log_probs.reshape(n),
            batch.values.reshape(n),
            torch.from_numpy(np.ascontiguousarray(adv, np.float32)).reshape(n),
            None if ret is None else torch.from_numpy(np.asarray(ret, np.float32)).reshape(n),
        )
        size = -(-n // sched.minibatches)
        terms_of: dict[str, list[Tensor]] = {}
        steps, stopped = 0, False
        target_kl = self.target_kl
        for _ in range(sched.epochs):
            order = torch.randperm(n) if sched.minibatches > 1 else None
            for start in range(0, n, size):
                if order is None:
                    mb = flat
                else:
                    idx = order[start : start + size]
                    mb = Minibatch(*(None if x is None else x[idx] for x in flat))
                terms = self.minibatch_step(mb)
                for k, v in terms.items():
                    terms_of.setdefault(k, []).append(v.detach())
                steps += 1
                if target_kl is not None and float(terms["approx_kl"]) > 1.5 * target_kl:
                    stopped = True
                    break
            if stopped:
                break
        self.num_updates += 1
        stats = {k: float(torch.stack(v).mean()) for k, v in terms_of.items() if k != "approx_kl"}
        stats["approx_kl"] = self.kl_to(flat)
        stats["explained_variance"] = (  # of the value targets by the rollout's values
            float("nan") if ret is None else R.explained_variance(batch.values.numpy(), ret)
        )
        stats.update(minibatches=steps, kl_stop=stopped, ent_coef=self.ent_coef,
                     lr=self.opt.param_groups[0]["lr"], adv_mean=float(np.mean(adv)))  # fmt: skip
        return stats

    @torch.no_grad()
    def kl_to(self, flat: Minibatch) -> float:
        """Approximate KL from the rollout's policy to the updated one, over the whole
        rollout (the k3 estimator on the actions taken)."""
        logp, _ = self.policy.log_prob_entropy(flat.obs, flat.actions)
        log_ratio = logp - flat.old_log_probs
        return float(((log_ratio.exp() - 1.0) - log_ratio).mean())

    # -- state for checkpoints ---------------------------------------------------------------
    def state_dicts(self) -> dict:
        return {
            "actor": self.policy.state_dict(),
            "critic": None if self.critic is None else self.critic.state_dict(),
            "train_state": {"opt": self.opt.state_dict(), "num_updates": self.num_updates,
                            "config": self.cfg.model_dump(mode="json")},
        }  # fmt: skip

    def load_state_dicts(self, d: dict) -> None:
        self.policy.load_state_dict(d["actor"])
        if self.critic is not None:
            self.critic.load_state_dict(d["critic"])
        self.opt.load_state_dict(d["train_state"]["opt"])
        self.num_updates = d["train_state"]["num_updates"]


def clip_or_measure(params: list[Tensor], max_norm: float | None) -> Tensor:
    """Clip the global gradient norm to ``max_norm`` (None: only measure it); the norm out."""
    if max_norm is not None:
        return torch.nn.utils.clip_grad_norm_(params, max_norm, foreach=True)
    grads = [p.grad for p in params if p.grad is not None]
    return torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))


# -- the variants -----------------------------------------------------------------------------


class PPO(OnPolicy):
    """GAE advantages, lambda-return value targets, the clipped surrogate."""

    cfg: PPOConfig

    @property
    def clip_range(self) -> float:
        return self.cfg.clip_range

    @property
    def value_clip_range(self) -> float | None:
        return self.cfg.clip_range_vf

    @property
    def target_kl(self) -> float | None:
        return self.cfg.target_kl

    def targets(self, batch):
        b, c = _np(batch), self.cfg
        adv = R.gae(b.rewards, b.values, b.next_values, b.ends, c.gamma, c.gae_lambda)
        return adv, adv + b.values


class A2C(OnPolicy):
    """GAE (lambda 1 by default: returns bootstrapped at the rollout's end) or fixed n-step
    targets; one gradient step per rollout."""

    cfg: A2CConfig

    def targets(self, batch):
        b, c = _np(batch), self.cfg
        if c.advantage == "nstep":
            ret = R.n_step_targets(b.rewards, b.next_values, b.ends, c.gamma, c.n_step)
            return ret - b.values, ret
        adv = R.gae(b.rewards, b.values, b.next_values, b.ends, c.gamma, c.gae_lambda)
        return adv, adv + b.values


class REINFORCE(OnPolicy):
    """Monte Carlo returns (total or future) less a learned, running-mean or no baseline."""

    cfg: REINFORCEConfig

    def __init__(self, cfg: REINFORCEConfig, *args, **kwargs):
        self.baseline_mean: float | None = None
        super().__init__(cfg, *args, **kwargs)

    def make_critic(self):
        return super().make_critic() if self.cfg.baseline == "value" else None

    def targets(self, batch):
        b, c = _np(batch), self.cfg
        future = R.discounted_returns(b.rewards, b.next_values, b.ends, c.gamma)
        g = future if c.returns == "future" else R.episode_returns(
            b.rewards, b.next_values, b.ends, c.gamma)  # fmt: skip
        if c.baseline == "value":
            return g - b.values, future
        if c.baseline == "running_mean":  # the mean before this batch (its own at first)
            mean = float(np.mean(g))
            base = mean if self.baseline_mean is None else self.baseline_mean
            self.baseline_mean = c.baseline_decay * base + (1 - c.baseline_decay) * mean
            return g - base, None
        return g, None


class QAC(OnPolicy):
    """Q actor-critic: the log-probs weighted by Q(s,a) (less V(s) = E_pi Q(s,.) with the
    baseline), the critic by expected SARSA."""

    cfg: QACConfig

    def make_critic(self):
        if not self.discrete:
            raise ValueError("qac needs discrete actions (its critic is Q(s, .) per action)")
        c = self.cfg
        return QHead(self.obs_dim, self.action_dim, c.hidden, c.activation, c.ortho_init)

    def critic_prediction(self, obs, actions):
        return self.critic(obs).gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)

    @torch.no_grad()
    def value(self, obs):
        return (self.policy(obs).exp() * self.critic(obs)).sum(-1)

    @torch.no_grad()
    def targets(self, batch):
        b, c = _np(batch), self.cfg
        obs = batch.obs.reshape(-1, self.obs_dim)
        q = self.critic(obs)
        q_sa = q.gather(-1, batch.actions.reshape(-1, 1).long()).squeeze(-1)
        adv = q_sa - (self.policy(obs).exp() * q).sum(-1) if c.baseline else q_sa
        target = b.rewards + c.gamma * b.next_values  # expected SARSA, one step
        return adv.numpy().reshape(b.rewards.shape), target


class _Np(NamedTuple):
    rewards: np.ndarray
    values: np.ndarray
    next_values: np.ndarray
    ends: np.ndarray


def _np(batch: RolloutBatch) -> _Np:
    return _Np(batch.rewards.numpy(), batch.values.numpy(), batch.next_values.numpy(),
               batch.ends.numpy())  # fmt: skip
