import math

import numpy as np
import pytest
import torch

from learners.buffer import Batch, MixedSampler, ReplayBuffer
from learners.networks import CriticEnsemble, TanhGaussianActor
from learners.sac import SAC, SACConfig, polyak_update
from robot_io.transitions import Transitions

OBS, ACT = 12, 7


def _sampler(seed=0, n=500):
    rng = np.random.default_rng(seed)
    online, offline = ReplayBuffer(n, OBS, ACT, seed=seed), ReplayBuffer(n, OBS, ACT, seed=seed + 1)
    for buf in (online, offline):
        o = rng.normal(size=(n, OBS)).astype(np.float32)
        f32 = np.float32
        buf.add_batch(
            Transitions(
                obs=o, action=rng.uniform(-1, 1, (n, ACT)).astype(f32),
                reward=(rng.random(n) < 0.1).astype(f32), next_obs=o + 0.01,
                done=(rng.random(n) < 0.05).astype(f32), is_intervention=np.zeros(n, f32),
                episode_index=np.zeros(n, np.int64),
            )
        )  # fmt: skip
    return MixedSampler(online, offline, batch_size=64)


def _params(module):
    return [p.detach().clone() for p in module.parameters()]


@pytest.mark.parametrize(
    "cfg",
    [
        SACConfig(),
        SACConfig(
            num_critics=5,
            critic_subset=2,
            layer_norm=False,
            bc_alpha=0.0,
            utd_ratio=3,
            backup_entropy=True,
        ),
        SACConfig(precision="bf16"),
    ],
)
def test_update_changes_parameters_and_returns_finite_metrics(cfg):
    torch.manual_seed(0)
    sac = SAC(OBS, ACT, cfg)
    sampler = _sampler()
    before_actor, before_critic, before_target = (
        _params(sac.actor),
        _params(sac.critic),
        _params(sac.critic_target),
    )
    alpha0 = float(sac.log_alpha.detach())
    stats = sac.update(sampler.sample)
    d = stats.to_dict()
    for key in (
        "critic_loss",
        "actor_loss",
        "temperature",
        "entropy",
        "q_mean",
        "critic_grad_norm",
        "actor_grad_norm",
    ):
        assert math.isfinite(d[key]), key
    assert d["critic_grad_norm"] > 0 and d["actor_grad_norm"] > 0
    assert sac.num_updates == cfg.utd_ratio
    assert any(
        not torch.equal(a, b) for a, b in zip(before_actor, sac.actor.parameters(), strict=True)
    )
    assert any(
        not torch.equal(a, b) for a, b in zip(before_critic, sac.critic.parameters(), strict=True)
    )
    assert any(
        not torch.equal(a, b)
        for a, b in zip(before_target, sac.critic_target.parameters(), strict=True)
    )
    assert float(sac.log_alpha.detach()) != alpha0


def test_actor_step_computes_no_critic_weight_gradients():
    sac = SAC(OBS, ACT)
    sampler = _sampler()
    sac.critic_opt.zero_grad(set_to_none=True)
    sac.update_actor(sampler.sample())
    assert all(p.grad is None for p in sac.critic.parameters())


def test_bc_only_pretraining_moves_actor_toward_demos():
    torch.manual_seed(0)
    sac = SAC(OBS, ACT)
    sampler = _sampler()
    first = sac.update([sampler.sample()], bc_only=True).bc_mse
    for _ in range(200):
        last = sac.update([sampler.sample()], bc_only=True).bc_mse
    assert last < first


def test_ensemble_matches_per_member_linear_layers():
    torch.manual_seed(0)
    ens = CriticEnsemble(OBS, ACT, (32, 32), num_members=3, layer_norm=False)
    obs, act = torch.randn(5, OBS), torch.randn(5, ACT)
    q = ens(obs, act)
    assert q.shape == (3, 5)
    x = torch.cat([obs, act], -1)
    for m in range(3):
        h = torch.relu(x @ ens.weights[0][m] + ens.biases[0][m])
        h = torch.relu(h @ ens.weights[1][m] + ens.biases[1][m])
        torch.testing.assert_close(q[m], (h @ ens.weights[2][m] + ens.biases[2][m]).squeeze(-1))


def test_tanh_gaussian_log_prob_matches_change_of_variables():
    torch.manual_seed(0)
    actor = TanhGaussianActor(OBS, ACT, (16,))
    obs = torch.randn(4, OBS)
    a, logp, det = actor.sample(obs)
    assert (a.abs() < 1).all() and (det.abs() < 1).all()
    mean, log_std = actor.dist_params(obs)
    u = torch.atanh(a.clamp(-1 + 1e-6, 1 - 1e-6))
    base = torch.distributions.Normal(mean, log_std.exp()).log_prob(u).sum(-1)
    expected = base - torch.log(1 - a**2 + 1e-12).sum(-1)
    torch.testing.assert_close(logp, expected, atol=2e-2, rtol=1e-3)


def test_polyak_update():
    p, t = [torch.ones(3)], [torch.zeros(3)]
    polyak_update(p, t, 0.1)
    torch.testing.assert_close(t[0], torch.full((3,), 0.1))


