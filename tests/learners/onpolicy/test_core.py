"""The on-policy core's rollout: steps of several columns, gaps and terminations become the
segment ends and bootstrap values GAE needs."""

from __future__ import annotations

import numpy as np
import torch

from learners.onpolicy import RobotPPOConfig
from learners.onpolicy import returns as R
from learners.onpolicy.algos import PPO
from learners.onpolicy.core import Rollout


def rows(index, terminated=None, obs_dim=3, action_dim=2, seed=0):
    rng = np.random.default_rng(seed)
    n = len(index)
    return {
        "obs": rng.normal(size=(n, obs_dim)).astype(np.float32),
        "u": rng.normal(size=(n, action_dim)).astype(np.float32),
        "reward": rng.normal(size=n).astype(np.float32),
        "terminated": np.asarray(terminated if terminated is not None else [False] * n),
        "truncated": np.zeros(n, bool),
        "next_obs": rng.normal(size=(n, obs_dim)).astype(np.float32),
        "index": np.asarray(index),
    }


def test_columns_end_their_segments_at_gaps_terminations_and_their_last_step():
    r = Rollout()
    r.add(1, **rows([0, 1], terminated=[True, False], seed=1))
    r.add(0, **rows([4, 5], seed=2))
    r.add(0, **rows([7], seed=3))  # 6 was dropped: 5 ends a segment
    assert len(r) == 5
    c = r.columns()
    assert c["index"].tolist() == [4, 5, 7, 0, 1]  # column 0 first, each in its order
    assert c["ends"].tolist() == [False, True, True, True, True]


@torch.no_grad()
def test_the_batch_bootstraps_from_the_next_observation_and_not_past_a_termination():
    torch.manual_seed(0)
    algo = PPO(RobotPPOConfig(hidden=(8,)), 3, 2, False)
    r = Rollout()
    b0, b1 = rows([0, 1, 2], terminated=[False, True, False], seed=4), rows([0, 1], seed=5)
    r.add(0, **b0)
    r.add(1, **b1)
    batch = r.batch(algo)
    assert batch.obs.shape == (5, 1, 3) and batch.actions.shape == (5, 1, 2)
    next_obs = torch.from_numpy(np.concatenate([b0["next_obs"], b1["next_obs"]]))
    v_next = algo.value(next_obs)
    assert torch.allclose(batch.next_values[:, 0], v_next * torch.tensor([1.0, 0, 1, 1, 1]))
    obs = torch.from_numpy(np.concatenate([b0["obs"], b1["obs"]]))
    u = torch.from_numpy(np.concatenate([b0["u"], b1["u"]]))
    logp, _ = algo.policy.log_prob_entropy(obs, u)
    assert torch.allclose(batch.log_probs[:, 0], logp)
    # GAE of step 0 runs into step 1 (same episode), not past it (terminated), nor from
    # column 0's last step into column 1's first
    adv, _ = algo.targets(batch)
    v = algo.value(obs).numpy()
    rew, nv = batch.rewards[:, 0].numpy(), batch.next_values[:, 0].numpy()
    delta = R.td_errors(rew, v, nv, algo.cfg.gamma)
    lam = algo.cfg.gamma * algo.cfg.gae_lambda
    assert np.allclose(adv[1:3, 0], delta[1:3], atol=1e-6)
    assert np.allclose(adv[0, 0], delta[0] + lam * delta[1], atol=1e-6)
    assert np.allclose(adv[3, 0], delta[3] + lam * delta[4], atol=1e-6)


def test_a2c_trains_on_lift_in_one_process_through_the_same_core(tmp_path):
    from learners.config import JobConfig
    from learners.metrics import read_metrics
    from learners.trainer import train

    cfg = JobConfig(task="lift", steps=40, learner={"algo": "a2c", "n_steps": 10},
                    eval={"every": 0, "episodes": 0, "final_episodes": 1})  # fmt: skip
    summary = train(cfg, tmp_path, progress=False)
    rows = [r for r in read_metrics(tmp_path / "metrics.jsonl") if r["kind"] == "train"]
    assert [r["rollout"] for r in rows] == [10] * 4 and summary["algo"] == "a2c"
    assert all(r["minibatches"] == 1 and r["approx_kl"] > 0 for r in rows)  # one step each
    assert summary["final_eval"]["episodes"] == 1


def test_running_statistics_equal_those_of_everything_folded_in():
    from learners.onpolicy.core import RunningStats

    rng = np.random.default_rng(0)
    parts = [rng.normal(3.0, 2.0, size=(n, 4)) for n in (5, 50, 1, 200)]
    st = RunningStats(4)
    for p in parts:
        st.update(p)
    every = np.concatenate(parts)
    np.testing.assert_allclose(st.mean, every.mean(0), rtol=1e-5)
    np.testing.assert_allclose(st.var, every.var(0), rtol=1e-4)


