"""The policy heads against torch.distributions, and acting (greedy, sampled, squashed)."""

from __future__ import annotations

import numpy as np
import torch
from torch.distributions import Categorical, Independent, Normal, TransformedDistribution
from torch.distributions.transforms import TanhTransform

from learners.onpolicy.heads import CategoricalHead, TanhGaussianHead, build_policy


def test_tanh_gaussian_log_prob_matches_torch_distributions():
    torch.manual_seed(0)
    head = TanhGaussianHead(5, 3, hidden=(16,), ortho_init=False, log_std_init=-0.3)
    with torch.no_grad():
        head.log_std.copy_(torch.tensor([-0.5, 0.0, 0.4]))
    obs = torch.randn(64, 5)
    u, logp = head.sample(obs)
    mean, log_std = head(obs)
    ref = TransformedDistribution(Independent(Normal(mean, log_std.exp()), 1), [TanhTransform()])
    lp, entropy = head.log_prob_entropy(obs, u)
    ok = (torch.tanh(u).abs() < 0.999).all(-1)  # atanh of a saturated tanh loses the sample
    torch.testing.assert_close(lp[ok], ref.log_prob(torch.tanh(u))[ok], atol=2e-4, rtol=1e-4)
    torch.testing.assert_close(logp, lp, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(entropy, Independent(Normal(mean, log_std.exp()), 1).entropy())


def test_categorical_log_prob_and_entropy_match_torch_distributions():
    torch.manual_seed(0)
    head = CategoricalHead(4, 3, hidden=(8, 8), ortho_init=False)
    obs = torch.randn(32, 4)
    actions, logp = head.sample(obs)
    ref = Categorical(logits=head.net(obs))
    lp, entropy = head.log_prob_entropy(obs, actions)
    torch.testing.assert_close(lp, ref.log_prob(actions))
    torch.testing.assert_close(logp, ref.log_prob(actions))
    torch.testing.assert_close(entropy, ref.entropy())


def test_greedy_acting_is_argmax_and_tanh_of_the_mean_and_actions_stay_in_bounds():
    torch.manual_seed(0)
    cat = CategoricalHead(4, 3, hidden=(8,), ortho_init=False)
    obs = np.random.default_rng(0).normal(size=(10, 4)).astype(np.float32)
    logits = cat.net(torch.from_numpy(obs))
    assert (cat.act(obs) == logits.argmax(-1).numpy()).all()
    assert cat.act(obs[0]).shape == ()
    g = TanhGaussianHead(4, 2, hidden=(8,), low=[-2.0, 0.0], high=[2.0, 1.0], log_std_init=2.0)
    with torch.no_grad():
        g.net[-1].bias.copy_(torch.tensor([50.0, -50.0]))  # a mean far past the bounds
    det = g.act(obs)
    np.testing.assert_allclose(det, np.tile([2.0, 0.0], (10, 1)))
    sampled = g.act(obs, deterministic=False)
    assert (sampled >= [-2.0, 0.0]).all() and (sampled <= [2.0, 1.0]).all()


def test_a_policy_is_rebuilt_from_its_config_and_state_dict():
    for head in (CategoricalHead(4, 2, hidden=(8,)), TanhGaussianHead(4, 2, hidden=(8,), high=2.0)):
        copy = build_policy(head.config())
        copy.load_state_dict(head.state_dict())
        obs = np.ones((1, 4), np.float32)
        np.testing.assert_allclose(copy.act(obs), head.act(obs))
