"""The on-policy family on CartPole-v1, Acrobot-v1 and LunarLander-v3 (issue #27): every
variant of the actor-critic study, with stable-baselines3's PPO and A2C at matched settings
beside them, several seeds, two runs at a time.

    .venv/bin/python -m benchmarks.onpolicy --out runs/bench/onpolicy [--seeds 0 1 2 3 4]
        [--envs CartPole-v1 Acrobot-v1 LunarLander-v3] [--methods ppo,"sb3 ppo"] [--steps N]

Each run: the env-step budget of its env (``--steps`` overrides), periodic evaluations of
10 episodes, a final one of 200 episodes of the greedy (argmax) and of the sampled policy on
fixed seeds. Writes per-run directories, ``results.json``, ``results.md`` (the table for
docs/BENCHMARKS.md: mean +- std of the return over all seeds' final episodes, per-seed
means, episodes and env steps used, first evaluation at the solved threshold, env steps/s,
wall-clock) and ``curves.png``; with ``--speed-rounds``, the side-by-side PPO speed check
(:mod:`benchmarks.onpolicy_peers`) at the CartPole settings.

The per-step variants (Q actor-critic per step, TD(lambda), Konda-Tsitsiklis) update after
every env step: with one env (CartPole, the study's form) a few hundred env steps/s here, so
on Acrobot and LunarLander they run 8 envs, each with its own traces (``PRESETS``);
``--steps`` and ``--methods`` cut the table down (a budget other than ``BUDGETS``' keeps its
runs apart: ``<name>_s<seed>_<steps/1000>k``). Resumable: a run
whose ``result.json`` exists is read back, not run again, so the table can be built over
several invocations (one env or a few seeds at a time) and then written whole; each
finished run's result is also kept in ``docs/results/onpolicy/<env>/`` (``--record``) and
read back from there, so a fresh clone resumes the study where the last one stopped (its
curves included: the result holds the evaluations); ``--report`` writes the table and
curves of the runs finished so far without running any.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import statistics
import time
from pathlib import Path

import numpy as np

# name -> (algo, config fields over the algo's defaults and the env's preset)
METHODS: dict[str, tuple[str, dict]] = {
    "ppo": ("ppo", {}),
    "a2c": ("a2c", {}),
    "a2c gae(0.95)": ("a2c", {"gae_lambda": 0.95}),
    # PPO's LunarLander horizon (zoo): at gamma 0.995 the greedy episodes of a2c gae(0.95)
    # ran 333-812 steps on average at 1M (hovering); measured worse (docs/BENCHMARKS.md)
    "a2c gamma 0.999 gae(0.98)": ("a2c", {"gamma": 0.999, "gae_lambda": 0.98}),
    "reinforce total return": ("reinforce", {"returns": "total", "baseline": "none"}),
    "reinforce future return": ("reinforce", {"returns": "future", "baseline": "none"}),
    "reinforce + running mean": ("reinforce", {"baseline": "running_mean"}),
    "reinforce + baseline": ("reinforce", {"baseline": "value"}),
    # per step, the actor at 1e-3 collapsed onto one action within 5k steps (CartPole, seed 0)
    "qac per step": (
        "qac",
        {"form": "step", "baseline": False, "normalize_advantage": False, "actor_lr": 1e-4},
    ),
    # weighted by Q itself (all positive on CartPole), 1e-3 collapsed onto one action (greedy
    # 9.4-50 at 100k, 5 seeds); 3e-4 71, 1e-4 317 and still climbing (seed 0)
    "qac per episode": (
        "qac",
        {"baseline": False, "normalize_advantage": False, "actor_lr": 1e-4},
    ),
    "qac per episode normalised": ("qac", {"baseline": False, "normalize_advantage": True}),
    "qac per episode + baseline": ("qac", {"baseline": True, "normalize_advantage": True}),
    "td(lambda) actor-critic": ("td_lambda_ac", {}),
    "konda-tsitsiklis td(1)": ("konda_ac", {}),
    "sb3 ppo": ("ppo", {}),
    "sb3 a2c": ("a2c", {}),
}
"""The study's variants (its names in the table) and the SB3 peers, each matched to the
hilserve config of the same algo and env."""

PRESETS: dict[str, dict[str, dict]] = {
    # rl-baselines3-zoo's tuned PPO (its lin_0.2 clip is kept constant here) and its A2C
    "CartPole-v1": {
        "ppo": {"n_envs": 8, "n_steps": 32, "minibatches": 1, "epochs": 20, "gamma": 0.98,
                "gae_lambda": 0.8, "ent_coef": 0.0, "ent_coef_final": None, "actor_lr": 1e-3,
                "critic_lr": 1e-3, "anneal_lr": True},
        "a2c": {"n_envs": 8, "ent_coef": 0.0},
    },
    # zoo's (without its VecNormalize of observations and rewards; PPO's batch 64 default)
    "Acrobot-v1": {
        "ppo": {"n_envs": 16, "n_steps": 256, "minibatches": 64, "epochs": 4, "gamma": 0.99,
                "gae_lambda": 0.94, "ent_coef": 0.0, "ent_coef_final": None, "actor_lr": 3e-4,
                "critic_lr": 3e-4, "anneal_lr": False},
        "a2c": {"n_envs": 16, "ent_coef": 0.0},
    },
    "LunarLander-v3": {
        "ppo": {"n_envs": 16, "n_steps": 1024, "minibatches": 256, "epochs": 4, "gamma": 0.999,
                "gae_lambda": 0.98, "ent_coef": 0.01, "ent_coef_final": None, "actor_lr": 3e-4,
                "critic_lr": 3e-4, "anneal_lr": False},
        "a2c": {"n_envs": 8, "n_steps": 5, "gamma": 0.995, "actor_lr": 8.3e-4,
                "critic_lr": 8.3e-4, "anneal_lr": True, "ent_coef": 1e-5},
    },
}  # fmt: skip
"""Per-env settings of PPO and A2C from rl-baselines3-zoo's hyperparams (shared with the SB3
peers), by algo, and by method name where one variant of an algo differs; the other
variants run their configs' defaults on every env."""

