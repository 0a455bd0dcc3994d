"""Evaluation of an on-policy policy on a gymnasium task: the greedy (argmax / tanh of the
mean) and the sampled policy, each on the same fixed seeds (``EVAL_SEED_BASE`` up, disjoint
from training's), several episodes stepped side by side with one batched forward per step."""

from __future__ import annotations

import numpy as np
import torch

from learners.onpolicy.envs import make_env
from learners.onpolicy.heads import PolicyHead
from robot_io.tasks import EVAL_SEED_BASE


def episode_returns(
    policy: PolicyHead,
    env_id: str,
    episodes: int,
    deterministic: bool,
    seed_base: int = EVAL_SEED_BASE,
    width: int = 16,
) -> tuple[np.ndarray, np.ndarray]:
    """(returns, lengths) of ``episodes`` episodes, episode k on seed ``seed_base + k``, up to
    ``width`` at a time. The sampled policy draws from a torch generator seeded by
    ``seed_base`` (the caller's random state is left as it was)."""
    envs = [make_env(env_id) for _ in range(min(width, episodes))]
    obs = np.zeros((len(envs), *envs[0].observation_space.shape), np.float32)
    slot = [-1] * len(envs)
    rets, lens = np.zeros(episodes), np.zeros(episodes, np.int64)
    nxt = 0

    def start(i: int) -> None:
        nonlocal nxt
        slot[i] = -1
        if nxt < episodes:
            obs[i] = envs[i].reset(seed=seed_base + nxt)[0]
            slot[i], nxt = nxt, nxt + 1

    for i in range(len(envs)):
        start(i)
    with torch.random.fork_rng():
        torch.manual_seed(seed_base)
        while active := [i for i in range(len(envs)) if slot[i] >= 0]:
            actions = policy.act(obs[active], deterministic)
            for j, i in enumerate(active):
                o, r, term, trunc, _ = envs[i].step(actions[j])
                rets[slot[i]] += r
                lens[slot[i]] += 1
                obs[i] = o
                if term or trunc:
                    start(i)
    for e in envs:
        e.close()
    return rets, lens


def evaluate(policy: PolicyHead, env_id: str, episodes: int, seed_base=EVAL_SEED_BASE) -> dict:
    """Mean and std of the return, greedy and sampled, over ``episodes`` fixed seeds."""
    out: dict = {"episodes": episodes}
    for name, det in (("greedy", True), ("sampled", False)):
        rets, lens = episode_returns(policy, env_id, episodes, det, seed_base)
        out[f"{name}_mean"] = float(rets.mean())
        out[f"{name}_std"] = float(rets.std())
        out[f"{name}_length"] = float(lens.mean())
    return out
