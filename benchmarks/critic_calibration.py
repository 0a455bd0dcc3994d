"""Is the critic calibrated while demo-seeded SAC trains? Q against the discounted return
actually collected, on the greedy policy's episodes, on the stochastic training episodes and
on the demos, every few thousand env steps of one single-process run (the learner and the
loop of ``hilserve train``).

The question it answers (issue #8): on lift the greedy policy falls from 100% at 5k env
steps to 45-85% while its own training episodes keep succeeding; on stack it falls from the
cloned 45% to 15-20%. If the critic rates the failing greedy actions above the demos' own
(``Q(s, pi(s)) - Q(s, a_demo)`` > 0 on demo states, ``Q - G`` large on failing episodes), the
actor is following the critic's errors; if Q tracks the returns, the fault is elsewhere.

Per checkpoint, for each set of states: the mean of ``min_i Q_i(s, a) - G`` (G the
discounted return from that step: ``gamma ** (T - 1 - t)`` on a success at step T, 0 on a
failure, which bootstraps nothing past the horizon and so is a lower bound there), split by
the episode's outcome; on the demo states also the actor's advantage over the demos as the
critic sees it and the squared distance of the greedy action from the demonstrated one; on
the greedy episodes' states and the demo states, the squared distance of the greedy action
from the pre-trained (behaviour-cloned) actor's ("drift"), and the same on the states the
pre-trained actor's own greedy episodes visited at step 0 ("drift_start": fixed states,
near the demos, where the current policy's states may be far from them).

    .venv/bin/python -m benchmarks.critic_calibration --task lift --demos DEMOS \\
        --steps 15000 --every 2500 --episodes 10 --seed 0 --out runs/calib_lift

The training data are collected as ``hilserve train`` collects them
(``learners.trainer.training_policy``): the policy's own sample, or with ``--learner
'{"explore_std": S}'`` the greedy action's pre-squash mean plus Gaussian noise of std ``S``.

``--promote-successes`` adds each successful training episode to the offline (demo)
buffer, where the BC term and the demo half of each batch see it.

Each greedy episode that fails is counted at the furthest phase of the task's scripted
expert that its scene reached (stack: ``approach`` = cube A never held, ``lift``, ``carry``,
``lower`` = held over cube B and never set down).

Writes ``OUT/calibration.jsonl`` (one row per checkpoint), ``OUT/calibration.png`` and
prints a table.
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from pathlib import Path

import numpy as np
import torch

from demos.experts import make_expert
from learners.config import JobConfig
from learners.core import LearnerCore, load_demos
from learners.onpolicy.core import demo_returns
from learners.trainer import training_policy
from robot_io.tasks import EVAL_SEED_BASE, make_env, train_seed_base
from robot_io.transitions import Transitions


@torch.no_grad()
def q_min(core: LearnerCore, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
    o = torch.as_tensor(obs, dtype=torch.float32)
    a = torch.as_tensor(act, dtype=torch.float32)
    return core.algo.critic(o, a).min(0).values.numpy()


@torch.no_grad()
def greedy(actor: torch.nn.Module, obs: np.ndarray) -> np.ndarray:
    return actor(torch.as_tensor(obs, dtype=torch.float32)).numpy()


def bias(core, obs, act, g, success) -> dict:
    """Mean Q - G over all rows, the successful episodes' rows and the failed ones'."""
    q = q_min(core, obs, act)
    d = q - g
    out = {"n": len(d), "q": float(q.mean()), "g": float(g.mean()), "bias": float(d.mean())}
    for name, m in (("bias_success", success), ("bias_failure", ~success)):
        out[name] = float(d[m].mean()) if m.any() else None
    return out


def drift(core, prior: torch.nn.Module, obs: np.ndarray) -> float:
    """Mean squared distance of the greedy action from the pre-trained actor's on ``obs``."""
    return float(((greedy(core.algo.actor, obs) - greedy(prior, obs)) ** 2).mean())


