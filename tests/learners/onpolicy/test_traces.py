"""Eligibility traces against a two-step example worked by hand, and the compatible
features' zero mean under the policy (the Konda-Tsitsiklis critic)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from learners.onpolicy.configs import KondaACConfig, TDLambdaACConfig
from learners.onpolicy.rollout import RolloutBatch
from learners.onpolicy.traces import EligibilityTraces, KondaAC, TDLambdaAC, compatible_features


def _step(learner, s, a, r, s_next, terminated: bool) -> RolloutBatch:
    """One env step as the trainer hands it over: V(s) and V(s') at the current weights."""
    obs = torch.tensor([s], dtype=torch.float32)
    v = learner.value(obs)
    nv = 0.0 if terminated else float(learner.value(torch.tensor([s_next], dtype=torch.float32)))
    with torch.no_grad():
        logp, _ = learner.policy.log_prob_entropy(obs, torch.tensor([a]))
    return RolloutBatch(obs[None], torch.tensor([[a]]), logp[None], v[None],
                        torch.tensor([[r]]), torch.tensor([[terminated]]),
                        torch.tensor([[nv]]))  # fmt: skip


def _zero(module) -> None:
    with torch.no_grad():
        for p in module.parameters():
            p.zero_()


def test_accumulating_traces():
    z = EligibilityTraces([torch.zeros(2)])
    z.accumulate([torch.tensor([1.0, 2.0])], 0.5)
    (out,) = z.accumulate([torch.tensor([1.0, 0.0])], 0.5)
    torch.testing.assert_close(out, torch.tensor([1.5, 1.0]))
    z.reset()
    assert z.z[0].abs().sum() == 0


def test_td_lambda_actor_critic_matches_a_two_step_example_worked_by_hand():
    # Linear V(s) = w.s + b and linear softmax logits = theta s + c, all zero at the start;
    # SGD (the textbook update), gamma = lambda = 0.5, both learning rates 0.1.
    cfg = TDLambdaACConfig(hidden=(), optimizer="sgd", gamma=0.5, lam_critic=0.5, lam_actor=0.5,
                           actor_lr=0.1, critic_lr=0.1, ortho_init=False)  # fmt: skip
    ac = TDLambdaAC(cfg, obs_dim=2, action_dim=2, discrete=True)
    _zero(ac.policy)
    _zero(ac.critic)
    w, b = ac.critic.net[0].weight, ac.critic.net[0].bias
    theta, c = ac.policy.net[0].weight, ac.policy.net[0].bias

    # step 0: s0 = (1, 0), a0 = 0, r0 = 1, s1 = (0, 1). V = 0 everywhere, delta0 = 1.
    # z_w = grad V(s0) = (1, 0 | 1); w = 0.1 * 1 * z_w = (0.1, 0 | 0.1).
    # pi = (0.5, 0.5): z_theta = (onehot(0) - pi) s0^T = [[0.5, 0], [-0.5, 0]], z_c = (.5, -.5)
    ac.update(_step(ac, (1.0, 0.0), 0, 1.0, (0.0, 1.0), False))
    torch.testing.assert_close(w.detach(), torch.tensor([[0.1, 0.0]]))
    torch.testing.assert_close(b.detach(), torch.tensor([0.1]))
    torch.testing.assert_close(theta.detach(), torch.tensor([[0.05, 0.0], [-0.05, 0.0]]))
    torch.testing.assert_close(c.detach(), torch.tensor([0.05, -0.05]))

    # step 1: s1 = (0, 1), a1 = 1, r1 = 2, terminated. V(s1) = 0.1, delta1 = 2 - 0.1 = 1.9.
    # z_w = 0.25 * (1, 0 | 1) + (0, 1 | 1) = (0.25, 1 | 1.25)
    # w = (0.1, 0) + 0.19 * (0.25, 1) = (0.1475, 0.19); b = 0.1 + 0.19 * 1.25 = 0.3375
    # logits(s1) = c = (0.05, -0.05): pi1 = sigmoid(0.1) for action 0
    # grad log pi(1|s1): theta (-pi1, pi1) s1^T, c (-pi1, pi1)
    ac.update(_step(ac, (0.0, 1.0), 1, 2.0, (1.0, 1.0), True))
    torch.testing.assert_close(w.detach(), torch.tensor([[0.1475, 0.19]]))
    torch.testing.assert_close(b.detach(), torch.tensor([0.3375]))
    p0 = 1 / (1 + math.exp(-0.1))
    z_theta = torch.tensor([[0.125, -p0], [-0.125, p0]])
    z_c = torch.tensor([0.125 - p0, -0.125 + p0])
    torch.testing.assert_close(theta.detach(), torch.tensor([[0.05, 0.0], [-0.05, 0.0]])
                               + 0.19 * z_theta)  # fmt: skip
    torch.testing.assert_close(c.detach(), torch.tensor([0.05, -0.05]) + 0.19 * z_c)
    # the episode ended: the traces start afresh
    assert all(float(z.abs().sum()) == 0 for z in ac.critic_traces.z + ac.actor_traces.z)


def test_compatible_features_have_zero_mean_under_the_policy():
    torch.manual_seed(0)
    ac = KondaAC(KondaACConfig(hidden=(16,), ortho_init=False), obs_dim=4, action_dim=3,
                 discrete=True)  # fmt: skip
    obs = torch.randn(1, 4) * 2
    actions = torch.arange(3)
    phi = compatible_features(ac.policy, obs.expand(3, 4), actions)  # (3, n_params)
    assert phi.shape[1] == sum(p.numel() for p in ac.policy.parameters())
    pi = ac.policy(obs).exp()[0].detach()
    assert pi.min() > 0.05  # a policy that is far from deterministic: a real test
    assert phi.norm(dim=1).min() > 0.1
    # E_pi[phi] = sum_a pi(a|s) grad log pi(a|s) = grad sum_a pi(a|s) = 0
    torch.testing.assert_close(pi @ phi, torch.zeros(phi.shape[1]), atol=1e-6, rtol=0)
    # so the compatible critic w . phi is orthogonal to constants: zero mean for any w
    with torch.no_grad():
        ac.w.normal_()
    adv = ac.advantage(obs.expand(3, 4), actions)
    assert float(pi @ adv) == pytest.approx(0.0, abs=1e-5) and adv.abs().max() > 1e-2
    # and by sampling: the mean of phi over actions drawn from pi shrinks toward 0
    drawn = torch.multinomial(pi, 20_000, replacement=True)
    mc = phi[drawn].mean(0)
    assert float(mc.norm()) < 0.05 * float(phi.norm(dim=1).mean())
    # the gradients of the raw logits (not of log pi) do not have that property
    logits = ac.policy.net(obs)[0]
    params = list(ac.policy.parameters())
    raw = torch.stack([torch.cat([g.reshape(-1) for g in torch.autograd.grad(
        logits[a], params, retain_graph=True)]) for a in range(3)])  # fmt: skip
    assert float((pi @ raw).norm()) > 1e-2


def test_konda_critic_learns_by_td_lambda_on_value_and_compatible_features():
    torch.manual_seed(0)
    cfg = KondaACConfig(hidden=(), optimizer="sgd", gamma=0.5, lam=1.0, actor_lr=0.0,
                        critic_lr=0.1, advantage_lr=0.1, ortho_init=False)  # fmt: skip
    ac = KondaAC(cfg, obs_dim=2, action_dim=2, discrete=True)
    _zero(ac.critic)
    before = [p.detach().clone() for p in ac.policy.parameters()]
    batch = _step(ac, (1.0, 0.0), 0, 1.0, (0.0, 1.0), False)
    phi = compatible_features(ac.policy, batch.obs[0], batch.actions[0])[0]
    ac.update(batch)
    # w = 0 at first: delta = r + gamma V(s') - V(s) - w.phi = 1, w = 0.1 * 1 * phi
    torch.testing.assert_close(ac.w.detach(), 0.1 * phi)
    np.testing.assert_allclose(ac.critic.net[0].bias.detach().numpy(), [0.1], rtol=1e-6)
    for p, q in zip(ac.policy.parameters(), before, strict=True):  # actor_lr 0
        torch.testing.assert_close(p.detach(), q)


def _steps(learner, rows) -> RolloutBatch:
    """One step of several envs at once: ``rows`` of (s, a, r, s', terminated)."""
    parts = [_step(learner, *row) for row in rows]
    return RolloutBatch(*(torch.cat([getattr(p, f) for p in parts], dim=1)
                          for f in RolloutBatch._fields))  # fmt: skip


@pytest.mark.parametrize("cls,cfg_cls", [(TDLambdaAC, TDLambdaACConfig), (KondaAC, KondaACConfig)])
def test_several_envs_step_by_the_mean_of_their_own_traced_steps(cls, cfg_cls):
    """With n_envs streams (SGD), an update moves the weights by the mean of what each env's
    single-stream learner would have moved them, each env keeps its own traces, and an
    env's traces clear when its episode ends while the others' carry on."""
    rows = [((1.0, 0.0), 0, 1.0, (0.0, 1.0), False), ((0.5, -1.0), 1, -0.5, (1.0, 1.0), True)]
    kw = dict(hidden=(3,), optimizer="sgd", gamma=0.9, actor_lr=0.1, critic_lr=0.1)

    def make(n):
        torch.manual_seed(0)
        return cls(cfg_cls(n_envs=n, **kw), obs_dim=2, action_dim=2, discrete=True)

    both = make(2)
    start = [p.detach().clone() for p in both.params]
    moved = []
    for row in rows:
        one = make(1)
        one.update(_step(one, *row))
        moved.append([p.detach() - q for p, q in zip(one.params, start, strict=True)])
    both.update(_steps(both, rows))
    for k, (p, q) in enumerate(zip(both.params, start, strict=True)):
        torch.testing.assert_close(p.detach() - q, (moved[0][k] + moved[1][k]) / 2)
    assert sum(float(m.abs().sum()) for m in moved[0]) > 0  # not a check of zero steps
    traces = both.critic_traces.z + (both.w_traces.z if cls is KondaAC else both.actor_traces.z)
    for z in traces:
        assert float(z[0].abs().sum()) > 0 and float(z[1].abs().sum()) == 0


@pytest.mark.parametrize("head", ["categorical", "value", "q"])
def test_per_row_gradients_by_the_linear_rule_match_autograd_row_by_row(head):
    from learners.onpolicy.heads import CategoricalHead, QHead, ValueHead
    from learners.onpolicy.traces import _vmap_grads, per_env_grads

    torch.manual_seed(0)
    obs = torch.randn(5, 4)
    if head == "categorical":
        m, method, args, out = CategoricalHead(4, 3, (8, 6)), "log_prob_entropy", (obs,
                                torch.tensor([0, 2, 1, 1, 0])), 0  # fmt: skip
    elif head == "value":
        m, method, args, out = ValueHead(4, (8, 6)), "forward", (obs,), None
        m.obs_norm.set(torch.full((4,), 0.5), torch.full((4,), 2.0))
    else:
        m, method, args, out = QHead(4, 3, (8,)), "forward", (obs,), None
    got = per_env_grads(m, method, *args, out=out)
    for i in range(len(obs)):  # row i alone, by plain autograd
        y = getattr(m, method)(*(a[i : i + 1] for a in args))
        y = y if out is None else y[out]
        want = torch.autograd.grad(y.sum(), list(m.parameters()))
        for g, w in zip(got, want, strict=True):
            torch.testing.assert_close(g[i], w, rtol=1e-5, atol=1e-6)
    for g, w in zip(got, _vmap_grads(m, method, *args, out=out), strict=True):
        torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-6)
    assert all(p.grad is None for p in m.parameters())  # nothing written into .grad


def test_a_head_with_a_parameter_outside_its_linear_layers_takes_the_vmap_path():
    from learners.onpolicy.heads import TanhGaussianHead
    from learners.onpolicy.traces import per_env_grads

    torch.manual_seed(0)
    m = TanhGaussianHead(4, 2, (8,))
    obs, actions = torch.randn(3, 4), torch.rand(3, 2) * 1.8 - 0.9
    got = per_env_grads(m, "log_prob_entropy", obs, actions, out=0)
    names = [n for n, _ in m.named_parameters()]
    assert "log_std" in names and len(got) == len(names)
    for i in range(3):
        y = m.log_prob_entropy(obs[i : i + 1], actions[i : i + 1])[0]
        want = torch.autograd.grad(y.sum(), list(m.parameters()))
        for g, w in zip(got, want, strict=True):
            torch.testing.assert_close(g[i], w, rtol=1e-4, atol=1e-5)