def test_temperature_gradient_matches_autograd():
    from learners.sac import temperature_loss

    sac = SAC(OBS, ACT)
    logp = torch.randn(64)
    loss, grad = temperature_loss(sac, logp)
    auto = -(sac.log_alpha * (logp + sac.target_entropy)).mean()
    (expected,) = torch.autograd.grad(auto, sac.log_alpha)
    torch.testing.assert_close(grad, expected)
    torch.testing.assert_close(loss, auto.detach())


def test_update_without_metrics_still_learns():
    torch.manual_seed(0)
    sac = SAC(OBS, ACT)
    before = _params(sac.critic)
    assert sac.update(_sampler().sample, metrics=False) is None
    assert any(not torch.equal(a, b) for a, b in zip(before, sac.critic.parameters(), strict=True))


def test_actor_warmup_leaves_the_actor_alone():
    torch.manual_seed(0)
    sac = SAC(OBS, ACT)
    sampler = _sampler()
    before = _params(sac.actor)
    sac.update(sampler.sample, update_actor=False)
    assert all(torch.equal(a, b) for a, b in zip(before, sac.actor.parameters(), strict=True))


def test_bf16_autocast_keeps_q_values_and_log_probs_in_fp32():
    """Under bf16 autocast the hidden layers run in bf16, but the critics' and the actor's
    last layers run in fp32: Q-values, means and log-probs keep fp32 precision."""
    torch.manual_seed(0)
    critic = CriticEnsemble(OBS, ACT, (32, 32), 2, layer_norm=True)
    actor = TanhGaussianActor(OBS, ACT, (32, 32))
    obs, act = torch.randn(16, OBS), torch.rand(16, ACT) * 2 - 1
    q32 = critic(obs, act)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        q16 = critic(obs, act)
        a, logp, det = actor.sample(obs)
        mean, log_std = actor.dist_params(obs)
    assert {t.dtype for t in (q16, logp, a, det, mean, log_std)} == {torch.float32}
    assert torch.allclose(q16, q32, atol=0.05)  # bf16 hidden layers: close, not equal
    assert not torch.equal(q16, q32)


def test_a_bad_config_is_refused_by_field():
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="critic_subset"):
        SACConfig(num_critics=2, critic_subset=0)
    with pytest.raises(ValidationError, match="precision"):
        SACConfig(precision="fp8")
    with pytest.raises(ValidationError, match="hiden"):
        SACConfig.model_validate({"hiden": [8]})


def _gripper_sampler(seed=0, n=600):
    """Demos whose gripper command is the sign of the first feature (close above 0, open
    below), the arm's actions random; no reward."""
    rng = np.random.default_rng(seed)
    bufs = []
    for k in range(2):
        buf = ReplayBuffer(n, OBS, ACT, seed=seed + k)
        o = rng.normal(size=(n, OBS)).astype(np.float32)
        a = rng.uniform(-1, 1, (n, ACT)).astype(np.float32)
        a[:, -1] = np.where(o[:, 0] > 0, 1.0, -1.0) * rng.uniform(0.5, 1.0, n)
        f32 = np.float32
        buf.add_batch(
            Transitions(
                obs=o, action=a, reward=np.zeros(n, f32), next_obs=o + 0.01,
                done=np.zeros(n, f32), is_intervention=np.zeros(n, f32),
                episode_index=np.zeros(n, np.int64),
            )
        )  # fmt: skip
        bufs.append(buf)
    return MixedSampler(bufs[0], bufs[1], batch_size=64)


def test_the_grasp_critic_learns_double_dqn_targets_and_its_margin_ranks_the_demos_first():
    """With ``gripper_critic`` the continuous actor and critics act in the arm's actions
    only; the grasp critic's TD target takes the next command from the online head and its
    value from the target head (double DQN); after BC pre-training with the margin the
    greedy gripper repeats the demonstrated command on states it has not seen."""
    from learners.grasp import grasp_loss
    from learners.networks import GRIPPER_COMMANDS, HybridActor, gripper_index

    torch.manual_seed(0)
    sac = SAC(OBS, ACT, SACConfig(gripper_critic=True, hidden=(64, 64), critic_lr=1e-3))
    assert sac.actor.action_dim == ACT - 1 and isinstance(sac.policy, HybridActor)
    assert sac.target_entropy == -(ACT - 1) / 2
    torch.testing.assert_close(
        gripper_index(torch.tensor([-0.3, 0.0, 1e-3])), torch.tensor([0, 1, 2])
    )

    sampler = _gripper_sampler(n=2000)
    b = sampler.sample()
    with torch.no_grad():  # online and target heads apart, so the double-DQN choice shows
        for p in sac.grasp_target.parameters():
            p.add_(0.5 * torch.randn_like(p))
    _, td = grasp_loss(sac, b)
    with torch.no_grad():
        best = sac.grasp(b.next_obs).argmax(-1)
        q_next = sac.grasp_target(b.next_obs)[torch.arange(len(best)), best]
        target = b.reward + sac.cfg.gamma * (1 - b.done) * q_next
        idx = (torch.sign(b.action[:, -1]) + 1).long()
        taken = sac.grasp(b.obs)[torch.arange(len(idx)), idx]
    torch.testing.assert_close(td, (taken - target).square().mean())

    for _ in range(300):
        sac.update([sampler.sample()], bc_only=True)
    obs = torch.randn(500, OBS)
    with torch.no_grad():
        acts = sac.policy(obs)
    assert acts.shape == (500, ACT)
    assert set(acts[:, -1].tolist()) <= set(GRIPPER_COMMANDS)
    want = torch.where(obs[:, 0] > 0, 1.0, -1.0)
    assert float((acts[:, -1] == want).float().mean()) > 0.85  # 0.95 measured; chance 1/3
    a = sac.policy.act(obs[0].numpy(), deterministic=False)
    assert a.shape == (ACT,) and a[-1] in GRIPPER_COMMANDS


