"""n-step returns: the folded rows against a hand-computed episode, streams split over
batches and sources, and the TD target's gamma^m."""

import numpy as np
import pytest
import torch

from learners.buffer import MixedSampler, ReplayBuffer
from learners.nstep import NStepReturns, fold
from learners.sac import SAC, SACConfig, td_target
from robot_io.transitions import Transitions


def episode(rewards, done_last, ep=0, obs0=0.0):
    """One episode whose observation is its step number (from ``obs0``): s_t = t."""
    n = len(rewards)
    obs = (obs0 + np.arange(n, dtype=np.float32))[:, None]
    done = np.zeros(n, np.float32)
    done[-1] = float(done_last)
    return Transitions(
        obs=obs, action=obs.copy(), reward=np.asarray(rewards, np.float32), next_obs=obs + 1,
        done=done, is_intervention=(obs[:, 0] % 2 == 1).astype(np.float32),
        episode_index=np.full(n, ep, np.int64),
    )  # fmt: skip


def test_a_terminal_episode_folds_as_computed_by_hand():
    rows, steps = fold(episode([0.0, 0.0, 1.0], done_last=True), n=2, gamma=0.5, closed=True)
    # s0: 0 + 0.5 * 0 -> s2; s1: 0 + 0.5 * 1 -> s3 (terminal); s2: 1 -> s3 (terminal)
    np.testing.assert_allclose(rows.reward, [0.0, 0.5, 1.0])
    np.testing.assert_array_equal(rows.obs[:, 0], [0, 1, 2])
    np.testing.assert_array_equal(rows.next_obs[:, 0], [2, 3, 3])
    np.testing.assert_array_equal(rows.done, [0, 1, 1])
    np.testing.assert_array_equal(steps, [2, 2, 1])
    np.testing.assert_array_equal(rows.is_intervention, [0, 1, 0])  # the first step's


def test_an_open_episode_folds_only_complete_windows():
    rows, steps = fold(episode([1.0, 2.0, 3.0, 4.0], done_last=False), n=3, gamma=0.5,
                       closed=False)  # fmt: skip
    np.testing.assert_allclose(rows.reward, [1 + 1 + 0.75, 2 + 1.5 + 1])
    np.testing.assert_array_equal(rows.next_obs[:, 0], [3, 4])
    np.testing.assert_array_equal(steps, [3, 3])


@pytest.mark.parametrize("split", [[7], [1, 6], [2, 2, 3], [1] * 7])
def test_a_stream_split_over_batches_folds_as_the_whole(split):
    ep = episode([0, 0, 1, 0, 0, 2, 1], done_last=True)
    whole, whole_steps = fold(ep, n=3, gamma=0.9, closed=True)
    ns, got, got_steps, at = NStepReturns(3, 0.9), [], [], 0
    for k in split:
        rows, steps = ns.add(ep[at : at + k], source=4)
        got.append(rows)
        got_steps.append(steps)
        at += k
    rows, steps = Transitions.concat(got), np.concatenate(got_steps)
    np.testing.assert_allclose(rows.reward, whole.reward, rtol=1e-6)
    np.testing.assert_array_equal(rows.next_obs, whole.next_obs)
    np.testing.assert_array_equal(steps, whole_steps)
    assert ns.pending == {}  # the terminal row closed the episode


def test_sources_do_not_mix_and_a_horizon_cut_closes_the_held_rows():
    ns = NStepReturns(3, 1.0)
    a, b = episode([1] * 4, False, ep=0), episode([10] * 4, False, ep=0, obs0=100)
    ra, _ = ns.add(a, source=0)
    rb, _ = ns.add(b, source=1)  # the same episode number, another actor
    np.testing.assert_allclose(ra.reward, [3, 3])
    np.testing.assert_allclose(rb.reward, [30, 30])
    assert set(ns.pending) == {0, 1} and all(len(p) == 2 for p in ns.pending.values())
    # actor 0 starts episode 1 without a terminal row (the horizon): its 2 held rows fold
    # over what is left, bootstrapping from the episode's last next observation
    rows, steps = ns.add(episode([5], False, ep=1, obs0=50), source=0)
    np.testing.assert_allclose(rows.reward, [2, 1])
    np.testing.assert_array_equal(rows.next_obs[:, 0], [4, 4])
    np.testing.assert_array_equal(steps, [2, 1])
    np.testing.assert_array_equal(rows.done, [0, 0])
    flushed, steps = ns.flush()
    assert len(flushed) == 3 and ns.pending == {}  # actor 0's new row, actor 1's two
    assert ns.flush() is None


def test_whole_episodes_fold_every_row():
    eps = Transitions.concat([episode([0, 1], True, ep=0), episode([0, 0, 0], False, ep=1)])
    rows, steps = NStepReturns(5, 0.5).add_closed(eps)
    assert len(rows) == len(eps)
    np.testing.assert_array_equal(steps, [2, 1, 3, 2, 1])
    np.testing.assert_allclose(rows.reward, [0.5, 1, 0, 0, 0])


def test_one_step_passes_rows_through():
    ep = episode([0, 1], True)
    rows, steps = NStepReturns(1, 0.9).add(ep)
    assert rows is ep and (steps == 1).all()


def test_the_target_bootstraps_with_gamma_to_the_rows_steps():
    torch.manual_seed(0)
    buf = ReplayBuffer(64, 1, 1)
    ep = episode([0.0] * 9 + [1.0], done_last=True)
    buf.add_batch(*NStepReturns(3, 0.9).add_closed(ep))
    batch = MixedSampler(buf, ReplayBuffer(1, 1, 1), batch_size=32).sample()
    assert set(batch.steps.tolist()) == {1.0, 2.0, 3.0}
    torch.manual_seed(0)
    one = SAC(1, 1, SACConfig(hidden=(8,), gamma=0.9))
    torch.manual_seed(0)
    three = SAC(1, 1, SACConfig(hidden=(8,), gamma=0.9, n_step=3))
    torch.manual_seed(1)
    t1 = td_target(one, batch)
    torch.manual_seed(1)
    t3 = td_target(three, batch)
    q_next = (t1 - batch.reward) / (0.9 * (1 - batch.done)).clamp_min(1e-9)
    live = batch.done == 0
    torch.testing.assert_close(t3[live], (batch.reward + 0.9**batch.steps * q_next)[live])
    torch.testing.assert_close(t3[~live], batch.reward[~live])


def test_a_buffer_saved_before_the_step_column_loads():
    buf = ReplayBuffer(8, 1, 1)
    buf.add_batch(episode([0, 1, 2], False))
    old = {"storage": buf.storage[:3, :-1].clone(), "pos": 3, "full": False}
    again = ReplayBuffer(8, 1, 1)
    again.load_state_dict(old)
    torch.testing.assert_close(again.storage[:3], buf.storage[:3])


def test_a_broken_stream_is_not_folded_across_the_gap():
    ns = NStepReturns(3, 1.0)
    ns.add(episode([1, 1], False), source=2)  # two rows held, waiting for a third
    rows, steps = ns.close(2)  # transitions lost here
    np.testing.assert_allclose(rows.reward, [2, 1])
    np.testing.assert_array_equal(steps, [2, 1])
    np.testing.assert_array_equal(rows.next_obs[:, 0], [2, 2])
    assert ns.pending == {} and ns.close(2) is None
    rows, _ = ns.add(episode([5, 5, 5], False, obs0=10), source=2)  # after the gap
    np.testing.assert_array_equal(rows.obs[:, 0], [10])  # a window of its own rows only