PER_STEP = ("qac per step", "td(lambda) actor-critic", "konda-tsitsiklis td(1)")
for _env in ("Acrobot-v1", "LunarLander-v3"):
    # 8 streams (each with its own traces): ~7.5x the env steps/s of one, so the 500k and
    # 1M budgets fit (one stream: ~300 env steps/s here, ~30 min a run on Acrobot)
    PRESETS[_env].update({name: {"n_envs": 8} for name in PER_STEP})

BUDGETS = {"CartPole-v1": 100_000, "Acrobot-v1": 500_000, "LunarLander-v3": 1_000_000}
"""Env steps per run: rl-baselines3-zoo's PPO budget on CartPole (100k) and the issue's
1M on LunarLander; zoo's A2C budget (500k) on Acrobot."""


def method_config(name: str, env_id: str):
    """The hilserve config of a method on an env (an SB3 peer's: the one it matches)."""
    from learners.onpolicy import configs

    algo, over = METHODS.get(name, (name, {}))
    cls = next(c for c in configs.ONPOLICY_CONFIGS if c.model_fields["algo"].default == algo)
    preset = PRESETS.get(env_id, {})
    return cls(**{**preset.get(algo, {}), **preset.get(name, {}), **over})


def _record_path(job: dict) -> Path | None:
    """Where the run's result is kept in the repository (``--record``), or None."""
    if not job.get("record"):
        return None
    return Path(job["record"]) / job["env"] / f"{Path(job['dir']).name}.json"


def _finished(job: dict) -> dict | None:
    """The job's result if an earlier invocation finished it with the same budget: in its
    run directory, or in the record (which a fresh clone has, its run directories not)."""
    for done in (Path(job["dir"]) / "result.json", _record_path(job)):
        if done is not None and done.exists():
            s = json.loads(done.read_text())
            if s.get("budget") == job["steps"]:
                return s
    return None


