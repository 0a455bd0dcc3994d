import numpy as np
import pytest
import torch

from learners.buffer import MixedSampler, ReplayBuffer
from robot_io.transitions import Transitions


def _fill(buf, start, n, obs_dim=3, act_dim=2, intervention=False):
    obs = np.arange(start, start + n, dtype=np.float32)[:, None].repeat(obs_dim, 1)
    buf.add_batch(
        Transitions(
            obs=obs,
            action=np.zeros((n, act_dim), np.float32),
            reward=np.arange(start, start + n, dtype=np.float32),
            next_obs=obs + 1,
            done=np.zeros(n, np.float32),
            is_intervention=np.full(n, intervention, np.float32),
            episode_index=np.zeros(n, np.int64),
        )
    )


def test_ring_pointer_overwrites_oldest():
    buf = ReplayBuffer(5, 3, 2)
    _fill(buf, 0, 3)
    assert len(buf) == 3 and buf.pos == 3 and not buf.full
    _fill(buf, 3, 4)  # wraps: 3, 4 at the end, 5, 6 at the start
    assert len(buf) == 5 and buf.full and buf.pos == 2
    assert sorted(buf.storage[:, 0].tolist()) == [2, 3, 4, 5, 6]
    _fill(buf, 100, 12)  # more than capacity: keeps the newest 5
    assert sorted(buf.storage[:, 0].tolist()) == [107, 108, 109, 110, 111]


def test_batch_fields_line_up():
    buf = ReplayBuffer(10, 3, 2)
    _fill(buf, 0, 10)
    b = buf.sample(64)
    assert b.obs.shape == (64, 3) and b.action.shape == (64, 2) and b.reward.shape == (64,)
    torch.testing.assert_close(b.next_obs, b.obs + 1)
    torch.testing.assert_close(b.reward, b.obs[:, 0])


def test_mixed_sampler_draws_the_configured_ratio():
    online, offline = ReplayBuffer(100, 3, 2), ReplayBuffer(100, 3, 2)
    _fill(online, 0, 50)
    _fill(offline, 1000, 50)
    s = MixedSampler(online, offline, batch_size=256, offline_ratio=0.5)
    b = s.sample()
    assert b.num_offline == 128
    assert (b.obs[:128, 0] >= 1000).all() and (b.obs[128:, 0] < 1000).all()
    s = MixedSampler(online, offline, batch_size=100, offline_ratio=0.25)
    assert s.sample().num_offline == 25


def test_mixed_sampler_falls_back_to_the_nonempty_buffer():
    online, offline = ReplayBuffer(100, 3, 2), ReplayBuffer(100, 3, 2)
    _fill(offline, 1000, 10)
    s = MixedSampler(online, offline, batch_size=32)
    b = s.sample()
    assert b.num_offline == 32 and (b.obs[:, 0] >= 1000).all()
    with pytest.raises(ValueError):
        MixedSampler(online, offline, offline_ratio=1.5)
    with pytest.raises(RuntimeError):
        MixedSampler(ReplayBuffer(4, 3, 2), ReplayBuffer(4, 3, 2)).sample()


def test_state_dict_round_trip():
    a, b = ReplayBuffer(8, 3, 2), ReplayBuffer(8, 3, 2)
    _fill(a, 0, 11)
    b.load_state_dict(a.state_dict())
    assert (b.pos, b.full) == (a.pos, a.full)
    torch.testing.assert_close(a.storage, b.storage)


def test_a_transition_batch_selects_rows_by_mask():
    buf = ReplayBuffer(10, 3, 2)
    _fill(buf, 0, 4)
    tr = Transitions(*(buf.storage[:4, :3].numpy(),) * 7)  # any columns of 4 rows
    part = tr[np.array([True, False, True, False])]
    assert len(part) == 2 and part.obs[:, 0].tolist() == [0.0, 2.0]
