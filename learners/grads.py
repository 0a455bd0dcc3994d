"""SAC's gradients written out by hand: the losses of :mod:`learners.sac`, differentiated
without autograd.

An SAC update at batch 256 with [256, 256] networks is small: on one CPU core its matrix
products take ~5 ms, and autograd's graph (hundreds of nodes, each recorded, saved and
replayed) adds ~0.7 ms to its ~8.5 ms (measured side by side: docs/BENCHMARKS.md). Here the
forward passes run under ``no_grad`` and keep only what the backward pass needs; the
backward pass is the chain rule, layer by layer, with aten's own ReLU and LayerNorm backward
kernels. With ``precision="bf16"`` the hidden layers run in bf16 and the output layers in
fp32, as under autocast. :func:`supported` says which configurations this covers; the rest
take autograd. ``tests/learners/test_grads.py`` checks every gradient against autograd's.

The tanh-Gaussian's log-prob has a short closed-form gradient: with ``u = mean + std * eps``
and ``a = tanh(u)``, ``log pi = sum(-eps^2 / 2 - log std) - sum(log(1 - a^2))`` (up to a
constant), so ``d log pi / du = 2 a`` and ``d log pi / d log std = -1`` besides the path
through ``u``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn
from torch.optim import optimizer as _optimizer

from learners.bc import bc_target
from learners.networks import (
    LOG_STD_HALF_RANGE,
    CriticEnsemble,
    TanhGaussianActor,
    bias_relu_,
    squashed_log_std,
    tanh_gaussian_log_prob,
)

if TYPE_CHECKING:
    from learners.buffer import Batch
    from learners.sac import SAC

_relu_bwd = torch.ops.aten.threshold_backward
_ln_bwd = torch.ops.aten.native_layer_norm_backward
_LN_EPS = 1e-5  # F.layer_norm's and nn.LayerNorm's default


def supported(sac: SAC, bc_only: bool = False) -> bool:
    """Whether this module computes the update's gradients: every SAC step but BC
    pre-training (a plain regression, left to autograd)."""
    return not bc_only and type(sac.actor) is TanhGaussianActor


def compute_dtype(sac: SAC) -> torch.dtype:
    """The hidden layers' dtype: bf16 for ``precision="bf16"`` (weights, optimizer state and
    the output layers stay fp32, as under autocast), else fp32."""
    return torch.bfloat16 if sac.cfg.precision == "bf16" else torch.float32


def adam_step(opt: torch.optim.Optimizer) -> None:
    """``opt.step()`` for a single-group fused Adam, without ``Optimizer.step``'s per-call
    Python (hooks, grouping tensors by device and dtype: ~0.1 ms a call, measured): the same
    ``_fused_adam_`` kernel on the same state, so checkpoints and results are unchanged.
    Anything else (the first step, which creates the state; hooks; other options) goes
    through ``opt.step()``."""
    g = opt.param_groups[0] if len(opt.param_groups) == 1 else {}
    plain = (
        isinstance(opt, torch.optim.Adam)
        and g.get("fused")
        and not (g["amsgrad"] or g["maximize"] or g["weight_decay"] or g["differentiable"])
        and not g.get("decoupled_weight_decay")
        and not isinstance(g["lr"], Tensor)
        and not (opt._optimizer_step_pre_hooks or opt._optimizer_step_post_hooks)
    )
    params = [p for p in g["params"] if p.grad is not None] if plain else []
    state = [opt.state.get(p) for p in params]
    hooks = _optimizer._global_optimizer_pre_hooks or _optimizer._global_optimizer_post_hooks
    if not params or not all(state) or hooks:
        opt.step()
        return
    steps = [st["step"] for st in state]
    torch._foreach_add_(steps, 1)
    beta1, beta2 = g["betas"]
    torch._fused_adam_(
        params,
        [p.grad for p in params],
        [st["exp_avg"] for st in state],
        [st["exp_avg_sq"] for st in state],
        [],
        steps,
        amsgrad=False,
        lr=g["lr"],
        beta1=beta1,
        beta2=beta2,
        weight_decay=0.0,
        eps=g["eps"],
        maximize=False,
        grad_scale=None,
        found_inf=None,
    )


# -- critic ensemble --------------------------------------------------------------------------


def _low(ts, dtype: torch.dtype) -> list[Tensor]:
    return [t if t.dtype == dtype else t.to(dtype) for t in ts]


def critic_forward(
    critic: CriticEnsemble, x: Tensor, params, dtype: torch.dtype = torch.float32
) -> tuple[Tensor, list]:
    """Q of every member, (E, B, 1), and what :func:`critic_backward` needs. ``x`` is the
    normalised observation and the action side by side, (B, in). With ``dtype`` bf16 the
    hidden layers run in bf16 and the output layer in fp32, as under bf16 autocast in
    :meth:`CriticEnsemble.forward`."""
    w, b, g, s = params
    w, b = [*_low(w[:-1], dtype), w[-1]], [*_low(b[:-1], dtype), b[-1]]
    g, s = _low(g, dtype), _low(s, dtype)
    h = x.to(dtype).expand(critic.num_members, *x.shape)
    saved = []
    for i in range(len(w) - 1):
        if critic.layer_norm:
            z = torch.baddbmm(b[i], h, w[i])
            n, mu, rstd = torch.native_layer_norm(z, z.shape[-1:], None, None, _LN_EPS)
            out = torch.addcmul(s[i], n, g[i]).relu_()
        elif dtype == torch.float32:
            n = mu = rstd = None
            out = z = bias_relu_(torch.bmm(h, w[i]), b[i])
        else:  # the bias inside the product, rounded to bf16 once (as autocast's baddbmm)
            n = mu = rstd = None
            out = z = torch.baddbmm(b[i], h, w[i]).relu_()
        saved.append((h, z, n, mu, rstd, out))
        h = out
    h = h.float()
    saved.append((h, (w, b, g, s)))
    return torch.baddbmm(b[-1], h, w[-1]), saved


def critic_backward(
    critic: CriticEnsemble, gq: Tensor, saved: list, input_cols: slice | None = None
) -> tuple[list[Tensor] | None, Tensor | None]:
    """Back-propagate ``gq`` = dL/dQ, (E, B, 1), or (E, 1, 1) if it is the same for every row
    (saves a pass over the hidden activations), through the weights :func:`critic_forward`
    used. Without ``input_cols`` (the critic step): returns (the weights' fp32 gradients in
    ``critic.parameters()`` order, None). With them (the actor step, through fixed
    weights): returns (None, dL/dx[:, input_cols] summed over the members, (B, cols), fp32)
    and computes no weight gradient."""
    weight_grads = input_cols is None
    last = len(saved) - 1
    h, (w, _, g, _) = saved[last]
    f32 = torch.float32
    gw, gb = [None] * len(w), [None] * len(w)
    gg, gs = [None] * len(g), [None] * len(g)
    if weight_grads:
        gw[last], gb[last] = torch.bmm(h.mT, gq), gq.sum(1, keepdim=True)
    gh = gq * w[last].mT  # an outer product: a bmm with k = 1 took 4x as long
    for i in reversed(range(last)):
        h_in, z, n, mu, rstd, out = saved[i]
        gz = _relu_bwd(gh.to(out.dtype), out, 0)
        if critic.layer_norm:
            if weight_grads:
                gg[i] = (gz * n).sum(1, keepdim=True, dtype=f32)
                gs[i] = gz.sum(1, keepdim=True, dtype=f32)
            gz = _ln_bwd(gz * g[i], z, z.shape[-1:], mu, rstd, None, None, [True, False, False])[0]
        if weight_grads:
            gw[i] = torch.bmm(h_in.mT, gz).to(f32)
            gb[i] = gz.sum(1, keepdim=True, dtype=f32)
        if i > 0:
            gh = torch.bmm(gz, w[i].mT)
        elif not weight_grads:
            gh = torch.bmm(gz, w[0][:, input_cols].mT)
    if not weight_grads:
        return None, gh.sum(0, dtype=f32)
    return gw + gb + gg + gs, None


def critic_grads(sac: SAC, batch: Batch, target: Tensor) -> tuple[Tensor, Tensor, list[Tensor]]:
    """The critic loss of :func:`learners.sac.critic_loss` (sum over members of the mean
    squared TD error) and its gradients. Returns (loss, Q (E, B), gradients)."""
    critic = sac.critic
    params = critic.param_groups()
    x = torch.cat([critic.obs_norm(batch.obs), batch.action], dim=-1)
    q, saved = critic_forward(critic, x, params, compute_dtype(sac))
    diff = q - target.unsqueeze(-1)
    loss = diff.square().mean(dim=1).sum()
    grads, _ = critic_backward(critic, diff.mul_(2.0 / len(target)), saved)
    return loss, q.squeeze(-1), grads


# -- actor ------------------------------------------------------------------------------------


def _mlp_forward(net: nn.Sequential, x: Tensor, dtype: torch.dtype) -> tuple[Tensor, list]:
    """The actor's MLP; with ``dtype`` bf16 every layer but the output one runs in bf16, as
    under autocast in :meth:`TanhGaussianActor._out`."""
    saved = []
    x = x.to(dtype)
    last = len(net) - 1
    for i, m in enumerate(net):
        if isinstance(m, nn.Linear):
            if i == last:
                x = x.float()
            wt, bias = (m.weight, m.bias) if i == last else _low((m.weight, m.bias), dtype)
            saved.append((x, wt))
            x = torch.addmm(bias, x, wt.t())
        elif isinstance(m, nn.LayerNorm):
            wt, bias = _low((m.weight, m.bias), dtype)
            y, mu, rstd = torch.native_layer_norm(x, m.normalized_shape, wt, bias, m.eps)
            saved.append((x, mu, rstd, wt, bias))
            x = y
        else:  # ReLU
            x = x.relu_()
            saved.append(x)
    return x, saved


def _mlp_backward(net: nn.Sequential, g: Tensor, saved: list) -> dict[Tensor, Tensor]:
    grads, f32 = {}, torch.float32
    for m, sv in zip(reversed(net), reversed(saved), strict=True):
        if isinstance(m, nn.Linear):
            x, wt = sv
            grads[m.weight], grads[m.bias] = torch.mm(g.t(), x).to(f32), g.sum(0, dtype=f32)
            if sv is not saved[0]:
                g = torch.mm(g, wt)
        elif isinstance(m, nn.LayerNorm):
            x, mu, rstd, wt, bias = sv
            g, gw, gb = _ln_bwd(g, x, m.normalized_shape, mu, rstd, wt, bias, [True, True, True])
            grads[m.weight], grads[m.bias] = gw.to(f32), gb.to(f32)
        else:
            g = _relu_bwd(g.to(sv.dtype), sv, 0)
    return grads


def actor_grads(sac: SAC, batch: Batch) -> tuple[Tensor, Tensor, Tensor, list[Tensor]]:
    """The actor loss of :func:`learners.sac.actor_loss` (alpha log pi, the critics' mean Q scaled by the BC term's lambda, the BC term on the offline rows) and its
    gradients. Returns (loss, log pi, BC MSE, gradients in ``actor.parameters()`` order)."""
    actor, critic, cfg = sac.actor, sac.critic, sac.cfg
    obs = batch.obs
    n, k, adim = len(obs), batch.num_offline, actor.action_dim
    dtype = compute_dtype(sac)
    out, saved = _mlp_forward(actor.net, actor.obs_norm(obs), dtype)
    mean, raw = out[:, :adim], out[:, adim:]
    t = torch.tanh(raw)
    log_std = squashed_log_std(t)
    std = log_std.exp()
    eps = torch.randn_like(mean)  # the same draw as TanhGaussianActor.sample
    u = torch.addcmul(mean, std, eps)
    a = torch.tanh(u)
    logp = tanh_gaussian_log_prob(eps, u, log_std)

    # Q of the sampled actions through the critics' (fixed) weights, back to the actions.
    params = critic.param_groups()
    x = torch.cat([critic.obs_norm(obs), a], dim=-1)
    q, csaved = critic_forward(critic, x, params, dtype)
    q = q.squeeze(-1).mean(dim=0)
    alpha = sac.temperature.detach()
    use_bc = cfg.bc_alpha > 0 and k > 0
    lam = cfg.bc_alpha / (q.abs().mean() + 1e-6) if use_bc else torch.ones((), device=q.device)
    gq = (-lam / (critic.num_members * n)).expand(critic.num_members, 1, 1)
    _, ga = critic_backward(critic, gq, csaved, slice(x.shape[1] - adim, None))

    glogp = alpha / n
    gu = ga.mul_(1 - a.square()).add_(a * (2 * glogp))
    gmean = gu.clone()
    loss = alpha * logp.mean() - lam * q.mean()
    det = torch.tanh(mean[:k])
    if use_bc:
        err = det - bc_target(batch.action[:k])
        bc = err.square().sum(-1).mean()
        loss = loss + bc
        gmean[:k] += err.mul_(2.0 / k).mul_(1 - det.square())
    else:
        bc = torch.zeros(())
    graw = (gu * std * eps - glogp).mul_((1 - t.square()).mul_(LOG_STD_HALF_RANGE))
    grads = _mlp_backward(actor.net, torch.cat([gmean, graw], dim=-1), saved)
    return loss, logp, bc, [grads[p] for p in actor.parameters()]