def _run(job: dict) -> dict:
    from benchmarks.onpolicy_peers import SB3_ALGOS, sb3_train
    from learners.onpolicy.train import train

    done = Path(job["dir"]) / "result.json"
    if (s := _finished(job)) is not None:  # not rerun
        return s
    cfg = method_config(job["name"], job["env"])
    kw = {"eval_every": job["eval_every"], "eval_episodes": job["eval_episodes"],
          "final_episodes": job["final_episodes"]}  # fmt: skip
    t = time.time()
    if job["name"] in SB3_ALGOS:
        s = sb3_train(cfg, job["env"], job["steps"], job["seed"], **kw)
        Path(job["dir"]).mkdir(parents=True, exist_ok=True)
        (Path(job["dir"]) / "summary.json").write_text(json.dumps(s, indent=2))
    else:
        s = train(cfg, job["env"], job["steps"], job["seed"], out_dir=job["dir"], **kw)
    s = {
        **s,
        "name": job["name"],
        "dir": job["dir"],
        "wall_s": time.time() - t,
        "budget": job["steps"],
    }
    done.write_text(json.dumps(s, indent=2))
    if (rec := _record_path(job)) is not None:
        rec.parent.mkdir(parents=True, exist_ok=True)
        rec.write_text(json.dumps(s, indent=2) + "\n")
    print(f"[{time.strftime('%H:%M:%S')}] {job['env']} {job['name']} seed {job['seed']}: "
          f"greedy {s['final'].get('greedy_mean', float('nan')):.1f} sampled "
          f"{s['final'].get('sampled_mean', float('nan')):.1f} ({s['wall_s']:.0f}s)",
          flush=True)  # fmt: skip
    return s


def pooled(rs: list[dict], kind: str) -> tuple[float, float]:
    """Mean and std of the return over every final episode of every seed (equal counts)."""
    means = np.array([r["final"][f"{kind}_mean"] for r in rs])
    stds = np.array([r["final"][f"{kind}_std"] for r in rs])
    mean = float(means.mean())
    return mean, float(np.sqrt(max(np.mean(stds**2 + means**2) - mean**2, 0.0)))


