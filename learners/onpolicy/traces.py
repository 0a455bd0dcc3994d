"""The per-step actor-critics with eligibility traces: TD(lambda) actor-critic and the
Konda-Tsitsiklis actor-critic with compatible features.

Both run :class:`~learners.onpolicy.algos.OnPolicy`'s update loop on one-step rollouts of
``n_envs`` envs (1: the textbook's single stream); what differs is the step
(:meth:`minibatch_step`): the gradients are not a loss's but the traces', one trace per env,
``z_i <- gamma * lambda * z_i + grad_i``, applied as ``theta <- theta + lr * mean_i delta_i
z_i`` (written into ``.grad`` as ``-mean_i delta_i z_i``, so SGD with one env is exactly the
textbook update and Adam rescales it). An env's traces are cleared when its episode ends.
The per-env gradients come from one batched backward (the outer-product rule for the MLP
heads' linear layers; ``torch.func`` for anything else), so ``n_envs`` streams cost about
one step of autograd.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.func import functional_call, grad, vmap

from learners.onpolicy import returns as R
from learners.onpolicy.algos import Minibatch, OnPolicy, clip_or_measure
from learners.onpolicy.configs import KondaACConfig, TDLambdaACConfig
from learners.onpolicy.heads import PolicyHead


class EligibilityTraces:
    """Accumulating traces, one tensor per parameter: ``z <- decay * z + g``; with
    ``n_envs``, one trace per env, ``(n_envs, *p.shape)``, fed per-env gradients."""

    def __init__(self, params: list[Tensor], n_envs: int | None = None):
        lead = () if n_envs is None else (n_envs,)
        self.z = [p.new_zeros(lead + p.shape) for p in params]

    def reset(self, envs: Tensor | None = None) -> None:
        """Clear every trace, or those of the envs where the mask ``envs`` is true."""
        if envs is None:
            torch._foreach_zero_(self.z)
        else:
            for z in self.z:
                z[envs] = 0.0

    def accumulate(self, grads: list[Tensor] | tuple[Tensor, ...], decay: float) -> list[Tensor]:
        torch._foreach_mul_(self.z, decay)
        torch._foreach_add_(self.z, list(grads))
        return self.z


class _Method(nn.Module):
    """``module.<name>(*args)`` as a forward, so :func:`torch.func.functional_call` can
    differentiate any of a head's methods by its parameters."""

    def __init__(self, module: nn.Module, name: str, out: int | None = None):
        super().__init__()
        self.m, self.name, self.out = module, name, out

    def forward(self, *args):
        y = getattr(self.m, self.name)(*args)
        return y if self.out is None else y[self.out]


def per_env_grads(module: nn.Module, method: str, *inputs: Tensor, out: int | None = None):
    """The gradient of ``module.method(x_i...)`` (a scalar per row, or output ``out`` of a
    tuple) by the module's parameters, for each row i of ``inputs``: a tuple of
    ``(B, *p.shape)``, in ``module.parameters()`` order. Rows must not interact (no batch
    statistics), as in every head here.

    A module whose parameters all sit in ``nn.Linear`` layers, each called once (the MLP
    heads), gets them from one batched backward: a linear layer's per-row gradients are the
    outer products of its output's gradient and its input, row by row (Goodfellow 2015's
    per-example gradient trick; Opacus computes them so). Others go through ``torch.func``
    (a vmap of grad), which the unit tests check the first against."""
    linears = [m for m in module.modules() if isinstance(m, nn.Linear)]
    in_linears = {id(p) for m in linears for p in m.parameters(recurse=False)}
    if all(id(p) in in_linears for p in module.parameters()):
        found = _linear_grads(module, method, linears, inputs, out)
        if found is not None:
            return found
    return _vmap_grads(module, method, *inputs, out=out)


