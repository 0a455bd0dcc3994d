import numpy as np
import torch

from learners.checkpoint import (
    export_actor,
    latest_checkpoint,
    load_actor,
    load_checkpoint,
    save_checkpoint,
)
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


def test_residual_actor_checkpoint_and_export_round_trip(tmp_path):
    torch.manual_seed(0)
    sac = SAC(OBS, ACT, SACConfig(residual_scale=0.3))
    sampler = _sampler()
    sac.update([sampler.sample()], bc_only=True)
    sac.start_residual()
    sac.update(sampler.sample)
    save_checkpoint(tmp_path, "s", sac.state_dicts(), {"step": 1})
    fresh = SAC(OBS, ACT, SACConfig(residual_scale=0.3))
    fresh.load_state_dicts(load_checkpoint(tmp_path / "s"))
    export_actor(sac.actor, tmp_path / "policy", {})
    exported, _ = load_actor(tmp_path / "policy")
    o = np.random.default_rng(1).normal(size=OBS).astype(np.float32)
    np.testing.assert_array_equal(fresh.actor.act(o), sac.actor.act(o))
    np.testing.assert_array_equal(exported.act(o), sac.actor.act(o))