def greedy_episodes(core, env, n: int, gamma: float, prior) -> tuple[dict, np.ndarray]:
    """The greedy policy on ``n`` evaluation seeds: its summary (with, per failed
    episode, the furthest phase of the task's scripted expert that the scene reached, e.g.
    stack's ``lower``: cube A held above cube B, never set down) and the states it visited."""
    expert = make_expert(env)
    obs_l, act_l, rew_l, ep_l, succ_l, wins, failed = [], [], [], [], [], 0, {}
    for k in range(n):
        obs = env.reset(seed=EVAL_SEED_BASE + k)
        start, furthest = len(obs_l), 0
        while True:
            a = core.actor.act(obs)
            r = env.step(a)
            obs_l.append(obs), act_l.append(a), rew_l.append(r.reward), ep_l.append(k)
            obs = r.obs
            phase = expert.phase_of(core.spec.split_obs(obs))
            furthest = max(furthest, expert.phases.index(phase))
            if r.terminated or r.truncated:
                succ_l += [bool(r.success)] * (len(obs_l) - start)
                wins += bool(r.success)
                if not r.success:
                    name = expert.phases[furthest]
                    failed[name] = failed.get(name, 0) + 1
                break
    obs, act = np.array(obs_l), np.array(act_l)
    g = demo_returns(rew_l, np.zeros(len(rew_l)), ep_l, gamma)
    out = {"success_rate": wins / n, "failed_at": failed,
           **bias(core, obs, act, g, np.array(succ_l))}  # fmt: skip
    return out | {"drift": drift(core, prior, obs)}, obs


def on_transitions(core, tr: Transitions, gamma: float) -> dict:
    g = demo_returns(tr.reward, tr.done, tr.episode_index, gamma)
    ends = np.r_[tr.episode_index[1:] != tr.episode_index[:-1], True]
    won = {e for e, r, end in zip(tr.episode_index, tr.reward, ends, strict=True) if end and r > 0}
    success = np.array([e in won for e in tr.episode_index])
    episodes = len(set(tr.episode_index))
    out = bias(core, tr.obs, tr.action, g, success)
    return out | {"episodes": episodes, "success_rate": len(won) / max(episodes, 1)}


def on_demos(core, demos: Transitions, gamma: float, prior) -> dict:
    out = on_transitions(core, demos, gamma)
    out["drift"] = drift(core, prior, demos.obs)
    pi = greedy(core.algo.actor, demos.obs)
    out["adv_pi_over_demo"] = float(
        (q_min(core, demos.obs, pi) - q_min(core, demos.obs, demos.action)).mean()
    )
    out["bc_mse"] = float(((pi - demos.action) ** 2).mean())
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="lift")
    p.add_argument("--demos", required=True, type=Path)
    p.add_argument("--steps", type=int, default=15_000)
    p.add_argument("--every", type=int, default=2_500)
    p.add_argument("--episodes", type=int, default=10, help="greedy episodes per checkpoint")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--learner", default="{}", help="JSON overrides of the SAC config")
    p.add_argument("--promote-successes", action="store_true",
                   help="successful training episodes join the demos' (offline) buffer")  # fmt: skip
    p.add_argument("--out", required=True, type=Path)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    cfg = JobConfig.model_validate(
        {"task": args.task, "datasets": [str(args.demos)], "steps": args.steps,
         "seed": args.seed, "learner": {"algo": "sac", **json.loads(args.learner)}}
    )  # fmt: skip
    if cfg.learner.gripper_critic:
        p.error(
            "--learner: gripper_critic is not supported (its critics see the arm's actions only)"
        )
    core = LearnerCore(cfg, args.out / "run", resume=False)
    gamma = core.lc.gamma
    demo_tr = load_demos(cfg.datasets, core.spec, cfg.reward)
    env = make_env(core.spec, reward=cfg.reward, terminate_on_success=True)
    eval_env = make_env(core.spec, reward=cfg.reward, terminate_on_success=True)
    t0 = time.time()
    core.pretrain()
    prior = copy.deepcopy(core.algo.actor)
    rows, recent = [], []
    jsonl = args.out / "calibration.jsonl"
    jsonl.write_text("")

    start: list[np.ndarray] = []  # the states the pre-trained actor's greedy episodes visit

    def checkpoint(step: int) -> None:
        wall = round(time.time() - t0, 1)
        summary, visited = greedy_episodes(core, eval_env, args.episodes, gamma, prior)
        if not start:
            start.append(visited)
        summary["drift_start"] = drift(core, prior, start[0])
        row = {"step": step, "wall_s": wall, "greedy": summary,
               "demos": on_demos(core, demo_tr, gamma, prior)}  # fmt: skip
        if recent:
            row["train"] = on_transitions(core, Transitions.concat(recent), gamma)
        rows.append(row)
        with jsonl.open("a") as f:
            f.write(json.dumps(row) + "\n")
        tr = row.get("train", {})
        print(f"{step:>6} greedy {row['greedy']['success_rate']:.2f} "
              f"bias(s/f) {_f(row['greedy']['bias_success'])}/{_f(row['greedy']['bias_failure'])}"
              f" | train {_f(tr.get('success_rate'))} bias(s/f) {_f(tr.get('bias_success'))}/"
              f"{_f(tr.get('bias_failure'))} | demos bias {_f(row['demos']['bias'])} "
              f"adv(pi-demo) {_f(row['demos']['adv_pi_over_demo'])} "
              f"bc_mse {_f(row['demos']['bc_mse'])} | drift greedy/start/demos "
              f"{row['greedy']['drift']:.4f}/{row['greedy']['drift_start']:.4f}/"
              f"{row['demos']['drift']:.4f} | failed at {row['greedy']['failed_at']}",
              flush=True)  # fmt: skip

    checkpoint(0)
    policy = training_policy(core, np.random.default_rng(args.seed))
    episode, base = 0, train_seed_base(args.seed)
    obs, ep = env.reset(seed=base), []
    for step in range(1, args.steps + 1):
        a = policy.act(obs, deterministic=False)
        r = env.step(a)
        tr = Transitions.one(obs, a, r.reward, r.obs, r.terminated, False, episode)
        core.add(tr)
        ep.append(tr)
        obs = r.obs
        if r.terminated or r.truncated:
            recent.append(Transitions.concat(ep))
            if args.promote_successes and r.success:
                core.offline.add_batch(recent[-1])
            ep, episode = [], episode + 1
            obs = env.reset(seed=base + episode)
        for _ in range(core.due()):
            core.update()
        if step % args.every == 0:
            checkpoint(step)
            recent.clear()
    env.close()
    eval_env.close()
    plot(rows, args.out / "calibration.png", f"critic calibration, SAC + demos on {args.task}")


