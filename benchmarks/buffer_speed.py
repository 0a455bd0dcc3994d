"""Buffer sampling: batches of 256 per second, side by side with LeRobot 0.6's
``ReplayBuffer.sample`` (state-only, obs 60, action 7, 50,000 stored transitions).

    .venv/bin/python -m benchmarks.buffer_speed [--rounds 5] [--seconds 2]
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from benchmarks.common import print_table, random_transitions, side_by_side
from benchmarks.peers import lerobot_buffer_sample
from learners.buffer import MixedSampler, ReplayBuffer

OBS, ACT, FILL, BATCH = 60, 7, 50_000, 256


def _filled(seed: int) -> ReplayBuffer:
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(100_000, OBS, ACT, seed=seed)
    buf.add_batch(random_transitions(FILL, OBS, ACT, rng, done_p=0.0))
    return buf


def per_field_index_select() -> callable:
    """The reference point of the issue: one ``index_select`` per field."""
    fields = [torch.randn(FILL, d) for d in (OBS, ACT, 1, OBS, 1)]

    def sample():
        idx = torch.randint(FILL, (BATCH,))
        return [f.index_select(0, idx) for f in fields]

    return sample


def lerobot_mixer_sample() -> callable:
    """LeRobot's own 50/50 online/offline batch: ``OnlineOfflineMixer.sample`` over two of its
    ``ReplayBuffer``s, the peer of :class:`MixedSampler`."""
    from lerobot.rl.data_sources.data_mixer import OnlineOfflineMixer

    from benchmarks.peers import _make_lerobot_buffer

    online = _make_lerobot_buffer(OBS, ACT, 100_000, FILL, seed=0)
    offline = _make_lerobot_buffer(OBS, ACT, 100_000, FILL, seed=1)
    mixer = OnlineOfflineMixer(online_buffer=online, offline_buffer=offline, online_ratio=0.5)
    return lambda: mixer.sample(BATCH)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    online, offline = _filled(0), _filled(1)
    mixed = MixedSampler(online, offline, BATCH)
    contenders = {
        "lerobot 0.6 ReplayBuffer.sample": lerobot_buffer_sample(OBS, ACT, 100_000, FILL, BATCH),
        "lerobot 0.6 OnlineOfflineMixer 50/50": lerobot_mixer_sample(),
        "index_select per field": per_field_index_select(),
        "hilserve ReplayBuffer.sample": lambda: online.sample(BATCH),
        "hilserve MixedSampler 50/50": mixed.sample,
    }
    res = side_by_side(contenders, "lerobot 0.6 ReplayBuffer.sample", args.rounds, args.seconds)
    print_table("Batches of 256 per second (obs 60, act 7, 50k stored)", res, "batches", "LeRobot")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
