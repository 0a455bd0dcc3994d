import numpy as np
import torch

from learners.checkpoint import (
    BestPolicy,
    export_actor,
    latest_checkpoint,
    load_actor,
    load_checkpoint,
    save_checkpoint,
)
from learners.learner import actor_bytes
from learners.networks import TanhGaussianActor
from learners.sac import SAC, SACConfig
from tests.learners.test_sac import ACT, OBS, _sampler


def _trained(seed=0, updates=5):
    torch.manual_seed(seed)
    sac = SAC(OBS, ACT, SACConfig())
    sampler = _sampler(seed)
    for _ in range(updates):
        sac.update(sampler.sample)
    return sac, sampler


def test_save_load_gives_identical_actions(tmp_path):
    sac, _ = _trained()
    path = save_checkpoint(tmp_path, "step_1", sac.state_dicts(), {"step": 1})
    assert {p.name for p in path.iterdir()} == {
        "actor.pt",
        "critic.pt",
        "train_state.pt",
        "meta.json",
    }
    fresh = SAC(OBS, ACT, SACConfig())
    fresh.load_state_dicts(load_checkpoint(latest_checkpoint(tmp_path)))
    obs = np.random.default_rng(0).normal(size=(10, OBS)).astype(np.float32)
    for o in obs:
        np.testing.assert_array_equal(sac.actor.act(o), fresh.actor.act(o))


def test_resume_keeps_temperature_and_optimizer_state(tmp_path):
    sac, sampler = _trained()
    save_checkpoint(tmp_path, "step_5", sac.state_dicts(), {"step": 5})
    resumed = SAC(OBS, ACT, SACConfig())
    resumed.load_state_dicts(load_checkpoint(tmp_path / "step_5"))
    assert float(resumed.log_alpha.detach()) == float(sac.log_alpha.detach())
    assert resumed.num_updates == sac.num_updates
    # Same batch, same RNG: one more update gives bit-identical parameters only if the Adam
    # moments and step counts were restored exactly.
    batch = [sampler.sample()]
    batch_copy = [type(batch[0])(*(x.clone() if torch.is_tensor(x) else x for x in batch[0]))]
    torch.manual_seed(42)
    sac.update(batch)
    torch.manual_seed(42)
    resumed.update(batch_copy)
    for a, b in zip(sac.critic.parameters(), resumed.critic.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    for a, b in zip(sac.actor.parameters(), resumed.actor.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert float(resumed.log_alpha.detach()) == float(sac.log_alpha.detach())


def test_rewriting_a_checkpoint_is_atomic_and_leaves_no_temp_dirs(tmp_path):
    sac, _ = _trained()
    save_checkpoint(tmp_path, "step_1", sac.state_dicts(), {"step": 1})
    save_checkpoint(tmp_path, "step_1", sac.state_dicts(), {"step": 2})
    assert load_checkpoint(tmp_path / "step_1", parts=())["meta"]["step"] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["latest", "step_1"]


def test_exported_actor_alone_reproduces_actions(tmp_path):
    sac, _ = _trained()
    export_actor(sac.actor, tmp_path / "policy", {"task": {"name": "x"}})
    assert {p.name for p in (tmp_path / "policy").iterdir()} == {"actor.safetensors", "policy.json"}
    actor, meta = load_actor(tmp_path / "policy")
    assert meta["task"]["name"] == "x"
    o = np.ones(OBS, np.float32)
    np.testing.assert_array_equal(actor.act(o), sac.actor.act(o))


def test_exported_actor_carries_its_observation_standardisation(tmp_path):
    from learners.networks import obs_stats, set_obs_norm

    sac, _ = _trained()
    rng = np.random.default_rng(0)
    demo_obs = rng.normal(3.0, 0.5, (200, OBS)).astype(np.float32)
    demo_obs[:, 0] = 1.0  # a constant feature: its scale is floored, not zero
    loc, scale = obs_stats(demo_obs)
    assert abs(float(scale[0]) - 0.01) < 1e-6
    assert torch.allclose(loc[1:], torch.full((OBS - 1,), 3.0), atol=0.1)
    o = demo_obs[0]
    before = sac.actor.act(o)
    set_obs_norm(sac.networks(), loc, scale)
    assert not np.array_equal(sac.actor.act(o), before)  # the actor sees standardised input
    for net in (sac.critic, sac.critic_target):
        assert torch.equal(net.obs_norm.loc, loc) and torch.equal(net.obs_norm.scale, scale)
    export_actor(sac.actor, tmp_path / "policy", {})
    actor, _ = load_actor(tmp_path / "policy")  # acts on raw observations, as deployed
    np.testing.assert_array_equal(actor.act(o), sac.actor.act(o))
    # an actor exported before the standardisation existed loads as the identity
    old = {k: v for k, v in sac.actor.state_dict().items() if "obs_norm" not in k}
    fresh = TanhGaussianActor(OBS, ACT)
    fresh.load_state_dict(old)
    assert torch.equal(fresh.obs_norm.loc, torch.zeros(OBS))
    assert torch.equal(fresh.obs_norm.scale, torch.ones(OBS))


def test_best_policy_keeps_the_best_evaluation_and_replaces_it_atomically(tmp_path):
    torch.manual_seed(0)
    actors = [TanhGaussianActor(OBS, ACT, (16, 16)) for _ in range(4)]
    best = BestPolicy(tmp_path)
    offers = [  # (success, mean length) -> exported?
        ((0.5, 40.0), True),
        ((0.4, 20.0), False),  # lower success
        ((0.5, 40.0), False),  # a tie is not better
        ((0.5, 30.0), True),  # same success, shorter episodes
    ]
    for step, (((rate, length), exported), actor) in enumerate(zip(offers, actors, strict=True)):
        row = {"step": step, "success_rate": rate, "mean_length": length, "episodes": 10}
        assert best.offer(row, {"task": "t"}, actor=actor) is exported
    loaded, meta = load_actor(tmp_path / "policy_best")
    assert meta["selected_by"]["step"] == 3 and meta["selected_by"]["mean_length"] == 30.0
    obs = torch.randn(5, OBS)
    assert torch.equal(loaded(obs), actors[3](obs))
    # from safetensors bytes (what the learner process keeps per published version)
    row = {"step": 9, "success_rate": 0.9, "mean_length": 30.0, "episodes": 10}
    meta = {"task": "t", "actor": actors[1].config()}
    assert best.offer(row, meta, weights=actor_bytes(actors[1]))
    loaded, _ = load_actor(tmp_path / "policy_best")
    assert torch.equal(loaded(obs), actors[1](obs))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy_best"]
    # a restart keeps the score: a policy worse than the exported one does not replace it
    again = BestPolicy(tmp_path)
    assert again.best["success_rate"] == 0.9
    worse = {"step": 10, "success_rate": 0.8, "mean_length": 20.0, "episodes": 10}
    assert not again.offer(worse, {"task": "t"}, actor=actors[0])


def test_only_the_newest_checkpoints_are_kept(tmp_path):
    sac, _ = _trained(updates=1)
    for step in range(1, 5):
        save_checkpoint(tmp_path, f"step_{step:08d}", sac.state_dicts(), {"step": step}, keep=2)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["latest", "step_00000003", "step_00000004"]
    assert latest_checkpoint(tmp_path).name == "step_00000004"
