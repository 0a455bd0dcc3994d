"""Learner speed: SAC gradient updates per second on one CPU thread, side by side with
stable-baselines3's ``SAC.train()`` and LeRobot 0.6's SAC update at the same sizes
(batch 256, [256, 256], 2 critics, obs 60, action 7). Each update includes drawing its batch.
hilserve's rows use its hand-written gradients (learners/grads.py, the default) and, beside
them, autograd (``explicit_grads=False``).

    .venv/bin/python -m benchmarks.learner_speed [--rounds 5] [--seconds 2]
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from benchmarks.common import print_table, random_transitions, side_by_side
from benchmarks.peers import lerobot_sac_update, sb3_sac_train
from learners.buffer import MixedSampler, ReplayBuffer
from learners.sac import SAC, SACConfig

OBS, ACT, BATCH, HIDDEN = 60, 7, 256, (256, 256)


def hilserve_update(**cfg) -> callable:
    """One hilserve SAC update (UTD 1: critic, actor, temperature, Polyak) with its batch
    drawn 50/50 from an online and an offline buffer of 10,000 random transitions each."""
    torch.manual_seed(0)
    sac = SAC(OBS, ACT, SACConfig(hidden=HIDDEN, batch_size=BATCH, **cfg))
    rng = np.random.default_rng(0)
    bufs = []
    for seed in (0, 1):
        buf = ReplayBuffer(100_000, OBS, ACT, seed=seed)
        buf.add_batch(random_transitions(10_000, OBS, ACT, rng))
        bufs.append(buf)
    sampler = MixedSampler(bufs[0], bufs[1], BATCH)
    # Like the trainer: metrics (gradient norms, floats) only on logged steps.
    return lambda: sac.update(sampler.sample, metrics=False)


def matmul_floor() -> callable:
    """The ceiling: the matrix products and ReLUs of one UTD-1 update (no clipped-min,
    losses, tanh-Gaussian maths, optimizer or Polyak step), in the update's own order and
    shapes - what an update would cost if everything else were free."""
    e, b, h, o = 2, BATCH, HIDDEN[0], OBS
    i = o + ACT
    r = torch.randn
    w0, w1, w2 = r(e, i, h), r(e, h, h), r(e, h, 1)  # critic ensemble
    t0, t1, t2 = r(e, i, h), r(e, h, h), r(e, h, 1)  # its target
    a0, a1, a2 = r(h, o), r(h, h), r(2 * ACT, h)  # actor (nn.Linear layout)
    obs, next_obs, x = r(b, o), r(b, o), r(b, i)
    relu_bwd = torch.ops.aten.threshold_backward

    xe = x.expand(e, *x.shape)  # the members share the input, as in CriticEnsemble

    def critic(x, w0, w1, w2):
        h1 = torch.bmm(x, w0).relu_()
        h2 = torch.bmm(h1, w1).relu_()
        return h1, h2, torch.bmm(h2, w2)

    def actor(o):
        h1 = torch.mm(o, a0.t()).relu_()
        h2 = torch.mm(h1, a1.t()).relu_()
        return h1, h2, torch.mm(h2, a2.t())

    def update():
        # critic step: target actions, target Q, Q, backward with weight gradients
        actor(next_obs)
        critic(xe, t0, t1, t2)
        h1, h2, q = critic(xe, w0, w1, w2)
        g = torch.randn_like(q)
        torch.bmm(h2.mT, g)
        gz2 = relu_bwd(g * w2.mT, h2, 0)
        torch.bmm(h1.mT, gz2)
        gz1 = relu_bwd(torch.bmm(gz2, w1.mT), h1, 0)
        torch.bmm(xe.mT, gz1)
        # actor step: actions, Q through detached critics back to the action, actor backward
        ah1, ah2, out = actor(obs)
        h1, h2, q = critic(xe, w0, w1, w2)
        gz2 = relu_bwd(g * w2.mT, h2, 0)
        gz1 = relu_bwd(torch.bmm(gz2, w1.mT), h1, 0)
        torch.matmul(gz1, w0[:, o:].mT)
        go = torch.randn_like(out)
        torch.mm(go.t(), ah2)
        gz = relu_bwd(torch.mm(go, a2), ah2, 0)
        torch.mm(gz.t(), ah1)
        gz = relu_bwd(torch.mm(gz, a1), ah1, 0)
        torch.mm(gz.t(), obs)

    return update


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args()
    torch.set_num_threads(1)
    contenders = {
        "stable-baselines3 SAC.train": sb3_sac_train(OBS, ACT, HIDDEN, BATCH),
        "lerobot 0.6 SACAlgorithm.update": lerobot_sac_update(OBS, ACT, HIDDEN, 2, BATCH),
        "hilserve (no LayerNorm, = SB3 nets)": hilserve_update(layer_norm=False, bc_alpha=0.0),
        "hilserve (no LayerNorm), autograd": hilserve_update(
            layer_norm=False, bc_alpha=0.0, explicit_grads=False
        ),
        "hilserve default (LayerNorm, BC term)": hilserve_update(),
        "hilserve default, autograd": hilserve_update(explicit_grads=False),
        "hilserve bf16 (no LN)": hilserve_update(layer_norm=False, bc_alpha=0.0, precision="bf16"),
        "hilserve bf16 (no LN), autograd+autocast": hilserve_update(
            layer_norm=False, bc_alpha=0.0, precision="bf16", explicit_grads=False
        ),
        "hilserve default, bf16": hilserve_update(precision="bf16"),
        "hilserve default, bf16, autograd+autocast": hilserve_update(
            precision="bf16", explicit_grads=False
        ),
        "ceiling: the update's matmuls alone": matmul_floor(),
    }
    res = side_by_side(contenders, "stable-baselines3 SAC.train", args.rounds, args.seconds)
    print_table(
        "SAC updates/s, batch 256, [256,256], 2 critics, obs 60, act 7, 1 thread",
        res,
        "updates",
        "SB3",
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