def _linear_grads(module, method, linears, inputs, out):
    """:func:`per_env_grads` by the outer-product rule, or None when a layer ran other than
    once on ``(B, in)`` inputs."""
    seen: dict[nn.Module, list[tuple[Tensor, Tensor]]] = {m: [] for m in linears}

    def keep(m, args, y):
        seen[m].append((args[0], y))

    hooks = [m.register_forward_hook(keep) for m in linears]
    try:
        with torch.enable_grad():
            y = getattr(module, method)(*inputs)
            y = y if out is None else y[out]
            if any(len(v) != 1 or v[0][0].dim() != 2 for v in seen.values()):
                return None
            ys = [seen[m][0][1] for m in linears]
            gys = torch.autograd.grad(y.sum(), ys, allow_unused=True)
    finally:
        for h in hooks:
            h.remove()
    per_param: dict[int, Tensor] = {}
    for m, y_m, gy in zip(linears, ys, gys, strict=True):
        x = seen[m][0][0].detach()
        gy = torch.zeros_like(y_m) if gy is None else gy
        per_param[id(m.weight)] = gy.unsqueeze(2) * x.unsqueeze(1)  # (B, out, in)
        if m.bias is not None:
            per_param[id(m.bias)] = gy
    return tuple(per_param[id(p)] for p in module.parameters())


def _vmap_grads(module: nn.Module, method: str, *inputs: Tensor, out: int | None = None):
    """:func:`per_env_grads` by ``torch.func``: any module, one vectorised call."""
    call = _Method(module, method, out)
    names = [f"m.{n}" for n, _ in module.named_parameters()]
    params = tuple(p.detach() for p in module.parameters())

    def one(ps, *xs):
        y = functional_call(call, dict(zip(names, ps, strict=True)),
                            tuple(x.unsqueeze(0) for x in xs))  # fmt: skip
        return y.sum()

    return vmap(grad(one), in_dims=(None, *([0] * len(inputs))))(params, *inputs)


def _mean_step(delta: Tensor, z: list[Tensor]) -> list[Tensor]:
    """``mean_i delta_i z_i`` per parameter (``z``: per-env traces or gradients)."""
    return [torch.tensordot(delta, x, dims=1) / len(delta) for x in z]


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
        n = cfg.n_envs
        self.actor_traces = EligibilityTraces(self.actor_params, n)
        self.critic_traces = EligibilityTraces(self.critic_params, n)
        self.discount = torch.ones(n)  # S&B's I = gamma^t, per env

    def targets(self, batch):
        b = batch
        delta = R.td_errors(b.rewards.numpy(), b.values.numpy(), b.next_values.numpy(),
                            self.cfg.gamma)  # fmt: skip
        return delta, None

    def _actor_grads(self, mb: Minibatch) -> tuple[tuple[Tensor, ...], Tensor, Tensor]:
        """(grad log pi(a_i|s_i) per env ``(N, *p.shape)``, log pi, entropy), and the gradient
        of the envs' mean entropy (scaled by -ent_coef) kept for the actor's ``.grad`` when
        the bonus is on."""
        g = per_env_grads(self.policy, "log_prob_entropy", mb.obs, mb.actions, out=0)
        ent = self.ent_coef
        self._ent_grads = None
        if ent > 0:
            logp, entropy = self.policy.log_prob_entropy(mb.obs, mb.actions)
            ge = torch.autograd.grad(entropy.mean(), self.actor_params)
            self._ent_grads = [-ent * x for x in ge]
        else:
            with torch.no_grad():
                logp, entropy = self.policy.log_prob_entropy(mb.obs, mb.actions)
        return g, logp.detach(), entropy.detach()

    def _actor_update(self, step: list[Tensor]) -> None:
        """``.grad`` of the actor's parameters: -step, less the entropy bonus's gradient."""
        if self._ent_grads is not None:
            step = [s - e for s, e in zip(step, self._ent_grads, strict=True)]
        _set_grads(self.actor_params, [-s for s in step])

    def minibatch_step(self, mb: Minibatch) -> dict[str, Tensor]:
        c = self.cfg
        g_pi, logp, entropy = self._actor_grads(mb)
        g_v = per_env_grads(self.critic, "forward", mb.obs)
        delta = mb.advantages  # one step of each env, (N,)
        z_v = self.critic_traces.accumulate(g_v, c.gamma * c.lam_critic)
        if c.discount_actor:
            g_pi = [x * self.discount.view(-1, *[1] * (x.dim() - 1)) for x in g_pi]
        z_pi = self.actor_traces.accumulate(g_pi, c.gamma * c.lam_actor)
        self._actor_update(_mean_step(delta, z_pi))
        _set_grads(self.critic_params, [-x for x in _mean_step(delta, z_v)])
        norm = clip_or_measure(self.params, c.max_grad_norm)
        self.opt.step()
        return _step_stats(delta, logp, entropy, norm)

    def update(self, batch):
        stats = super().update(batch)
        ends = torch.as_tensor(batch.ends).reshape(-1).bool()
        self.discount *= self.cfg.gamma
        if bool(ends.any()):
            self.reset_traces(ends)
        return stats

    def reset_traces(self, envs: Tensor | None = None) -> None:
        """Clear the traces (and I) of every env, or of those where ``envs`` is true."""
        self.actor_traces.reset(envs)
        self.critic_traces.reset(envs)
        if envs is None:
            self.discount.fill_(1.0)
        else:
            self.discount[envs] = 1.0


