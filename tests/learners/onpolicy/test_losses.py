"""The loss terms: PPO's clipped surrogate at and beyond the clip boundary, the value clip,
and the update loop's statistics and early stop."""

from __future__ import annotations

import pytest
import torch

from learners.onpolicy.algos import PPO, Minibatch, clipped_surrogate_loss, value_loss
from learners.onpolicy.configs import PPOConfig
from learners.onpolicy.rollout import RolloutBatch

EPS = 0.2


def _grad(ratio: float, adv: float) -> float:
    r = torch.tensor([ratio], requires_grad=True)
    clipped_surrogate_loss(r, torch.tensor([adv]), EPS).backward()
    return float(r.grad)


@pytest.mark.parametrize("ratio", [0.85, 1.0, 1.15])
def test_inside_the_trust_region_the_gradient_is_the_policy_gradients(ratio):
    assert _grad(ratio, 2.0) == pytest.approx(-2.0)
    assert _grad(ratio, -2.0) == pytest.approx(2.0)


def test_at_the_clip_boundary_the_gradient_is_still_the_unclipped_one():
    # r = 1 + eps: both terms of the min are equal, and clamp passes its bound's gradient
    assert _grad(1.0 + EPS, 2.0) == pytest.approx(-2.0)
    assert _grad(1.0 - EPS, -2.0) == pytest.approx(2.0)


@pytest.mark.parametrize(("ratio", "adv"), [(1.3, 2.0), (2.0, 0.5), (0.7, -2.0), (0.1, -0.5)])
def test_beyond_the_clip_boundary_nothing_pushes_the_ratio_further_out(ratio, adv):
    # a positive advantage past 1 + eps, a negative one below 1 - eps: zero gradient
    assert _grad(ratio, adv) == 0.0


@pytest.mark.parametrize(("ratio", "adv"), [(1.3, -2.0), (0.7, 2.0)])
def test_beyond_the_boundary_the_gradient_still_pulls_the_ratio_back(ratio, adv):
    # the pessimistic bound: the unclipped term is the min, its gradient brings r back in
    assert _grad(ratio, adv) == pytest.approx(-adv)


def test_the_ppo_loss_gives_the_policy_no_gradient_from_samples_past_the_trust_region():
    torch.manual_seed(0)
    ppo = PPO(PPOConfig(ent_coef=0.0, ent_coef_final=None, normalize_advantage=False,
                        vf_coef=0.0), 4, 2, discrete=True)  # fmt: skip
    obs, actions = torch.randn(8, 4), torch.randint(0, 2, (8,))
    with torch.no_grad():
        logp, _ = ppo.policy.log_prob_entropy(obs, actions)
    adv = torch.ones(8)

    def policy_grad(old_logp):
        mb = Minibatch(obs, actions, old_logp, torch.zeros(8), adv, torch.zeros(8))
        ppo.opt.zero_grad(set_to_none=True)
        terms = ppo.losses(mb)
        terms["loss"].backward()
        return torch.cat([p.grad.reshape(-1) for p in ppo.actor_params]), terms

    g_in, terms = policy_grad(logp)  # ratio 1
    assert g_in.abs().sum() > 0 and float(terms["clip_fraction"]) == 0.0
    g_out, terms = policy_grad(logp - 0.5)  # ratio e^0.5 = 1.65 > 1.2, advantage > 0
    assert g_out.abs().max() == 0.0
    assert float(terms["clip_fraction"]) == 1.0
    assert float(terms["approx_kl"]) == pytest.approx(float(torch.tensor(0.5).exp() - 1.5))


def test_value_clipping_keeps_the_larger_error():
    pred, target, old = torch.tensor([3.0]), torch.tensor([3.0]), torch.tensor([1.0])
    assert float(value_loss(pred, target, old, None)) == 0.0
    # clipped prediction 1.5 is 1.5 from the target: that error counts
    assert float(value_loss(pred, target, old, 0.5)) == pytest.approx(2.25)


def _batch(T=16, N=2, obs_dim=4) -> RolloutBatch:
    g = torch.Generator().manual_seed(0)
    return RolloutBatch(
        obs=torch.randn(T, N, obs_dim, generator=g),
        actions=torch.randint(0, 2, (T, N), generator=g),
        log_probs=torch.full((T, N), -0.6931),
        values=torch.zeros(T, N),
        rewards=torch.ones(T, N),
        ends=torch.zeros(T, N, dtype=torch.bool),
        next_values=torch.zeros(T, N),
    )


def test_an_update_runs_epochs_times_minibatches_and_reports_named_stats():
    ppo = PPO(PPOConfig(epochs=3, minibatches=4), 4, 2, discrete=True)
    stats = ppo.update(_batch())
    assert stats["minibatches"] == 12 and not stats["kl_stop"]
    for k in ("entropy", "approx_kl", "clip_fraction", "value_loss", "explained_variance",
              "policy_loss", "grad_norm", "ent_coef", "lr"):  # fmt: skip
        assert k in stats
    assert stats["grad_norm"] > 0


def test_the_kl_early_stop_ends_the_passes():
    ppo = PPO(PPOConfig(epochs=10, minibatches=4, target_kl=1e-6, actor_lr=0.05), 4, 2, True)
    stats = ppo.update(_batch())
    assert stats["kl_stop"] and stats["minibatches"] < 40


def test_learning_rate_anneals_and_entropy_coefficient_decays_with_progress():
    ppo = PPO(PPOConfig(actor_lr=1e-3, critic_lr=2e-3, ent_coef=0.02, ent_coef_final=0.0), 4, 2,
              True)  # fmt: skip
    ppo.set_progress(0.75)
    assert [g["lr"] for g in ppo.opt.param_groups] == pytest.approx([2.5e-4, 5e-4])
    assert ppo.ent_coef == pytest.approx(0.005)


def test_a_continuous_ppo_update_learns_from_pre_squash_actions():
    from learners.onpolicy.rollout import RolloutBuffer

    torch.manual_seed(0)
    ppo = PPO(PPOConfig(epochs=2, minibatches=2), 3, 2, discrete=False, low=-2.0, high=2.0)
    assert not ppo.explicit_grads
    buf = RolloutBuffer(8, 2, obs_dim=3, action_dim=2)
    for _ in range(8):
        obs = torch.randn(2, 3)
        a, logp, v = ppo.act(obs)
        assert (abs(ppo.policy.to_env(a)) <= 2.0).all()
        buf.add(obs.numpy(), a.numpy(), logp.numpy(), v.numpy(), torch.randn(2).numpy(),
                [False, False], [False, False])  # fmt: skip
    stats = ppo.update(buf.batch(torch.zeros(2).numpy()))
    assert stats["approx_kl"] > 0 and stats["grad_norm"] > 0
    assert all(v == v for v in stats.values())  # no NaN
