"""Replay buffers over preallocated storage, and the RLPD online/offline batch mixer.

A buffer takes :class:`robot_io.transitions.Transitions` (numpy columns) whole. Every field
of a transition lives in one row of a single float32 tensor, so drawing a batch
is one ``index_select`` per buffer written straight into a preallocated batch tensor; the
typed :class:`Batch` holds views into it.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from robot_io.transitions import Transitions


class Batch(NamedTuple):
    obs: Tensor
    action: Tensor
    reward: Tensor
    next_obs: Tensor
    done: Tensor
    is_intervention: Tensor
    num_offline: int  # rows [0, num_offline) came from the offline (demo) buffer


class _Layout:
    def __init__(self, obs_dim: int, action_dim: int):
        o, a = obs_dim, action_dim
        self.obs = slice(0, o)
        self.action = slice(o, o + a)
        self.reward = o + a
        self.next_obs = slice(o + a + 1, 2 * o + a + 1)
        self.done = 2 * o + a + 1
        self.is_intervention = 2 * o + a + 2
        self.width = 2 * o + a + 3

    def batch(self, rows: Tensor, num_offline: int) -> Batch:
        return Batch(
            rows[:, self.obs],
            rows[:, self.action],
            rows[:, self.reward],
            rows[:, self.next_obs],
            rows[:, self.done],
            rows[:, self.is_intervention],
            num_offline,
        )


class ReplayBuffer:
    """Fixed-capacity ring buffer of transitions.

    Args:
        capacity: maximum number of transitions; the oldest are overwritten.
        obs_dim: observation size.
        action_dim: action size.
        storage_device: where the transitions live.
        seed: seed of this buffer's sampling generator.
    """

    def __init__(
        self, capacity: int, obs_dim: int, action_dim: int, storage_device="cpu", seed: int = 0
    ):
        self.capacity = capacity
        self.layout = _Layout(obs_dim, action_dim)
        self.storage = torch.zeros(
            capacity, self.layout.width, dtype=torch.float32, device=storage_device
        )
        self.pos = 0
        self.full = False
        self.generator = torch.Generator(device=storage_device).manual_seed(seed)

    def __len__(self) -> int:
        return self.capacity if self.full else self.pos

    def add_batch(self, tr: Transitions) -> None:
        """Append transitions (a :class:`Transitions`; the oldest rows are overwritten once
        the buffer is full)."""
        n, L = len(tr), self.layout
        rows = np.empty((n, L.width), dtype=np.float32)
        rows[:, L.obs] = tr.obs
        rows[:, L.action] = tr.action
        rows[:, L.reward] = tr.reward
        rows[:, L.next_obs] = tr.next_obs
        rows[:, L.done] = tr.done
        rows[:, L.is_intervention] = tr.is_intervention
        t = torch.from_numpy(rows)
        if n > self.capacity:
            t, n = t[-self.capacity :], self.capacity
        end = self.pos + n
        if end <= self.capacity:
            self.storage[self.pos : end] = t
        else:
            first = self.capacity - self.pos
            self.storage[self.pos :] = t[:first]
            self.storage[: n - first] = t[first:]
        if end >= self.capacity:
            self.full = True
        self.pos = end % self.capacity

    def sample_into(self, out: Tensor) -> None:
        """Fill ``out`` (n, width) with uniformly drawn transitions."""
        idx = torch.randint(
            len(self), (len(out),), generator=self.generator, device=self.storage.device
        )
        torch.index_select(self.storage, 0, idx, out=out)

    def sample(self, batch_size: int) -> Batch:
        out = torch.empty(batch_size, self.layout.width, device=self.storage.device)
        self.sample_into(out)
        return self.layout.batch(out, 0)

    def state_dict(self) -> dict:
        return {"storage": self.storage[: len(self)].clone(), "pos": self.pos, "full": self.full}

    def load_state_dict(self, state: dict) -> None:
        n = len(state["storage"])
        self.storage[:n] = state["storage"]
        self.pos, self.full = state["pos"], state["full"]


class MixedSampler:
    """Draws each batch partly from an offline buffer (demos, interventions) and partly from
    the online buffer: RLPD's symmetric sampling (Ball et al. 2023) at ``offline_ratio=0.5``.

    The returned :class:`Batch` is a view into a preallocated tensor that the next call
    overwrites: use it before sampling again.

    Args:
        online: buffer of the agent's own transitions.
        offline: buffer of demonstrations and interventions.
        batch_size: rows per batch.
        offline_ratio: fraction of rows drawn from ``offline`` when both hold data.
        device: where batches are returned.
    """

    def __init__(
        self,
        online: ReplayBuffer,
        offline: ReplayBuffer,
        batch_size: int = 256,
        offline_ratio: float = 0.5,
        device="cpu",
    ):
        if not 0.0 <= offline_ratio <= 1.0:
            raise ValueError(f"offline_ratio must be in [0, 1], got {offline_ratio}")
        self.online, self.offline = online, offline
        self.batch_size, self.offline_ratio = batch_size, offline_ratio
        self.layout = online.layout
        self.device = torch.device(device)
        self._out = torch.empty(batch_size, self.layout.width, device=online.storage.device)
        self._idx = torch.empty(batch_size, dtype=torch.int64, device=online.storage.device)
        self._batches: dict[int, Batch] = {}  # views of _out, one per split

    def split(self) -> int:
        """How many rows of the next batch come from the offline buffer."""
        if len(self.offline) == 0:
            return 0
        if len(self.online) == 0:
            return self.batch_size
        return round(self.batch_size * self.offline_ratio)

    def sample(self) -> Batch:
        k = self.split()
        if k == 0 and len(self.online) == 0:
            raise RuntimeError("both buffers are empty")
        if k > 0:
            self.offline.sample_into(self._out[:k])
        if k < self.batch_size:
            self.online.sample_into(self._out[k:])
        rows = (
            self._out
            if self._out.device == self.device
            else self._out.to(self.device, non_blocking=True)
        )
        return self.layout.batch(rows, k)