def compatible_features(policy: PolicyHead, obs: Tensor, actions: Tensor) -> Tensor:
    """phi(s, a) = grad_theta log pi(a|s), flattened over the policy's parameters: one row
    ``(B, n_params)`` per (state, action) pair (Sutton et al. 2000; Konda & Tsitsiklis
    2000). Under pi they have zero mean, sum_a pi(a|s) phi(s, a) = grad sum_a pi(a|s) = 0."""
    g = per_env_grads(policy, "log_prob_entropy", obs, actions, out=0)
    return _flat(g)


def _flat(g: tuple[Tensor, ...] | list[Tensor]) -> Tensor:
    """Per-row gradients ``(B, *p.shape)`` as one ``(B, n_params)``."""
    return torch.cat([x.reshape(len(x), -1) for x in g], dim=1)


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
        self.w_traces = EligibilityTraces([self.w], cfg.n_envs)

    def advantage(self, obs: Tensor, actions: Tensor) -> Tensor:
        """The compatible critic's advantage w . phi(s, a), ``(B,)``."""
        return compatible_features(self.policy, obs, actions) @ self.w.detach()

    def minibatch_step(self, mb: Minibatch) -> dict[str, Tensor]:
        c = self.cfg
        g_pi, logp, entropy = self._actor_grads(mb)
        phi = _flat(g_pi)  # (N, n_params)
        a_w = phi @ self.w.detach()
        g_v = per_env_grads(self.critic, "forward", mb.obs)
        delta = mb.advantages - a_w
        decay = c.gamma * c.lam
        z_v = self.critic_traces.accumulate(g_v, decay)
        (z_w,) = self.w_traces.accumulate([phi], decay)
        self._actor_update(_mean_step(a_w, g_pi))
        _set_grads(self.critic_params, [-x for x in _mean_step(delta, z_v)])
        (self.w.grad,) = [-x for x in _mean_step(delta, [z_w])]
        norm = clip_or_measure(self.params, c.max_grad_norm)
        self.opt.step()
        stats = _step_stats(delta, logp, entropy, norm)
        stats["compatible_advantage"] = a_w
        return stats

    def reset_traces(self, envs: Tensor | None = None) -> None:
        super().reset_traces(envs)
        self.w_traces.reset(envs)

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
    pg, v = -(d * logp).mean(), (d * d).mean()
    return {"loss": pg + v, "policy_loss": pg, "value_loss": v, "entropy": entropy.mean(),
            "approx_kl": zero, "clip_fraction": zero, "grad_norm": norm}  # fmt: skip
