"""Returns, n-step targets and GAE(lambda): pure functions over time-major numpy arrays.

Every function takes arrays of shape ``(T, ...)`` (time first; any trailing shape, usually
``(T, n_envs)``) in the rollout buffer's convention:

- ``ends[t]``: the episode ended at step ``t`` (terminated or truncated): nothing after ``t``
  in the array belongs to it, so no sum or trace crosses it.
- ``next_values[t]``: what to bootstrap from after step ``t``: ``V(s_{t+1})`` inside an
  episode (at the rollout's last step, the value of the observation the next rollout starts
  from), ``V(final observation)`` when the episode was *truncated* (a time limit: the state
  still had a future), and ``0`` when it *terminated* (no future). The buffer builds it
  (:meth:`learners.onpolicy.rollout.RolloutBuffer.batch`), so here truncation and
  termination differ only in that value.

With ``next_values = 0`` everywhere these are the plain Monte Carlo returns.
"""

from __future__ import annotations

import numpy as np


def td_errors(rewards, values, next_values, gamma: float) -> np.ndarray:
    """One-step TD errors ``delta_t = r_t + gamma * next_values[t] - values[t]``: the TD(0)
    advantage estimate (Sutton & Barto 2018, eq. 6.5), the critic's error at each step."""
    return rewards + gamma * next_values - values


def discounted_returns(rewards, next_values, ends, gamma: float) -> np.ndarray:
    """Reward-to-go ("future return") ``G_t = r_t + gamma * G_{t+1}`` inside an episode; at an
    episode's end, or at the rollout's last step, ``G_t = r_t + gamma * next_values[t]``.

    REINFORCE's "future return" weighting (Williams 1992; Sutton & Barto 2018, section 13.3),
    and the Monte Carlo target of a learned baseline."""
    out = np.empty_like(rewards)
    g = next_values[-1]
    for t in reversed(range(len(rewards))):
        g = rewards[t] + gamma * np.where(ends[t], next_values[t], g)
        out[t] = g
    return out


def episode_returns(rewards, next_values, ends, gamma: float) -> np.ndarray:
    """Each step's *total* discounted return: ``G_0`` of the episode the step belongs to (from
    the first step of its segment in the array), the same for all its steps.

    REINFORCE's original "total return" weighting, ``sum_t grad log pi(a_t|s_t) * G_0``
    (Williams 1992): unbiased, with more variance than the reward-to-go."""
    rtg = discounted_returns(rewards, next_values, ends, gamma)
    out = np.empty_like(rtg)
    cur = rtg[0]
    for t in range(len(rtg)):
        if t > 0:
            cur = np.where(ends[t - 1], rtg[t], cur)
        out[t] = cur
    return out


def n_step_targets(rewards, next_values, ends, gamma: float, n: int) -> np.ndarray:
    """n-step TD targets ``sum_{k<m} gamma^k r_{t+k} + gamma^m next_values[t+m-1]`` with
    ``m = n``, cut short at the episode's end or the rollout's last step (A3C's targets, Mnih
    et al. 2016; Sutton & Barto 2018, eq. 7.1). ``n = 1`` is the TD(0) target; ``n >= T`` is
    :func:`discounted_returns`."""
    if n < 1:
        raise ValueError(f"n must be >= 1, not {n}")
    T = len(rewards)
    out = np.empty_like(rewards)
    for t in range(T):
        acc = np.zeros_like(rewards[t])
        disc = 1.0
        alive = np.ones(np.shape(rewards[t]), dtype=bool)
        for k in range(min(n, T - t)):
            i = t + k
            acc = acc + alive * disc * rewards[i]
            disc *= gamma
            stop = alive & (ends[i] | (k == n - 1) | (i == T - 1))
            acc = acc + stop * disc * next_values[i]
            alive = alive & ~stop
        out[t] = acc
    return out


def gae(rewards, values, next_values, ends, gamma: float, lam: float) -> np.ndarray:
    """Generalised advantage estimates (Schulman et al. 2016):
    ``A_t = delta_t + gamma * lam * A_{t+1}`` inside an episode, ``A_t = delta_t`` at its end
    (and ``A_{T-1} = delta_{T-1}`` at the rollout's last step, whose bootstrap is in
    ``next_values``). ``lam = 0``: the TD errors; ``lam = 1``: reward-to-go minus ``values``.
    The value targets are ``gae(...) + values`` (the lambda-returns)."""
    delta = td_errors(rewards, values, next_values, gamma)
    out = np.empty_like(delta)
    a = np.zeros_like(delta[0])
    for t in reversed(range(len(delta))):
        a = delta[t] + gamma * lam * np.where(ends[t], 0.0, a)
        out[t] = a
    return out


def explained_variance(pred, target) -> float:
    """``1 - Var(target - pred) / Var(target)``: 1 is a perfect critic, 0 no better than a
    constant, negative worse (SB3's ``explained_variance``); NaN when the target is constant."""
    var = float(np.var(target))
    return float("nan") if var == 0 else 1.0 - float(np.var(target - pred)) / var
