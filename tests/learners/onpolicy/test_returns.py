"""Returns, n-step targets and GAE against trajectories worked by hand, and the rollout
buffer's bootstrap values (truncation vs termination)."""

from __future__ import annotations

import numpy as np
import pytest

from learners.onpolicy import returns as R
from learners.onpolicy.envs import final_observations
from learners.onpolicy.rollout import RolloutBuffer

# One env, four steps. The episode terminates at step 1; a new one starts at step 2 and is
# truncated at step 3 (time limit), where its final observation's value is 10. The value of
# the observation after the rollout (the reset one) is 7: it must not be bootstrapped from.
REWARDS = np.array([1.0, 2.0, 3.0, 4.0], np.float32)
VALUES = np.array([0.5, 1.0, 1.5, 2.0], np.float32)
TERMINATED = np.array([False, True, False, False])
TRUNCATED = np.array([False, False, False, True])
FINAL_VALUES = np.array([0.0, 0.0, 0.0, 10.0], np.float32)
LAST_VALUE = 7.0
ENDS = TERMINATED | TRUNCATED
# V(s1); 0 (terminated); V(s3); the final observation's value (truncated)
NEXT_VALUES = np.array([1.0, 0.0, 2.0, 10.0], np.float32)


def _buffer(columns: int = 1) -> RolloutBuffer:
    buf = RolloutBuffer(4, columns, obs_dim=3)
    for t in range(4):
        buf.add(np.zeros((columns, 3)), np.zeros(columns, np.int64), np.zeros(columns),
                np.full(columns, VALUES[t]), np.full(columns, REWARDS[t]),
                np.full(columns, TERMINATED[t]), np.full(columns, TRUNCATED[t]),
                np.full(columns, FINAL_VALUES[t]))  # fmt: skip
    return buf


def test_the_buffer_bootstraps_from_the_final_value_on_truncation_and_nothing_on_termination():
    nv = _buffer().next_values(np.array([LAST_VALUE]))
    np.testing.assert_allclose(nv[:, 0], NEXT_VALUES)
    batch = _buffer().batch(np.array([LAST_VALUE]))
    assert batch.ends[:, 0].tolist() == [False, True, False, True]
    assert batch.steps == 4


def test_the_buffer_bootstraps_the_rollouts_last_step_from_the_next_observation():
    buf = RolloutBuffer(2, 1, obs_dim=1)
    for v in (0.5, 0.25):
        buf.add(np.zeros((1, 1)), [0], [0.0], [v], [1.0], [False], [False])
    np.testing.assert_allclose(buf.next_values(np.array([3.0]))[:, 0], [0.25, 3.0])
    assert buf.full
    with pytest.raises(IndexError):
        buf.add(np.zeros((1, 1)), [0], [0.0], [0.0], [1.0], [False], [False])


def test_gae_matches_a_hand_computed_trajectory_with_a_termination_and_a_truncation():
    gamma, lam = 0.9, 0.8
    # delta_t = r_t + gamma * next_value_t - V(s_t)
    # d0 = 1 + 0.9 * 1.0 - 0.5 = 1.4;  d1 = 2 + 0 - 1.0 = 1.0 (terminated)
    # d2 = 3 + 0.9 * 2.0 - 1.5 = 3.3;  d3 = 4 + 0.9 * 10 - 2.0 = 11.0 (truncated: V(final))
    # A3 = 11.0; A2 = 3.3 + 0.72 * 11.0 = 11.22; A1 = 1.0 (episode end); A0 = 1.4 + 0.72 * 1.0
    expected = [2.12, 1.0, 11.22, 11.0]
    adv = R.gae(REWARDS, VALUES, NEXT_VALUES, ENDS, gamma, lam)
    np.testing.assert_allclose(adv, expected, rtol=1e-6)
    np.testing.assert_allclose(adv + VALUES, [2.62, 2.0, 12.72, 13.0], rtol=1e-6)
    # the same through the buffer, with two envs side by side
    b = _buffer(columns=2).batch(np.full(2, LAST_VALUE))
    adv2 = R.gae(b.rewards.numpy(), b.values.numpy(), b.next_values.numpy(), b.ends.numpy(),
                 gamma, lam)  # fmt: skip
    np.testing.assert_allclose(adv2, np.stack([expected, expected], 1), rtol=1e-6)


