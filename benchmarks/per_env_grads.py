"""Per-env gradients of the traced actor-critics: the linear layers' outer-product rule
against ``torch.func``'s vmap of grad, side by side.

    .venv/bin/python -m benchmarks.per_env_grads [--envs 8] [--steps 20000]

1. One call of each on the policy's log-prob and the critic's value for ``--envs`` rows
   (Acrobot-v1's sizes, the study's 64x64 heads), interleaved rounds (`benchmarks.common`).
2. TD(lambda) actor-critic on Acrobot-v1 with ``--envs`` envs for ``--steps`` env steps,
   once per path, alternating, twice each: env steps per second of the whole loop.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from benchmarks.common import machine, side_by_side


def calls(n_envs: int, rounds: int) -> dict:
    from learners.onpolicy.heads import CategoricalHead, ValueHead
    from learners.onpolicy.traces import _vmap_grads, per_env_grads

    torch.manual_seed(0)
    policy, critic = CategoricalHead(6, 3, (64, 64)), ValueHead(6, (64, 64))
    obs, actions = torch.randn(n_envs, 6), torch.randint(0, 3, (n_envs,))

    def both(fn):
        return lambda: (fn(policy, "log_prob_entropy", obs, actions, out=0),
                        fn(critic, "forward", obs))  # fmt: skip

    return side_by_side({"vmap": both(_vmap_grads), "linear rule": both(per_env_grads)},
                        "vmap", rounds=rounds)  # fmt: skip


def loops(n_envs: int, steps: int) -> dict:
    import learners.onpolicy.traces as T
    from benchmarks.onpolicy import method_config
    from learners.onpolicy.train import train

    cfg = method_config("td(lambda) actor-critic", "Acrobot-v1").model_copy(
        update={"n_envs": n_envs}
    )
    rule = T.per_env_grads
    out: dict[str, list[float]] = {"vmap": [], "linear rule": []}
    try:
        for _ in range(2):
            for name, fn in (("vmap", T._vmap_grads), ("linear rule", rule)):
                T.per_env_grads = fn
                t = time.perf_counter()
                train(cfg, "Acrobot-v1", steps, seed=0, eval_every=0, final_episodes=1)
                out[name].append(steps / (time.perf_counter() - t))
    finally:
        T.per_env_grads = rule
    return {k: {"env_steps_per_s": v, "ratio": sum(v) / sum(out["vmap"])} for k, v in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--envs", type=int, default=8)
    ap.add_argument("--steps", type=int, default=20_000)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(machine())
    print(json.dumps({"calls": calls(args.envs, args.rounds),
                      "td(lambda) on Acrobot-v1": loops(args.envs, args.steps)}, indent=2))  # fmt: skip


if __name__ == "__main__":
    main()
