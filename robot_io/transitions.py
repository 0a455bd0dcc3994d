"""The one batch shape of transitions inside a process: :class:`Transitions`, numpy columns.

Demos loaded from a dataset, a batch decoded from the link
(:meth:`robot_io.messages.TransitionBatch.transitions`), the transitions of a job's MCAP log
and one step of the single-process trainer all take this shape, and a replay buffer takes
it whole (:meth:`learners.buffer.ReplayBuffer.add_batch`). On the wire it is
:class:`robot_io.messages.TransitionBatch`, the same columns as lists.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np


@dataclass
class Transitions:
    """Flat arrays of (s, a, r, s', done) with one row per transition.

    ``done`` is the terminal flag used for bootstrapping (success under termination), not the
    end of the episode: a transition cut by the horizon is not terminal. ``is_intervention``
    marks the steps a human chose (they go to both replay buffers). ``episode_index`` names
    each row's episode (for a log: one number per actor and episode).
    """

    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    done: np.ndarray
    is_intervention: np.ndarray
    episode_index: np.ndarray

    def __len__(self) -> int:
        return len(self.obs)

    @property
    def num_episodes(self) -> int:
        return len(np.unique(self.episode_index))

    def __getitem__(self, rows) -> Transitions:
        """The rows ``rows`` (a slice, indices or a boolean mask) of every column."""
        return Transitions(*(getattr(self, f.name)[rows] for f in fields(self)))

    @classmethod
    def concat(cls, parts: list[Transitions]) -> Transitions:
        return cls(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)))

    @classmethod
    def one(
        cls, obs, action, reward: float, next_obs, done: bool, is_intervention: bool, episode: int
    ) -> Transitions:
        """A single transition (the single-process trainer's step)."""
        f32 = np.float32
        return cls(
            obs=np.asarray(obs, f32)[None], action=np.asarray(action, f32)[None],
            reward=np.array([reward], f32), next_obs=np.asarray(next_obs, f32)[None],
            done=np.array([done], f32), is_intervention=np.array([is_intervention], f32),
            episode_index=np.array([episode], np.int64),
        )  # fmt: skip