def _f(x) -> str:
    return "  -  " if x is None else f"{x:+.3f}" if abs(x) < 10 else f"{x:.1f}"


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [r["step"] for r in rows]
    fig, (ax1, ax2, ax3) = plt.subplots(1, 3, figsize=(16, 4))
    ax1.plot(steps, [r["greedy"]["success_rate"] for r in rows], "o-", label="greedy success")
    ax1.plot(steps, [r.get("train", {}).get("success_rate") for r in rows], "s--",
             label="training episodes' success")  # fmt: skip
    ax1.set(xlabel="env steps", ylim=(-0.02, 1.02), title="success")
    ax1.legend()
    sets = (("greedy", "greedy", "C0"), ("train", "training", "C1"), ("demos", "demos", "C2"))
    for key, label, colour in sets:
        for part, ls in (("bias_success", "-"), ("bias_failure", ":")):
            ys = [r.get(key, {}).get(part) for r in rows]
            ax2.plot(steps, [np.nan if y is None else y for y in ys], ls, marker=".",
                     color=colour, label=f"{label}, {part.split('_')[1]}")  # fmt: skip
    ax2.plot(steps, [r["demos"]["adv_pi_over_demo"] for r in rows], "k-x",
             label="Q(s, pi) - Q(s, a_demo), demo states")  # fmt: skip
    ax2.axhline(0, color="grey", lw=0.5)
    ax2.set(xlabel="env steps", title="min Q - discounted return (solid: episodes that succeeded)")
    ax2.legend(fontsize=7)
    for key, part, label in (("greedy", "drift", "greedy policy's states"),
                             ("greedy", "drift_start", "the pre-trained actor's states"),
                             ("demos", "drift", "demo states")):  # fmt: skip
        ys = [r[key].get(part) for r in rows]
        ax3.plot(steps, [np.nan if y is None else y for y in ys], "o-", label=label)
    ax3.set(xlabel="env steps", title="drift: mean (pi(s) - pi_0(s))^2, pi_0 pre-trained")
    ax3.legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    main()