def test_a_grasp_critic_updates_online_and_survives_a_state_dict_round_trip():
    torch.manual_seed(0)
    cfg = SACConfig(gripper_critic=True, hidden=(32, 32))
    sac = SAC(OBS, ACT, cfg)
    before = _params(sac.grasp)
    stats = sac.update(_gripper_sampler().sample)
    assert (
        math.isfinite(stats.grasp_loss)
        and "grasp_loss" not in SAC(OBS, ACT).update(_sampler().sample).to_dict()
    )
    assert any(not torch.equal(a, b) for a, b in zip(before, sac.grasp.parameters(), strict=True))
    copy_ = SAC(OBS, ACT, cfg)
    copy_.load_state_dicts(sac.state_dicts())
    x = torch.randn(8, OBS)
    with torch.no_grad():
        torch.testing.assert_close(copy_.policy(x), sac.policy(x))
        torch.testing.assert_close(copy_.grasp_target(x), sac.grasp_target(x))
    assert (
        copy_.grasp_opt.state_dict()["state"].keys() == sac.grasp_opt.state_dict()["state"].keys()
    )


def test_the_grasp_penalty_costs_the_commands_that_change_the_grippers_state():
    """gym-hil's rule read off the observation: close while open, open while closed (shut or
    on an object), and a command against the fingers' motion; "hold" costs nothing. The
    grasp critic's target carries the penalty, the arm critics' does not."""
    from learners.grasp import grasp_loss, gripper_changes
    from learners.sac import td_target
    from robot_io.tasks import get_task

    spec = get_task("stack")
    sl = spec.obs_slices()
    changes = gripper_changes(spec.gripper, sl)
    obs = torch.zeros(9, spec.obs_dim)
    # open x3, on a cube x2, shut, closing x2, opening
    gaps = [0.079, 0.079, 0.079, 0.040, 0.040, 0.002, 0.060, 0.060, 0.060]
    for i, g in enumerate(gaps):
        obs[i, sl["robot0_gripper_qpos"]] = torch.tensor([g / 2, -g / 2])
    obs[6:8, sl["robot0_gripper_qvel"]] = torch.tensor([-0.03, 0.03])
    obs[8, sl["robot0_gripper_qvel"]] = torch.tensor([0.03, -0.03])
    idx = torch.tensor([2, 0, 1, 0, 2, 0, 0, 2, 2])  # close, open, hold, open, close, open, ...
    want = [True, False, False, True, False, True, True, False, True]
    assert changes(obs, idx).tolist() == want

    n = len(idx)
    batch = Batch(obs=obs, action=torch.cat([torch.zeros(n, spec.action_dim - 1),
                                             (idx - 1).float().unsqueeze(1)], 1),
                  reward=torch.zeros(n), next_obs=obs, done=torch.ones(n),
                  is_intervention=torch.zeros(n), num_offline=0)  # fmt: skip
    cfg = dict(gripper_critic=True, hidden=(16, 16))
    with pytest.raises(ValueError, match="grasp_penalty needs"):
        SAC(spec.obs_dim, spec.action_dim, SACConfig(grasp_penalty=-0.05, **cfg))
    torch.manual_seed(0)
    plain = SAC(spec.obs_dim, spec.action_dim, SACConfig(**cfg))
    torch.manual_seed(0)
    pen = SAC(spec.obs_dim, spec.action_dim, SACConfig(grasp_penalty=-0.05, **cfg),
              gripper=(spec.gripper, sl))  # fmt: skip
    with torch.no_grad():
        q = pen.grasp(obs)[torch.arange(n), idx]
    _, td = grasp_loss(pen, batch)  # done rows: the target is the reward alone
    want = -0.05 * changes(obs, idx).float()
    torch.testing.assert_close(td, (q - want).square().mean())
    _, td_plain = grasp_loss(plain, batch)
    torch.testing.assert_close(td_plain, q.square().mean())
    with torch.no_grad():
        torch.testing.assert_close(
            td_target(pen, pen._arm(batch)), td_target(plain, plain._arm(batch))
        )
