"""The hand-written minibatch gradients against autograd, on the same loss."""

from __future__ import annotations

import pytest
import torch

from learners.onpolicy.algos import A2C, PPO, QAC, REINFORCE, Minibatch
from learners.onpolicy.configs import A2CConfig, PPOConfig, QACConfig, REINFORCEConfig


def _minibatch(n=64, obs_dim=5, n_actions=3) -> Minibatch:
    g = torch.Generator().manual_seed(0)
    return Minibatch(
        obs=torch.randn(n, obs_dim, generator=g),
        actions=torch.randint(0, n_actions, (n,), generator=g),
        # old log-probs about the policy's: ratios on both sides of the clip range
        old_log_probs=torch.log(torch.full((n,), 1 / n_actions))
        + 0.4 * torch.randn(n, generator=g),
        old_values=torch.randn(n, generator=g),
        advantages=torch.randn(n, generator=g),
        returns=torch.randn(n, generator=g),
    )


CASES = [
    (PPO, PPOConfig()),
    (PPO, PPOConfig(clip_range_vf=0.2, ent_coef=0.05, ent_coef_final=None, activation="relu")),
    (PPO, PPOConfig(normalize_advantage=False, clip_range=0.1, hidden=(7,))),
    (A2C, A2CConfig(ent_coef=0.01)),
    (REINFORCE, REINFORCEConfig(baseline="none", normalize_advantage=True)),
    (REINFORCE, REINFORCEConfig(baseline="value")),
]


@pytest.mark.parametrize(("cls", "cfg"), CASES, ids=lambda x: getattr(x, "__name__", ""))
def test_hand_written_gradients_match_autograd(cls, cfg):
    torch.manual_seed(0)
    learner = cls(cfg, 5, 3, discrete=True)
    assert learner.explicit_grads
    mb = _minibatch()
    from learners.onpolicy import grads
    from learners.onpolicy.algos import normalize

    adv = normalize(mb.advantages) if cfg.normalize_advantage else mb.advantages
    terms, gs = grads.minibatch_grads(learner, mb, adv)
    ref = learner.losses(mb)
    learner.opt.zero_grad(set_to_none=True)
    ref["loss"].backward()
    assert 0 < float(terms["clip_fraction"]) < 1 or learner.clip_range is None
    for k in ("loss", "policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction"):
        torch.testing.assert_close(terms[k], ref[k].detach(), msg=k)
    for p, g in zip(learner.params, gs, strict=True):
        expected = torch.zeros_like(p) if p.grad is None else p.grad
        torch.testing.assert_close(g, expected, atol=1e-6, rtol=1e-4)


def test_other_networks_fall_back_to_autograd():
    assert not QAC(QACConfig(), 5, 3, discrete=True).explicit_grads
    assert not PPO(PPOConfig(), 5, 3, discrete=False).explicit_grads
    assert not PPO(PPOConfig(explicit_grads=False), 5, 3, discrete=True).explicit_grads
