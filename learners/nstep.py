"""n-step returns over streams of transitions, folded before they reach a replay buffer.

A one-step transition ``(s_t, a_t, r_t, s_t+1)`` becomes ``(s_t, a_t, sum_k gamma^k r_t+k,
s_t+m)`` with ``m = n`` steps, fewer where the episode ends first; the buffer keeps ``m`` so
the TD target bootstraps with ``gamma^m`` (Sutton & Barto 2018, 7.1; Rainbow, D4PG and
DrQ-v2 fold their replay this way, with n = 3). A sparse success reward then reaches the
start of a task n times sooner in TD steps, at the price of the bias of the data's own
actions over the n - 1 later steps (off-policy n-step returns are not corrected here, as in
those agents).

Streams are kept per source (an actor of the job): rows of one episode arrive in order,
possibly over several batches, and the last ``n - 1`` rows of an open episode wait for the
rows that complete their windows. An episode closes at a terminal row (``done``) or when
its source starts another episode (a horizon cut: its rows are folded over what is left and
bootstrap from the last next observation); :meth:`NStepReturns.close` closes one where its
stream broke (lost transitions), so that no window spans a gap, and
:meth:`NStepReturns.flush` every open episode.
"""

from __future__ import annotations

import numpy as np

from robot_io.transitions import Transitions


def fold(tr: Transitions, n: int, gamma: float, closed: bool) -> tuple[Transitions, np.ndarray]:
    """The n-step rows of one episode's consecutive transitions ``tr``, and each row's step
    count. ``closed``: the episode ends with ``tr``'s last row (every row is folded, the last
    ones over fewer steps); otherwise only rows whose n-step window ``tr`` holds."""
    length = len(tr)
    count = length if closed else max(length - n + 1, 0)
    first = np.arange(count)
    end = np.minimum(first + n, length)  # exclusive
    steps = end - first
    reward = np.zeros(count, np.float32)
    for k in range(n):  # n is small (3-10): one vector op per offset
        live = k < steps
        reward[live] += np.float32(gamma**k) * tr.reward[first[live] + k]
    last = end - 1
    out = Transitions(
        obs=tr.obs[first], action=tr.action[first], reward=reward,
        next_obs=tr.next_obs[last], done=tr.done[last],
        is_intervention=tr.is_intervention[first], episode_index=tr.episode_index[first],
    )  # fmt: skip
    return out, steps.astype(np.float32)


class NStepReturns:
    """Folds each source's stream of transitions into n-step rows (module docstring).

    Args:
        n: steps per return (1: every row passes through as it is).
        gamma: the discount of the folded rewards (the learner's).
    """

    def __init__(self, n: int, gamma: float):
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        self.n, self.gamma = n, gamma
        self.pending: dict[int, Transitions] = {}
        """Per source, the rows of its open episode not yet folded (at most n - 1 once
        :meth:`add` returns)."""

    def add(self, tr: Transitions, source: int = 0) -> tuple[Transitions, np.ndarray]:
        """Fold ``tr`` (consecutive rows of ``source``, possibly spanning episodes): the rows
        now complete and their step counts."""
        if self.n == 1 or len(tr) == 0:
            return tr, np.ones(len(tr), np.float32)
        out: list[tuple[Transitions, np.ndarray]] = []
        ep = tr.episode_index
        cuts = np.flatnonzero((ep[1:] != ep[:-1]) | (tr.done[:-1] > 0)) + 1
        for lo, hi in zip(np.r_[0, cuts], np.r_[cuts, len(tr)], strict=True):
            part = tr[lo:hi]
            held = self.pending.pop(source, None)
            if held is not None and held.episode_index[0] != part.episode_index[0]:
                out.append(fold(held, self.n, self.gamma, closed=True))  # the horizon cut it
                held = None
            rows = part if held is None else Transitions.concat([held, part])
            closed = bool(rows.done[-1] > 0)
            out.append(fold(rows, self.n, self.gamma, closed))
            if not closed:
                self.pending[source] = rows[max(len(rows) - self.n + 1, 0) :]
        return _join(out, tr[:0])

    def close(self, source: int) -> tuple[Transitions, np.ndarray] | None:
        """Close ``source``'s open episode as if cut there (its stream broke: transitions
        were lost): its held rows, folded over what is there (None if none was held)."""
        held = self.pending.pop(source, None)
        return None if held is None else fold(held, self.n, self.gamma, closed=True)

    def flush(self) -> tuple[Transitions, np.ndarray] | None:
        """Close every open episode: its remaining rows, folded over what is left (None if
        none was open)."""
        out = [fold(rows, self.n, self.gamma, closed=True) for rows in self.pending.values()]
        self.pending.clear()
        return _join(out, None) if out else None

    def add_closed(self, tr: Transitions) -> tuple[Transitions, np.ndarray]:
        """Fold whole episodes (a demo dataset, an earlier job's log): every episode of
        ``tr`` ends within it. Rows of one episode must be consecutive."""
        rows, steps = self.add(tr, source=-1)
        if (held := self.pending.pop(-1, None)) is not None:
            last, last_steps = fold(held, self.n, self.gamma, closed=True)
            rows, steps = Transitions.concat([rows, last]), np.concatenate([steps, last_steps])
        return rows, steps


def _join(parts: list[tuple[Transitions, np.ndarray]], empty: Transitions | None):
    parts = [p for p in parts if len(p[0])] or parts[:1]
    if not parts:
        return empty, np.zeros(0, np.float32)
    if len(parts) == 1:
        return parts[0]
    return Transitions.concat([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
