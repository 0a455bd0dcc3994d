"""stable-baselines3's PPO and A2C beside hilserve's, at matched settings: the peers of
``benchmarks.onpolicy``, and the side-by-side speed check of PPO's env steps per second.

    .venv/bin/python -m benchmarks.onpolicy_peers [--env CartPole-v1] [--steps 16384] [--rounds 3]

The speed check trains hilserve's PPO and SB3's PPO in turns, in one process on one thread
(a load change on this shared machine hits both alike), from the same settings (envs, steps
per rollout, minibatch, epochs, networks, learning-rate schedule), and reports each one's
env steps per second of training (collection and updates; no evaluation) and the median of
the per-round ratios.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

SB3_ALGOS = {"sb3 ppo": "ppo", "sb3 a2c": "a2c"}
"""The SB3 peers and the hilserve config each is matched to."""


def sb3_kwargs(cfg) -> dict:
    """SB3 keyword arguments matching a hilserve :class:`PPOConfig` or :class:`A2CConfig`:
    same rollout, discount, GAE, loss weights, clip, networks (separate 64x64 tanh policy and
    value nets, orthogonal init) and learning rate (linearly annealed where hilserve's is).
    What SB3 cannot match: one learning rate for both nets (hilserve's actor_lr is used) and
    a constant entropy coefficient (hilserve's starting one)."""
    from torch import nn

    lr = cfg.actor_lr
    kw = {
        "n_steps": cfg.n_steps, "gamma": cfg.gamma, "ent_coef": cfg.ent_coef,
        "vf_coef": cfg.vf_coef, "max_grad_norm": cfg.max_grad_norm or 1e9,
        "normalize_advantage": cfg.normalize_advantage,
        "learning_rate": (lambda p: lr * p) if cfg.anneal_lr else lr,
        "policy_kwargs": {"net_arch": {"pi": list(cfg.hidden), "vf": list(cfg.hidden)},
                          "activation_fn": {"tanh": nn.Tanh, "relu": nn.ReLU}[cfg.activation],
                          "ortho_init": cfg.ortho_init},
    }  # fmt: skip
    if cfg.algo == "ppo":
        kw.update(batch_size=cfg.n_envs * cfg.n_steps // cfg.minibatches, n_epochs=cfg.epochs,
                  gae_lambda=cfg.gae_lambda, clip_range=cfg.clip_range,
                  clip_range_vf=cfg.clip_range_vf, target_kl=cfg.target_kl)  # fmt: skip
    else:
        if cfg.advantage != "gae":
            raise ValueError("SB3's A2C has GAE advantages only")
        kw.update(gae_lambda=cfg.gae_lambda, use_rms_prop=cfg.optimizer == "rmsprop",
                  rms_prop_eps=1e-5)  # fmt: skip
    return kw


class SB3Policy:
    """An SB3 model behind the policy heads' ``act`` (for :mod:`learners.onpolicy.evaluate`)."""

    def __init__(self, model):
        self.model = model

    def act(self, obs, deterministic: bool = True):
        return self.model.predict(obs, deterministic=deterministic)[0]


def sb3_model(cfg, env_id: str, seed: int):
    """An SB3 PPO or A2C on ``cfg.n_envs`` envs of ``env_id`` (SB3's DummyVecEnv and
    Monitor), CPU, matched to ``cfg``."""
    from stable_baselines3 import A2C, PPO
    from stable_baselines3.common.env_util import make_vec_env

    env = make_vec_env(env_id, n_envs=cfg.n_envs, seed=seed)
    cls = PPO if cfg.algo == "ppo" else A2C
    return cls("MlpPolicy", env, seed=seed, device="cpu", verbose=0, **sb3_kwargs(cfg))


def sb3_train(cfg, env_id: str, steps: int, seed: int, eval_every: int, eval_episodes: int,
              final_episodes: int) -> dict:  # fmt: skip
    """Train the SB3 peer of ``cfg``; the summary of :func:`learners.onpolicy.train.train`'s
    shape (its evaluations on the same seeds, greedy and sampled)."""
    from stable_baselines3.common.callbacks import BaseCallback

    from learners.onpolicy.evaluate import evaluate

    torch.set_num_threads(1)
    model = sb3_model(cfg, env_id, seed)
    evals: list[dict] = []
    state = {"eval_s": 0.0, "episodes": 0, "next": eval_every or None}

    def run_eval(step: int, n: int) -> None:
        t = time.time()
        evals.append({"step": step, **evaluate(SB3Policy(model), env_id, n)})
        state["eval_s"] += time.time() - t

    class Evals(BaseCallback):
        def _on_step(self) -> bool:
            state["episodes"] += sum("episode" in i for i in self.locals["infos"])
            nxt = state["next"]
            if nxt is not None and self.num_timesteps >= nxt and self.num_timesteps < steps:
                run_eval(self.num_timesteps, eval_episodes)
                while state["next"] <= self.num_timesteps:
                    state["next"] += eval_every
            return True

    t0 = time.time()
    model.learn(steps, callback=Evals())
    train_s = time.time() - t0 - state["eval_s"]
    if final_episodes:
        run_eval(model.num_timesteps, final_episodes)
    return {
        "algo": f"sb3 {cfg.algo}", "env": env_id, "seed": seed, "env_steps": model.num_timesteps,
        "episodes": state["episodes"], "wall_s": time.time() - t0, "eval_s": state["eval_s"],
        "env_steps_per_s": model.num_timesteps / train_s,
        "final": evals[-1] if final_episodes else {}, "evals": evals,
    }  # fmt: skip


def speed(cfg, env_id: str = "CartPole-v1", steps: int = 16_384, rounds: int = 3) -> dict:
    """Env steps per second of training, hilserve's PPO (or A2C) and SB3's at ``cfg``'s
    settings, in turns in this process: median of each, and the median per-round ratio."""
    from learners.onpolicy.train import train

    torch.set_num_threads(1)
    rates: dict[str, list[float]] = {"hilserve": [], "sb3": []}
    for r in range(rounds):
        s = train(cfg, env_id, steps, seed=r, eval_every=0, final_episodes=0)
        rates["hilserve"].append(s["env_steps"] / (s["collect_s"] + s["update_s"]))
        model = sb3_model(cfg, env_id, seed=r)
        t = time.perf_counter()
        model.learn(steps)
        rates["sb3"].append(model.num_timesteps / (time.perf_counter() - t))
    ratios = [h / s for h, s in zip(rates["hilserve"], rates["sb3"], strict=True)]
    return {
        "env": env_id, "algo": cfg.algo, "steps_per_round": steps, "rounds": rounds,
        "hilserve_steps_per_s": statistics.median(rates["hilserve"]),
        "sb3_steps_per_s": statistics.median(rates["sb3"]),
        "ratio": statistics.median(ratios), "ratios": ratios, "per_round": rates,
        "settings": cfg.model_dump(mode="json"),
    }  # fmt: skip


def main() -> None:
    from benchmarks.common import machine
    from benchmarks.onpolicy import method_config

    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--env", default="CartPole-v1")
    ap.add_argument("--algo", default="ppo", choices=["ppo", "a2c"])
    ap.add_argument("--steps", type=int, default=16_384, help="env steps per run")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    cfg = method_config(args.algo, args.env)
    r = speed(cfg, args.env, args.steps, args.rounds)
    print(f"{args.algo} on {args.env}, {args.steps} env steps a run, {args.rounds} rounds "
          f"[{machine()}]\n  hilserve {r['hilserve_steps_per_s']:.0f} env steps/s, "
          f"sb3 {r['sb3_steps_per_s']:.0f}, ratio {r['ratio']:.2f} "
          f"(per round {', '.join(f'{x:.2f}' for x in r['ratios'])})")  # fmt: skip


if __name__ == "__main__":
    main()