def test_gae_with_lambda_zero_is_the_td_error_and_with_lambda_one_the_return_less_the_value():
    td = R.td_errors(REWARDS, VALUES, NEXT_VALUES, 0.9)
    np.testing.assert_allclose(R.gae(REWARDS, VALUES, NEXT_VALUES, ENDS, 0.9, 0.0), td)
    rtg = R.discounted_returns(REWARDS, NEXT_VALUES, ENDS, 0.9)
    np.testing.assert_allclose(R.gae(REWARDS, VALUES, NEXT_VALUES, ENDS, 0.9, 1.0), rtg - VALUES,
                               rtol=1e-6)  # fmt: skip


def test_reward_to_go_and_total_return_by_hand():
    # G3 = 4 + 0.9 * 10 = 13 (truncated); G2 = 3 + 0.9 * 13 = 14.7
    # G1 = 2 (terminated); G0 = 1 + 0.9 * 2 = 2.8
    rtg = R.discounted_returns(REWARDS, NEXT_VALUES, ENDS, 0.9)
    np.testing.assert_allclose(rtg, [2.8, 2.0, 14.7, 13.0], rtol=1e-6)
    total = R.episode_returns(REWARDS, NEXT_VALUES, ENDS, 0.9)
    np.testing.assert_allclose(total, [2.8, 2.8, 14.7, 14.7], rtol=1e-6)
    # Monte Carlo (no bootstrap at all), gamma 1: the plain sums
    mc = R.discounted_returns(REWARDS, np.zeros(4), ENDS, 1.0)
    np.testing.assert_allclose(mc, [3.0, 2.0, 7.0, 4.0])


def test_n_step_targets_by_hand():
    # one episode that runs past the rollout: next_values are V(s_{t+1}), V = 5 after it
    r = np.array([1.0, 2.0, 3.0, 4.0])
    nv = np.array([20.0, 30.0, 40.0, 5.0])
    ends = np.zeros(4, bool)
    # t0: 1 + 0.5 * 2 + 0.25 * 30 = 9.5;  t1: 2 + 0.5 * 3 + 0.25 * 40 = 13.5
    # t2: 3 + 0.5 * 4 + 0.25 * 5 = 6.25 ; t3: 4 + 0.5 * 5 = 6.5 (cut at the rollout's end)
    np.testing.assert_allclose(R.n_step_targets(r, nv, ends, 0.5, 2), [9.5, 13.5, 6.25, 6.5])
    # cut at the episode's end: the hand trajectory above, n = 3
    # t0: 1 + 0.9 * 2 (terminated at 1) = 2.8; t2: 3 + 0.9 * 4 + 0.81 * 10 = 14.7
    np.testing.assert_allclose(R.n_step_targets(REWARDS, NEXT_VALUES, ENDS, 0.9, 3),
                               [2.8, 2.0, 14.7, 13.0], rtol=1e-6)  # fmt: skip


def test_n_step_targets_span_td0_to_the_full_return():
    rng = np.random.default_rng(0)
    r, nv = rng.normal(size=(6, 3)), rng.normal(size=(6, 3))
    ends = rng.random((6, 3)) < 0.3
    np.testing.assert_allclose(R.n_step_targets(r, nv, ends, 0.9, 1), r + 0.9 * nv)
    np.testing.assert_allclose(R.n_step_targets(r, nv, ends, 0.9, 6),
                               R.discounted_returns(r, nv, ends, 0.9))  # fmt: skip


def test_final_observations_are_those_of_the_truncated_envs():
    info = {"final_obs": np.array([None, np.ones(2), 2 * np.ones(2)], dtype=object)}
    out = final_observations(info, np.array([False, True, True]))
    np.testing.assert_allclose(out, [[1, 1], [2, 2]])


def test_explained_variance():
    y = np.array([1.0, 2.0, 3.0])
    assert R.explained_variance(y, y) == 1.0
    assert R.explained_variance(np.full(3, 2.0), y) == pytest.approx(0.0)
    assert np.isnan(R.explained_variance(y, np.ones(3)))
