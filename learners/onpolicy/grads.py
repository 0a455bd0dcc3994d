"""Hand-written gradients of the batch variants' minibatch loss (PPO, A2C, REINFORCE), as
:mod:`learners.grads` does for SAC: the same loss as :meth:`OnPolicy.losses`, differentiated
without autograd's graph, for a categorical policy and a V(s) critic on MLP torsos (tanh or
ReLU). Measured here on CartPole's PPO minibatch (256 rows, 64x64), the per-node cost of
autograd's graph was most of an update; the matrix products are the same either way. Tested
against autograd (tests/learners/onpolicy/test_grads.py).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from learners.onpolicy.heads import CategoricalHead, ValueHead


def supported(learner) -> bool:
    """Whether ``learner``'s minibatch step can use these gradients (else autograd)."""
    return (
        learner.cfg.explicit_grads
        and type(learner.policy) is CategoricalHead
        and (learner.critic is None or type(learner.critic) is ValueHead)
    )


def _layers(net: nn.Sequential) -> list[nn.Linear]:
    return [m for m in net if isinstance(m, nn.Linear)]


def mlp_forward(net: nn.Sequential, x: Tensor, relu: bool) -> tuple[Tensor, list[Tensor]]:
    """The MLP's output and the input of each of its linear layers (for the backward)."""
    layers = _layers(net)
    inputs = [x]
    for lin in layers[:-1]:
        h = torch.addmm(lin.bias, inputs[-1], lin.weight.t())
        inputs.append(h.relu_() if relu else h.tanh_())
    last = layers[-1]
    return torch.addmm(last.bias, inputs[-1], last.weight.t()), inputs


def mlp_backward(net: nn.Sequential, inputs: list[Tensor], d_out: Tensor, relu: bool):
    """Gradients of the MLP's parameters (in ``net.parameters()`` order) from d loss / d out."""
    layers = _layers(net)
    grads: list[Tensor] = []
    d = d_out
    for k in range(len(layers) - 1, -1, -1):
        grads[:0] = [d.t() @ inputs[k], d.sum(0)]
        if k > 0:
            dh = d @ layers[k].weight
            h = inputs[k]
            d = dh * (h > 0) if relu else dh.mul_(1.0 - h * h)
    return grads


@torch.no_grad()
def minibatch_grads(learner, mb, adv: Tensor) -> tuple[dict[str, Tensor], list[Tensor]]:
    """The loss terms of :meth:`OnPolicy.losses` on ``mb`` (with its advantages ``adv``,
    normalised or not) and the gradient of ``loss`` for each of ``learner.params``."""
    cfg, relu = learner.cfg, learner.cfg.activation == "relu"
    n = adv.numel()
    logits, a_in = mlp_forward(learner.policy.net, mb.obs, relu)
    logp_all = torch.log_softmax(logits, -1)
    p = logp_all.exp()
    idx = mb.actions.long().unsqueeze(-1)
    logp = logp_all.gather(-1, idx).squeeze(-1)
    log_ratio = logp - mb.old_log_probs
    ratio = log_ratio.exp()
    clip = learner.clip_range
    if clip is None:
        pg = -(logp * adv).mean()
        g_logp = -adv / n
        frac = torch.zeros(())
    else:
        unclipped, clipped = ratio * adv, ratio.clamp(1.0 - clip, 1.0 + clip) * adv
        pg = -torch.minimum(unclipped, clipped).mean()
        g_logp = -(adv * ratio) * (unclipped <= clipped) / n  # the min's active branch
        frac = ((ratio - 1.0).abs() > clip).float().mean()
    entropy = -(p * logp_all).sum(-1)
    ent_coef = learner.ent_coef
    # d(-log pi(a))/dz = p - onehot(a); d(-H)/dz = p (log p + H)
    d_logits = p * (ent_coef / n * (logp_all + entropy.unsqueeze(-1)) - g_logp.unsqueeze(-1))
    d_logits.scatter_add_(-1, idx, g_logp.unsqueeze(-1))
    grads = mlp_backward(learner.policy.net, a_in, d_logits, relu)
    v_loss = torch.zeros(())
    if learner.critic is not None:
        if mb.returns is None:
            grads += [torch.zeros_like(q) for q in learner.critic_params]
        else:
            v_loss, d_v = _value_loss_grad(learner, mb)
            v, v_in = d_v
            grads += mlp_backward(learner.critic.net, v_in, v.unsqueeze(-1), relu)
    loss = pg - ent_coef * entropy.mean() + cfg.vf_coef * v_loss
    kl = ((ratio - 1.0) - log_ratio).mean()
    terms = {"loss": loss, "policy_loss": pg, "value_loss": v_loss,
             "entropy": entropy.mean(), "approx_kl": kl, "clip_fraction": frac}  # fmt: skip
    return terms, grads


def _value_loss_grad(learner, mb):
    """(value loss, (vf_coef * d loss / d V, the critic's layer inputs))."""
    relu = learner.cfg.activation == "relu"
    out, v_in = mlp_forward(learner.critic.net, learner.critic.obs_norm(mb.obs), relu)
    v, n = out.squeeze(-1), mb.returns.numel()
    err = v - mb.returns
    c = learner.value_clip_range
    if c is None:
        loss, d = (err * err).mean(), 2.0 * err / n
    else:
        delta = v - mb.old_values
        err_c = mb.old_values + delta.clamp(-c, c) - mb.returns
        e1, e2 = err * err, err_c * err_c
        loss = torch.maximum(e1, e2).mean()
        d = torch.where(e1 >= e2, 2.0 * err, 2.0 * err_c * (delta.abs() <= c)) / n
    return loss, (learner.cfg.vf_coef * d, v_in)
