"""The hand-written SAC gradients (learners.grads) against autograd's, and the lean Adam step
against ``Optimizer.step``."""

import copy

import pytest
import torch

from learners import grads
from learners.buffer import Batch
from learners.networks import set_obs_norm
from learners.sac import SAC, SACConfig, actor_loss, td_target

OBS, ACT, B = 12, 7, 64

CONFIGS = {
    "default (LayerNorm critics, BC term)": SACConfig(),
    "SB3 nets (no LayerNorm, no BC)": SACConfig(layer_norm=False, bc_alpha=0.0),
    "actor LayerNorm": SACConfig(actor_layer_norm=True),
    "5 critics, subset 2, entropy backup": SACConfig(
        num_critics=5, critic_subset=2, backup_entropy=True
    ),
}


def _sac(cfg: SACConfig, seed: int = 0) -> SAC:
    torch.manual_seed(seed)
    sac = SAC(OBS, ACT, cfg)
    # Non-trivial observation standardisation and temperature, so both are exercised.
    set_obs_norm(sac.networks(), torch.linspace(-1, 1, OBS), torch.linspace(0.5, 2, OBS))
    with torch.no_grad():
        sac.log_alpha.fill_(-1.0)
    return sac


def _batch(num_offline: int, seed: int = 1) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(
        torch.randn(B, OBS, generator=g),
        torch.rand(B, ACT, generator=g) * 2 - 1,
        torch.randn(B, generator=g),
        torch.randn(B, OBS, generator=g),
        (torch.rand(B, generator=g) < 0.1).float(),
        torch.zeros(B),
        num_offline,
    )


def _close(got, want, rtol=1e-5):
    for g, w in zip(got, want, strict=True):
        assert g.shape == w.shape
        scale = float(w.abs().max()) + 1e-12
        assert float((g - w).abs().max()) <= rtol * scale


