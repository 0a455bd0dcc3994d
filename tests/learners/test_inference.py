"""The actor process's numpy policy (learners.inference) against the torch modules."""

import numpy as np
import pytest
import torch

from learners.inference import NumpyActor, fast_policy, supports
from learners.networks import TanhGaussianActor, set_obs_norm

OBS, ACT = 60, 7


def _actor(layer_norm: bool, seed: int = 0) -> TanhGaussianActor:
    torch.manual_seed(seed)
    actor = TanhGaussianActor(OBS, ACT, (256, 256), layer_norm).eval()
    with torch.no_grad():  # weights well away from init, so tanh and LayerNorm matter
        for p in actor.parameters():
            p.add_(0.3 * torch.randn_like(p))
    set_obs_norm([actor], torch.randn(OBS), torch.rand(OBS) + 0.1)
    return actor


# fp32 sums in another order (BLAS gemv against torch's addmm): actions agree to ~4e-5.
TOL = 1e-4


def _obs(n: int = 16) -> np.ndarray:
    return np.random.default_rng(1).normal(size=(n, OBS)).astype(np.float32)


@pytest.mark.parametrize("layer_norm", [False, True])
def test_deterministic_action_matches_torch(layer_norm):
    actor = _actor(layer_norm)
    fast = fast_policy(actor)
    assert isinstance(fast, NumpyActor)
    for o in _obs():
        a = fast.act(o, deterministic=True)
        assert a.dtype == np.float32 and a.shape == (ACT,)
        np.testing.assert_allclose(a, actor.act(o, deterministic=True), atol=TOL)


@pytest.mark.parametrize("layer_norm", [False, True])
def test_sample_is_the_tanh_gaussian_of_the_module(layer_norm):
    actor = _actor(layer_norm)
    fast = fast_policy(actor, np.random.default_rng(7))
    noise = np.random.default_rng(7)  # the same stream, to rebuild each sample
    for o in _obs():
        a = fast.act(o, deterministic=False)
        with torch.no_grad():
            mean, log_std = actor.dist_params(torch.as_tensor(o)[None])
        eps = noise.standard_normal(ACT, dtype=np.float32)
        want = torch.tanh(mean + log_std.exp() * torch.as_tensor(eps))[0].numpy()
        np.testing.assert_allclose(a, want, atol=TOL)


def test_a_fixed_explore_std_replaces_the_learned_one_in_samples_only():
    """``SACConfig.explore_std``: samples are tanh(mean + s * eps) at that s, whatever the
    actor's own std; the deterministic action is unchanged."""
    actor = _actor(False)
    fast = fast_policy(actor, np.random.default_rng(3), explore_std=0.05)
    noise = np.random.default_rng(3)
    spreads = []
    for o in _obs():
        a = fast.act(o, deterministic=False)
        with torch.no_grad():
            mean, log_std = actor.dist_params(torch.as_tensor(o)[None])
        eps = noise.standard_normal(ACT, dtype=np.float32)
        np.testing.assert_allclose(a, np.tanh(mean[0].numpy() + 0.05 * eps), atol=TOL)
        np.testing.assert_allclose(fast.act(o), actor.act(o, deterministic=True), atol=TOL)
        spreads.append(float(log_std.exp().mean()))
    assert min(spreads) > 0.1  # the actor's own std is not 0.05: the test tells them apart


def test_explore_std_without_a_numpy_form_is_refused():
    with pytest.raises(ValueError, match="explore_std"):
        fast_policy(_actor(False).double(), explore_std=0.1)


def test_views_follow_in_place_updates_of_the_module():
    actor, other = _actor(False, seed=0), _actor(False, seed=1)
    fast = fast_policy(actor)
    o = _obs(1)[0]
    before = fast.act(o)
    actor.load_state_dict(other.state_dict())  # in place, as an optimizer step
    assert not np.allclose(fast.act(o), before)
    np.testing.assert_allclose(fast.act(o), other.act(o), atol=TOL)


def test_other_modules_stay_torch():
    actor = _actor(False).double()
    assert not supports(actor)
    assert fast_policy(actor) is actor


def _weights(actor, version: int):
    from learners.learner import actor_bytes
    from robot_io.messages import PolicyWeights, decode, encode

    msg = PolicyWeights(
        seq=version, version=version, config=actor.config(), data=actor_bytes(actor)
    )
    return decode(PolicyWeights, encode(msg))  # as the actor receives it


def test_a_weight_swap_overwrites_the_running_module_and_its_numpy_form():
    from learners.inference import load_policy

    first, second = _actor(False, seed=0), _actor(False, seed=1)
    module = load_policy(_weights(first, 1))
    fast = fast_policy(module)
    o = _obs(1)[0]
    np.testing.assert_allclose(fast.act(o), first.act(o), atol=TOL)
    assert load_policy(_weights(second, 2), into=module) is module  # same shape: in place
    np.testing.assert_allclose(fast.act(o), second.act(o), atol=TOL)
    for k, v in module.state_dict().items():
        assert torch.equal(v, second.state_dict()[k]), k
    wider = TanhGaussianActor(OBS, ACT, (64, 64))
    assert load_policy(_weights(wider, 3), into=module) is not module  # another shape: new