def summarise(results: list[dict], envs: list[str], names: list[str]) -> str:
    from learners.onpolicy.envs import gym_task

    out = []
    for env in envs:
        task = gym_task(env)
        solved = task.solved
        target = f"; the issue's target {task.target:g}" if task.target else ""
        out += [f"\n### {env} (solved: {solved:g}{target})\n",
                "| method | seeds | greedy return | sampled return | greedy per seed | "
                "episodes | env steps | first eval >= solved | env steps/s | wall-clock |",
                "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for name in names:
            rs = [r for r in results if r["env"] == env and r["name"] == name and r["final"]]
            if not rs:
                continue
            g, s = pooled(rs, "greedy"), pooled(rs, "sampled")
            per_seed = ", ".join(f"{r['final']['greedy_mean']:.0f}" for r in rs)
            first = [next((e["step"] for e in r["evals"] if e["greedy_mean"] >= solved), None)
                     for r in rs]  # fmt: skip
            hit = [f for f in first if f is not None]
            first_txt = (f"{statistics.median(hit):,.0f} ({len(hit)}/{len(rs)})" if hit
                         else "not reached")  # fmt: skip
            med = {k: statistics.median(r[k] for r in rs)
                   for k in ("episodes", "env_steps", "env_steps_per_s", "wall_s")}  # fmt: skip
            out.append(
                f"| {name} | {len(rs)} | {g[0]:.1f} +- {g[1]:.1f} | {s[0]:.1f} +- {s[1]:.1f} | "
                f"{per_seed} | {med['episodes']:,.0f} | {med['env_steps']:,.0f} | {first_txt} | "
                f"{med['env_steps_per_s']:,.0f} | {med['wall_s'] / 60:.1f} min |"
            )
    return "\n".join(out)


def plot(results: list[dict], envs: list[str], names: list[str], path: Path) -> None:
    """Median (line) and range (band) over seeds of the greedy evaluation return, per env."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from learners.onpolicy.envs import gym_task

    fig, axes = plt.subplots(1, len(envs), figsize=(6 * len(envs), 4), dpi=110, squeeze=False)
    for ax, env in zip(axes[0], envs, strict=True):
        for i, name in enumerate(names):
            runs = [r["evals"] for r in results if r["env"] == env and r["name"] == name]
            runs = [r for r in runs if r]
            if not runs:
                continue
            k = min(len(r) for r in runs)
            steps = [statistics.median(r[i]["step"] for r in runs) for i in range(k)]
            grid = np.array([[e["greedy_mean"] for e in r[:k]] for r in runs])
            color, ls = plt.cm.tab20(i % 20), "--" if name.startswith("sb3") else "-"
            ax.plot(steps, np.median(grid, 0), ls=ls, color=color, marker="o", ms=2,
                    label=f"{name} (n={len(runs)})")  # fmt: skip
            ax.fill_between(steps, grid.min(0), grid.max(0), color=color, alpha=0.15)
        ax.axhline(gym_task(env).solved, color="grey", lw=0.8, ls="--")
        ax.set_title(f"{env}: greedy evaluation return")
        ax.set_xlabel("env steps")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main() -> None:
    from benchmarks.common import machine

    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--out", default="runs/bench/onpolicy")
    ap.add_argument("--record", default="docs/results/onpolicy",
                    help="where each finished run's result is kept (in the repository), and "
                         "read back from: the table grows over sessions; '' for none")  # fmt: skip
    ap.add_argument("--envs", nargs="+", default=list(BUDGETS))
    ap.add_argument("--methods", default="all", help="all | comma-separated names")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--steps", type=int, default=None, help="env steps per run (all envs)")
    ap.add_argument("--evals", type=int, default=20, help="periodic evaluations per run")
    ap.add_argument("--eval-episodes", type=int, default=10)
    ap.add_argument("--final-episodes", type=int, default=200)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--speed-rounds", type=int, default=3, help="0: no PPO speed check")
    ap.add_argument("--report", action="store_true",
                    help="run nothing: the table and curves of the runs already finished")  # fmt: skip
    ap.add_argument("--speed-steps", type=int, default=16_384)
    args = ap.parse_args()

    names = list(METHODS) if args.methods == "all" else args.methods.split(",")
    unknown = [n for n in names if n not in METHODS]
    if unknown:
        ap.error(f"unknown methods {unknown}; known: {', '.join(METHODS)}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = []
    for env in args.envs:
        steps = args.steps or BUDGETS[env]
        tag = "" if steps == BUDGETS[env] else f"_{steps // 1000}k"  # its own dir and record
        for name in names:
            for seed in args.seeds:
                jobs.append({"env": env, "name": name, "seed": seed, "steps": steps,
                             "eval_every": max(steps // args.evals, 1),
                             "eval_episodes": args.eval_episodes,
                             "final_episodes": args.final_episodes, "record": args.record,
                             "dir": str(out / env / f"{name.replace(' ', '_')}_s{seed}{tag}")})  # fmt: skip
    t0 = time.time()
    if args.report:  # the finished runs only, nothing run
        results = [s for s in map(_finished, jobs) if s is not None]
        args.speed_rounds = 0
    else:
        with mp.get_context("spawn").Pool(args.workers) as pool:
            results = pool.map(_run, jobs, chunksize=1)
    report = {"machine": machine(), "wall_s": time.time() - t0, "runs": results}
    md = summarise(results, args.envs, names)
    if args.speed_rounds:
        from benchmarks.onpolicy_peers import speed

        r = speed(method_config("ppo", "CartPole-v1"), "CartPole-v1", args.speed_steps,
                  args.speed_rounds)  # fmt: skip
        report["speed"] = r
        md += (f"\n\nPPO env steps/s on CartPole-v1 (zoo settings, one process, one thread, "
               f"in turns, {r['rounds']} rounds of {r['steps_per_round']:,} steps): hilserve "
               f"{r['hilserve_steps_per_s']:,.0f}, SB3 {r['sb3_steps_per_s']:,.0f}, "
               f"ratio {r['ratio']:.2f} (per round {', '.join(f'{x:.2f}' for x in r['ratios'])})")  # fmt: skip
    (out / "results.json").write_text(json.dumps(report, indent=2))
    (out / "results.md").write_text(md + "\n")
    plot(results, args.envs, names, out / "curves.png")
    print(md)


if __name__ == "__main__":
    main()