def test_an_update_folds_its_rollout_into_the_observation_norm_the_next_version_acts_with(
    tmp_path,
):
    """The version that collected a rollout keeps its statistics through the update; the
    next one standardises by the rollout's, in torch and in the actor's numpy form alike."""
    from learners.config import JobConfig
    from learners.inference import NumpyGaussianHead
    from learners.onpolicy.core import OnPolicyCore

    cfg = JobConfig(task="lift", steps=64, learner={"algo": "ppo", "n_steps": 32, "epochs": 1,
                                                     "minibatches": 1, "hidden": [8]})  # fmt: skip
    core = OnPolicyCore(cfg, tmp_path, resume=False)
    head = core.algo.policy
    assert head.obs_norm.loc.abs().sum() == 0  # identity before any data
    d = core.spec.obs_dim
    r = rows(list(range(32)), obs_dim=d, action_dim=core.spec.action_dim)
    r["obs"] = (r["obs"] * 3 + 5).astype(np.float32)
    core.add(0, **r)
    assert core.update() is not None
    torch.testing.assert_close(head.obs_norm.loc, torch.from_numpy(r["obs"].mean(0)), atol=1e-3,
                               rtol=1e-3)  # fmt: skip
    torch.testing.assert_close(core.algo.critic.obs_norm.loc, head.obs_norm.loc)
    obs = r["obs"][3]
    fast = NumpyGaussianHead(head)
    np.testing.assert_allclose(fast.mean(obs), head.greedy(torch.from_numpy(obs)).detach(),
                               rtol=1e-4, atol=1e-5)  # fmt: skip


def test_behaviour_cloning_brings_the_policy_onto_the_demos_and_the_critic_onto_their_returns(
    tmp_path, lift_demos
):
    from learners.config import JobConfig
    from learners.onpolicy.core import OnPolicyCore, demo_returns, fitted_std

    cfg = JobConfig(task="lift", steps=64, datasets=[str(lift_demos)], seed=1,
                    learner={"algo": "ppo", "n_steps": 32, "bc_init_steps": 400,
                             "bc_init_lr": 1e-3})  # fmt: skip
    core = OnPolicyCore(cfg, tmp_path, resume=False)
    d, policy, critic = core.demos, core.algo.policy, core.algo.critic
    obs = torch.as_tensor(d.obs)
    target = torch.as_tensor(d.action).clamp(-1, 1)
    returns = torch.as_tensor(demo_returns(d.reward, d.done, d.episode_index, 0.99))

    def errors():
        with torch.no_grad():
            bc = (torch.tanh(policy.greedy(obs)) - target).pow(2).sum(-1).mean()
            return float(bc), float((critic(obs) - returns).pow(2).mean())

    assert not core.pretrained
    bc0, v0 = errors()
    logged = []
    core.pretrain(log=lambda i, s: logged.append(i))
    bc1, v1 = errors()
    assert core.pretrained and logged[-1] == 400
    assert bc1 < 0.5 * bc0 and v1 < 0.5 * v0, (bc0, bc1, v0, v1)
    # the std fitted to the demos' spread about the cloned mean, below the initial 1
    with torch.no_grad():
        fitted = fitted_std(policy.greedy(obs), target.float())
    torch.testing.assert_close(policy.log_std.detach().exp(), fitted)
    assert fitted.min() < 0.5 and fitted.max() <= 1.0, fitted
    # the demos' statistics standardise the observations from the start
    torch.testing.assert_close(policy.obs_norm.loc, obs.mean(0), atol=1e-4, rtol=1e-4)


def test_the_fitted_std_is_the_spread_of_the_pre_squash_actions_about_the_mean():
    from learners.onpolicy.core import fitted_std

    mean = torch.tensor([[0.2, -1.0, 0.0], [0.2, -1.0, 0.0]])
    u = mean + torch.tensor([[0.1, 0.3, 5.0], [-0.1, -0.3, -5.0]])
    got = fitted_std(mean, torch.tanh(u))
    # the third dim's actions saturate (tanh(+-5) clipped to +-0.995): kept at most 1
    torch.testing.assert_close(got, torch.tensor([0.1, 0.3, 1.0]))


def test_discounted_demo_returns_end_at_each_episode():
    from learners.onpolicy.core import demo_returns

    got = demo_returns([0, 1, 0, 0, 1], [0, 1, 0, 0, 0], [0, 0, 1, 1, 1], 0.5)
    np.testing.assert_allclose(got, [0.5, 1.0, 0.25, 0.5, 1.0])


def test_the_demo_bc_term_pulls_the_policy_onto_the_demos_with_a_decaying_weight(
    tmp_path, lift_demos
):
    from learners.config import JobConfig
    from learners.onpolicy.core import OnPolicyCore

    cfg = JobConfig(task="lift", steps=640, datasets=[str(lift_demos)], seed=1,
                    learner={"algo": "ppo", "n_steps": 32, "minibatches": 2, "epochs": 4,
                             "actor_lr": 3e-3, "demo_bc_coef": 10.0, "demo_bc_decay": 0.5})  # fmt: skip
    core = OnPolicyCore(cfg, tmp_path, resume=False)
    obs, target = core.demo_targets

    def error():
        with torch.no_grad():
            return float(core.bc_loss(obs, target))

    before, weights, nll = error(), [], []
    for k in range(3):  # rollouts of random steps: only the BC term points at the demos
        r = rows(list(range(32)), obs_dim=core.spec.obs_dim, action_dim=core.spec.action_dim,
                 seed=10 + k)  # fmt: skip
        core.add(0, **r)
        stats = core.update()
        weights.append(stats["demo_bc_weight"])
        nll.append(stats["demo_nll"])
    assert weights == [10.0, 5.0, 2.5]
    assert nll[2] < nll[0] - 1.0, nll  # the demos' likelihood rises
    assert error() < 0.5 * before, (before, error())  # and the mean action moves onto them