def test_ppo_head_in_numpy_acts_samples_and_follows_updates_as_the_module():
    from learners.inference import NumpyGaussianHead
    from learners.onpolicy.heads import TanhGaussianHead

    torch.manual_seed(0)
    head = TanhGaussianHead(OBS, ACT, (64, 64), low=-0.5, high=1.0).eval()
    with torch.no_grad():  # off the init's 0.01 output gain, so the squash and bounds matter
        for p in head.parameters():
            p.add_(0.3 * torch.randn_like(p))
    fast = fast_policy(head, np.random.default_rng(3))
    assert isinstance(fast, NumpyGaussianHead)
    noise = np.random.default_rng(3)
    for o in _obs():
        np.testing.assert_allclose(fast.act(o, True), head.act(o, True), atol=TOL)
        u, a = fast.sample(o)
        eps = torch.as_tensor(noise.standard_normal(ACT, dtype=np.float32))
        with torch.no_grad():
            mean, log_std = head(torch.as_tensor(o)[None])
            np.testing.assert_allclose(u, (mean + log_std.exp() * eps)[0], atol=TOL)
        np.testing.assert_allclose(a, head.to_env(torch.as_tensor(u)), atol=TOL)
        assert (a >= -0.5).all() and (a <= 1.0).all()
    o = _obs(1)[0]
    with torch.no_grad():
        head.net[-1].bias.add_(1.0)  # in place, as an optimizer step
    np.testing.assert_allclose(fast.act(o, True), head.act(o, True), atol=TOL)


def test_a_hybrid_actor_in_numpy_acts_as_the_module_and_travels_as_weights():
    """SAC with a grasp critic acts through :class:`HybridActor`: the numpy form gives the
    module's arm action and greedy gripper command, and a weights message rebuilds it."""
    from learners.inference import NumpyHybridActor, load_policy
    from learners.networks import GraspCritic, HybridActor

    torch.manual_seed(0)
    grasp = GraspCritic(OBS, (64, 64), layer_norm=True)
    set_obs_norm([grasp], torch.randn(OBS), torch.rand(OBS) + 0.1)
    hybrid = HybridActor(_actor(True), grasp).eval()
    fast = fast_policy(hybrid, np.random.default_rng(2))
    assert isinstance(fast, NumpyHybridActor)
    seen = set()
    for o in _obs(64):
        a = fast.act(o, deterministic=True)
        assert a.dtype == np.float32 and a.shape == (ACT + 1,)
        np.testing.assert_allclose(a, hybrid.act(o, deterministic=True), atol=TOL)
        assert fast.act(o, deterministic=False)[-1] == a[-1]  # the gripper is greedy in both
        seen.add(float(a[-1]))
    assert len(seen) > 1  # the commands differ by state: the head is not constant
    module = load_policy(_weights(hybrid, 1))
    assert isinstance(module, HybridActor) and module.config() == hybrid.config()
    o = _obs(1)[0]
    np.testing.assert_allclose(module.act(o), hybrid.act(o), atol=TOL)


def test_an_actor_of_a_job_with_explore_std_explores_at_that_std(link):
    """The job's ``learner.explore_std`` reaches the actor process: once weights arrive, its
    training actions are tanh(mean + 0.1 * eps) from its own noise stream, and evaluation
    actions the greedy ones."""
    from learners.actor import Actor
    from learners.config import JobConfig
    from robot_io.link import Keys
    from robot_io.messages import encode

    job = JobConfig(seed=5, learner={"hidden": (32, 32), "explore_std": 0.1})
    actor = Actor(link(), Keys("explore"), job)
    module = actor.expected_policy()
    with torch.no_grad():
        for p in module.parameters():
            p.add_(0.3 * torch.randn_like(p))
    actor.slot.offer(encode(_weights(module, 1)))
    actor.maybe_swap()
    assert actor.version == 1
    noise = np.random.default_rng([5, 0, 1])  # the actor's noise stream
    obs = np.random.default_rng(2).normal(size=(8, module.obs_dim)).astype(np.float32)
    for o in obs:
        a = actor._act(o, deterministic=False)
        with torch.no_grad():
            mean, _ = module.dist_params(torch.as_tensor(o)[None])
        eps = noise.standard_normal(module.action_dim, dtype=np.float32)
        np.testing.assert_allclose(a, np.tanh(mean[0].numpy() + 0.1 * eps), atol=TOL)
        np.testing.assert_allclose(actor._act(o, True), module.act(o, True), atol=TOL)