@pytest.mark.parametrize("name", CONFIGS)
def test_critic_gradients_match_autograd(name):
    sac = _sac(CONFIGS[name])
    batch = _batch(B // 2)
    with torch.no_grad():
        target = td_target(sac, batch)
    q = sac.critic(batch.obs, batch.action)
    loss = ((q - target) ** 2).mean(dim=1).sum()
    want = torch.autograd.grad(loss, sac._critic_params)
    with torch.no_grad():
        got_loss, got_q, got = grads.critic_grads(sac, batch, target)
    assert torch.allclose(got_loss, loss.detach(), rtol=1e-6)
    assert torch.allclose(got_q, q.detach())
    assert any(float(g.abs().max()) > 0 for g in got)
    _close(got, want)


@pytest.mark.parametrize("num_offline", [B // 2, 0])
@pytest.mark.parametrize("name", CONFIGS)
def test_actor_gradients_match_autograd(name, num_offline):
    sac = _sac(CONFIGS[name])
    batch = _batch(num_offline)
    torch.manual_seed(7)  # the same Gaussian noise for both
    loss, logp, bc = actor_loss(sac, batch)
    want = torch.autograd.grad(loss, sac._actor_params)
    torch.manual_seed(7)
    with torch.no_grad():
        got_loss, got_logp, got_bc, got = grads.actor_grads(sac, batch)
    assert torch.allclose(got_loss, loss.detach(), rtol=1e-5, atol=1e-6)
    assert torch.allclose(got_logp, logp.detach(), rtol=1e-5, atol=1e-4)
    assert torch.allclose(got_bc, bc.detach(), rtol=1e-5)
    _close(got, want)


def test_explicit_and_autograd_updates_agree_over_many_steps():
    cfg = CONFIGS["default (LayerNorm critics, BC term)"]
    a = _sac(cfg)
    b = copy.deepcopy(a)
    b.cfg = cfg.model_copy(update={"explicit_grads": False})
    assert a._explicit() and not b._explicit()
    for step in range(20):
        batch = _batch(B // 2, seed=100 + step)
        torch.manual_seed(step)
        sa = a.update([batch])
        torch.manual_seed(step)
        sb = b.update([batch])
        assert abs(sa.critic_loss - sb.critic_loss) <= 1e-4 * max(1.0, abs(sb.critic_loss))
    for pa, pb in zip(
        [*a._actor_params, *a._critic_params, *a._target_params],
        [*b._actor_params, *b._critic_params, *b._target_params],
        strict=True,
    ):
        assert torch.allclose(pa, pb, atol=1e-5)
    assert torch.allclose(a.log_alpha, b.log_alpha, atol=1e-6)


@pytest.mark.parametrize("name", CONFIGS)
def test_bf16_gradients_match_autograd_under_autocast(name):
    """bf16 hidden layers, fp32 output layers, fp32 gradients: as autocast computes them."""
    sac = _sac(CONFIGS[name].model_copy(update={"precision": "bf16"}))
    batch = _batch(B // 2)
    with torch.no_grad(), sac._autocast():
        target = td_target(sac, batch).float()
    with sac._autocast():
        q = sac.critic(batch.obs, batch.action)
        loss = ((q - target) ** 2).mean(dim=1).sum()
    want = torch.autograd.grad(loss, sac._critic_params)
    with torch.no_grad():
        _, got_q, got = grads.critic_grads(sac, batch, target)
    assert got_q.dtype == torch.float32 and all(g.dtype == torch.float32 for g in got)
    _close(got, want, rtol=3e-2)
    torch.manual_seed(7)
    with sac._autocast():
        loss, _, _ = actor_loss(sac, batch)
    want = torch.autograd.grad(loss, sac._actor_params)
    torch.manual_seed(7)
    with torch.no_grad():
        got = grads.actor_grads(sac, batch)[3]
    _close(got, want, rtol=3e-2)
    # bf16 is not fp32: the same gradients in fp32 differ by more than rounding noise
    sac.cfg = sac.cfg.model_copy(update={"precision": "fp32"})
    torch.manual_seed(7)
    with torch.no_grad():
        fp32 = grads.actor_grads(sac, batch)[3]
    assert any(not torch.equal(a, b) for a, b in zip(got, fp32, strict=True))


def test_autograd_when_asked_and_for_bc_pretraining():
    assert not _sac(SACConfig(explicit_grads=False))._explicit()
    sac = _sac(SACConfig())
    assert sac._explicit() and not sac._explicit(bc_only=True)


def test_adam_step_is_bit_identical_to_optimizer_step_and_survives_a_reload():
    torch.manual_seed(0)
    ps = [torch.nn.Parameter(torch.randn(5, 3)), torch.nn.Parameter(torch.randn(7))]
    qs = [torch.nn.Parameter(p.detach().clone()) for p in ps]
    ref = torch.optim.Adam(ps, lr=1e-3, fused=True)
    opt = torch.optim.Adam(qs, lr=1e-3, fused=True)
    for i in range(6):
        if i == 3:  # a checkpoint reload replaces every state tensor
            opt = torch.optim.Adam(qs, lr=1e-3, fused=True)
            opt.load_state_dict(copy.deepcopy(ref.state_dict()))
        for p, q in zip(ps, qs, strict=True):
            p.grad = torch.randn_like(p)
            q.grad = p.grad.clone()
        ref.step()
        grads.adam_step(opt)
        assert all(torch.equal(p, q) for p, q in zip(ps, qs, strict=True))
    assert [float(opt.state[q]["step"]) for q in qs] == [6.0, 6.0]


def test_adam_step_defers_to_optimizer_step_for_other_options():
    p = torch.nn.Parameter(torch.ones(3))
    opt = torch.optim.Adam([p], lr=0.1, fused=True, weight_decay=0.5)
    for _ in range(2):
        p.grad = torch.ones(3)
        grads.adam_step(opt)
    q = torch.nn.Parameter(torch.ones(3))
    ref = torch.optim.Adam([q], lr=0.1, fused=True, weight_decay=0.5)
    for _ in range(2):
        q.grad = torch.ones(3)
        ref.step()
    assert torch.equal(p, q)


def test_gradient_clipping_acts_on_the_hand_written_gradients_as_on_autograds():
    cfg = SACConfig(max_grad_norm=0.05)
    a = _sac(cfg)
    b = copy.deepcopy(a)
    b.cfg = cfg.model_copy(update={"explicit_grads": False})
    batch = _batch(B // 2)
    torch.manual_seed(0)
    sa = a.update([batch])
    torch.manual_seed(0)
    sb = b.update([batch])
    # the norms reported are before clipping, and above the limit: clipping happened
    assert sa.critic_grad_norm > 0.05 and sa.actor_grad_norm > 0.05
    assert abs(sa.critic_grad_norm - sb.critic_grad_norm) <= 1e-4 * sb.critic_grad_norm
    for sac in (a, b):  # the gradients the optimizers stepped with were clipped to the limit
        for params in (sac._critic_params, sac._actor_params):
            norm = torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in params]))
            assert abs(float(norm) - 0.05) < 1e-4
    for ga, gb in zip(a._critic_params, b._critic_params, strict=True):
        assert torch.allclose(ga.grad, gb.grad, rtol=1e-4, atol=1e-9)
    for pa, pb in zip(
        [*a._actor_params, *a._critic_params], [*b._actor_params, *b._critic_params], strict=True
    ):
        assert torch.allclose(pa, pb, atol=1e-6)
