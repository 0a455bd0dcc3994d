"""The per-step actor-critics with eligibility traces: TD(lambda) actor-critic and the
Konda-Tsitsiklis actor-critic with compatible features.

Both run :class:`~learners.onpolicy.algos.OnPolicy`'s update loop on one-step rollouts of one
env; what differs is the step (:meth:`minibatch_step`): the gradients are not a loss's but
the traces', ``z <- gamma * lambda * z + grad``, applied as ``theta <- theta + lr * delta * z``
(written into ``.grad`` as ``-delta * z``, so SGD is exactly the textbook update and Adam
rescales it). The traces are cleared when an episode ends.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from learners.onpolicy import returns as R
from learners.onpolicy.algos import Minibatch, OnPolicy, clip_or_measure
from learners.onpolicy.configs import KondaACConfig, TDLambdaACConfig
from learners.onpolicy.heads import PolicyHead


class EligibilityTraces:
    """Accumulating traces, one tensor per parameter: ``z <- decay * z + g``."""

    def __init__(self, params: list[Tensor]):
        self.z = [torch.zeros_like(p) for p in params]

    def reset(self) -> None:
        torch._foreach_zero_(self.z)

    def accumulate(self, grads: list[Tensor] | tuple[Tensor, ...], decay: float) -> list[Tensor]:
        torch._foreach_mul_(self.z, decay)
        torch._foreach_add_(self.z, list(grads))
        return self.z


def _set_grads(params: list[Tensor], grads: list[Tensor]) -> None:
    for p, g in zip(params, grads, strict=True):
        p.grad = g


class TDLambdaAC(OnPolicy):
    """S&B's episodic actor-critic with eligibility traces (section 13.6), per env step:
    delta = r + gamma V(s') - V(s); z_w <- gamma lam_w z_w + grad V(s);
    z_th <- gamma lam_th z_th + I grad log pi(a|s); w += a_w delta z_w; th += a_th delta z_th
    (plus the entropy bonus's gradient, untraced)."""

    cfg: TDLambdaACConfig

    def __init__(self, cfg, *args, **kwargs):
        super().__init__(cfg, *args, **kwargs)
        self.actor_traces = EligibilityTraces(self.actor_params)
        self.critic_traces = EligibilityTraces(self.critic_params)
        self.discount = 1.0  # S&B's I = gamma^t

    def targets(self, batch):
        b = batch
        delta = R.td_errors(b.rewards.numpy(), b.values.numpy(), b.next_values.numpy(),
                            self.cfg.gamma)  # fmt: skip
        return delta, None

    def _actor_grads(self, mb: Minibatch) -> tuple[tuple[Tensor, ...], Tensor, Tensor]:
        """(grad log pi(a|s), log pi, entropy), and the entropy's gradient added into
        ``.grad`` of the actor's parameters (scaled by -ent_coef) when the bonus is on."""
        logp, entropy = self.policy.log_prob_entropy(mb.obs, mb.actions)
        ent = self.ent_coef
        g = torch.autograd.grad(logp.sum(), self.actor_params, retain_graph=ent > 0)
        self._ent_grads = None
        if ent > 0:
            ge = torch.autograd.grad(entropy.sum(), self.actor_params)
            self._ent_grads = [-ent * x for x in ge]
        return g, logp.detach(), entropy.detach()

    def _actor_update(self, step: list[Tensor]) -> None:
        """``.grad`` of the actor's parameters: -step, less the entropy bonus's gradient."""
        if self._ent_grads is not None:
            step = [s - e for s, e in zip(step, self._ent_grads, strict=True)]
        _set_grads(self.actor_params, [-s for s in step])

    def minibatch_step(self, mb: Minibatch) -> dict[str, Tensor]:
        c = self.cfg
        g_pi, logp, entropy = self._actor_grads(mb)
        v = self.critic(mb.obs)
        g_v = torch.autograd.grad(v.sum(), self.critic_params)
        delta = mb.advantages.sum()  # one step of one env
        z_v = self.critic_traces.accumulate(g_v, c.gamma * c.lam_critic)
        weight = self.discount if c.discount_actor else 1.0
        z_pi = self.actor_traces.accumulate([weight * x for x in g_pi], c.gamma * c.lam_actor)
        self._actor_update([delta * z for z in z_pi])
        _set_grads(self.critic_params, [-delta * z for z in z_v])
        norm = clip_or_measure(self.params, c.max_grad_norm)
        self.opt.step()
        return _step_stats(delta, logp, entropy, norm)

    def update(self, batch):
        stats = super().update(batch)
        if bool(batch.ends.any()):
            self.reset_traces()
        else:
            self.discount *= self.cfg.gamma
        return stats

    def reset_traces(self) -> None:
        self.actor_traces.reset()
        self.critic_traces.reset()
        self.discount = 1.0


def compatible_features(policy: PolicyHead, obs: Tensor, actions: Tensor) -> Tensor:
    """phi(s, a) = grad_theta log pi(a|s), flattened over the policy's parameters: one row
    ``(B, n_params)`` per (state, action) pair (Sutton et al. 2000; Konda & Tsitsiklis
    2000). Under pi they have zero mean, sum_a pi(a|s) phi(s, a) = grad sum_a pi(a|s) = 0."""
    params = list(policy.parameters())
    rows = []
    for i in range(len(obs)):
        logp, _ = policy.log_prob_entropy(obs[i : i + 1], actions[i : i + 1])
        g = torch.autograd.grad(logp.sum(), params, allow_unused=True)
        rows.append(torch.cat([(torch.zeros_like(p) if x is None else x).reshape(-1)
                               for p, x in zip(params, g, strict=True)]))  # fmt: skip
    return torch.stack(rows)


class KondaAC(TDLambdaAC):
    """Konda & Tsitsiklis (2000): the critic Q(s, a) = V(s) + w . phi(s, a) learns by
    TD(lambda) on (grad V, phi) with the expected-SARSA error
    delta = r + gamma V(s') - V(s) - w . phi(s, a) (E_pi w . phi(s', .) = 0); the actor
    steps along the compatible advantage (w . phi) phi."""

    cfg: KondaACConfig

    def extra_param_groups(self) -> list[dict]:
        n = sum(p.numel() for p in self.actor_params)
        self.w = nn.Parameter(torch.zeros(n))
        return [{"params": [self.w], "lr": self.cfg.advantage_lr}]

    def __init__(self, cfg, *args, **kwargs):
        super().__init__(cfg, *args, **kwargs)
        self.w_traces = EligibilityTraces([self.w])

    def advantage(self, obs: Tensor, actions: Tensor) -> Tensor:
        """The compatible critic's advantage w . phi(s, a), ``(B,)``."""
        return compatible_features(self.policy, obs, actions) @ self.w.detach()

    def minibatch_step(self, mb: Minibatch) -> dict[str, Tensor]:
        c = self.cfg
        g_pi, logp, entropy = self._actor_grads(mb)
        phi = torch.cat([x.reshape(-1) for x in g_pi])
        a_w = phi @ self.w.detach()
        v = self.critic(mb.obs)
        g_v = torch.autograd.grad(v.sum(), self.critic_params)
        delta = mb.advantages.sum() - a_w
        decay = c.gamma * c.lam
        z_v = self.critic_traces.accumulate(g_v, decay)
        (z_w,) = self.w_traces.accumulate([phi], decay)
        self._actor_update([a_w * x for x in g_pi])
        _set_grads(self.critic_params, [-delta * z for z in z_v])
        self.w.grad = -delta * z_w
        norm = clip_or_measure(self.params, c.max_grad_norm)
        self.opt.step()
        stats = _step_stats(delta, logp, entropy, norm)
        stats["compatible_advantage"] = a_w
        return stats

    def reset_traces(self) -> None:
        super().reset_traces()
        self.w_traces.reset()

    def state_dicts(self) -> dict:
        d = super().state_dicts()
        d["critic"] = {"value": self.critic.state_dict(), "w": self.w.detach().clone()}
        return d

    def load_state_dicts(self, d: dict) -> None:
        critic = d["critic"]
        super().load_state_dicts({**d, "critic": critic["value"]})
        with torch.no_grad():
            self.w.copy_(critic["w"])


def _step_stats(delta: Tensor, logp: Tensor, entropy: Tensor, norm: Tensor) -> dict:
    d = delta.detach()
    zero = torch.zeros(())
    return {"loss": -(d * logp).sum() + d**2, "policy_loss": -(d * logp).sum(),
            "value_loss": d**2, "entropy": entropy.mean(), "approx_kl": zero,
            "clip_fraction": zero, "grad_norm": norm}  # fmt: skip
