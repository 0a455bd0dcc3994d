"""The rollout buffer of the on-policy family: preallocated, time-major, for vectorised envs.

One buffer serves every variant: PPO and A2C fill it with ``n_steps`` steps of ``n_envs``
envs; the episodic ones (REINFORCE, the per-episode Q actor-critic) with whole episodes of one
env, up to its capacity; the per-step ones (TD(lambda), Konda-Tsitsiklis) with one step.
Arrays are numpy (a step's write is a few microseconds; :mod:`learners.onpolicy.returns` works
on numpy); :meth:`RolloutBuffer.batch` hands out torch views of the filled part, no copy.

Truncation is kept apart from termination: a truncated step stores the value of the final
observation (gymnasium's ``final_obs``), which the returns bootstrap from; a terminated one
bootstraps from nothing (SB3's ``handle_timeout_termination``, Pardo et al. 2018).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor


class RolloutBatch(NamedTuple):
    """A filled rollout, time-major ``(T, n_envs, ...)``, as torch views of the buffer."""

    obs: Tensor
    """Observations the actions were taken in, float32 ``(T, N, obs_dim)``."""
    actions: Tensor
    """Actions as the policy drew them: int64 ``(T, N)`` indices (discrete) or float32
    ``(T, N, action_dim)`` pre-squash samples (tanh-Gaussian: the env got their tanh)."""
    log_probs: Tensor
    """log pi(a|s) under the policy that acted, ``(T, N)``."""
    values: Tensor
    """The critic's V(s) when acting, ``(T, N)`` (0 where the variant has no critic)."""
    rewards: Tensor
    """Rewards, ``(T, N)``."""
    ends: Tensor
    """The episode ended at this step (terminated or truncated), bool ``(T, N)``."""
    next_values: Tensor
    """The value to bootstrap from after each step (:mod:`learners.onpolicy.returns`):
    V(s_{t+1}); V(final obs) on truncation; 0 on termination, ``(T, N)``."""

    @property
    def steps(self) -> int:
        """Env steps in the batch (T x N)."""
        return self.rewards.numel()


class RolloutBuffer:
    """``capacity`` steps of ``n_envs`` envs over preallocated arrays.

    Args:
        capacity: steps per env it holds (a rollout's length, or the longest episodic batch).
        n_envs: parallel envs.
        obs_dim: observation size.
        action_dim: 0 for discrete actions (int64 indices), else the action size.
    """

    def __init__(self, capacity: int, n_envs: int, obs_dim: int, action_dim: int = 0):
        self.capacity, self.n_envs = capacity, n_envs
        shape = (capacity, n_envs)
        self.obs = np.zeros((*shape, obs_dim), np.float32)
        if action_dim:
            self.actions = np.zeros((*shape, action_dim), np.float32)
        else:
            self.actions = np.zeros(shape, np.int64)
        self.log_probs = np.zeros(shape, np.float32)
        self.values = np.zeros(shape, np.float32)
        self.rewards = np.zeros(shape, np.float32)
        self.terminated = np.zeros(shape, bool)
        self.truncated = np.zeros(shape, bool)
        self.final_values = np.zeros(shape, np.float32)
        self.pos = 0

    def __len__(self) -> int:
        return self.pos

    @property
    def full(self) -> bool:
        return self.pos == self.capacity

    def reset(self) -> None:
        self.pos = 0

    def add(
        self, obs, actions, log_probs, values, rewards, terminated, truncated, final_values=None
    ) -> None:
        """One step of every env (arrays with ``n_envs`` rows). ``final_values``: V of each
        truncated env's final observation (ignored elsewhere; None: no env truncated)."""
        if self.full:
            raise IndexError(f"rollout buffer full ({self.capacity} steps)")
        t = self.pos
        self.obs[t] = obs
        self.actions[t] = actions
        self.log_probs[t] = log_probs
        self.values[t] = values
        self.rewards[t] = rewards
        self.terminated[t] = terminated
        self.truncated[t] = truncated
        self.final_values[t] = 0.0 if final_values is None else final_values
        self.pos += 1

    def next_values(self, last_values) -> np.ndarray:
        """The bootstrap value after each stored step: the next step's value, ``last_values``
        (V of the observation after the last step) at the end, the final observation's value
        on truncation, 0 on termination (termination wins if an env reports both)."""
        T = self.pos
        nv = np.empty((T, self.n_envs), np.float32)
        nv[:-1] = self.values[1:T]
        nv[-1] = last_values
        nv = np.where(self.truncated[:T], self.final_values[:T], nv)
        return np.where(self.terminated[:T], 0.0, nv).astype(np.float32)

    def batch(self, last_values) -> RolloutBatch:
        """The filled part as a :class:`RolloutBatch` (torch views; ``next_values`` new)."""
        T = self.pos
        if T == 0:
            raise ValueError("empty rollout")
        f = torch.from_numpy
        return RolloutBatch(
            obs=f(self.obs[:T]),
            actions=f(self.actions[:T]),
            log_probs=f(self.log_probs[:T]),
            values=f(self.values[:T]),
            rewards=f(self.rewards[:T]),
            ends=f(self.terminated[:T] | self.truncated[:T]),
            next_values=f(self.next_values(last_values)),
        )
