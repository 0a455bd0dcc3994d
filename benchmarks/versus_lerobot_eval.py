"""Success rate of one LeRobot HIL-SERL checkpoint over ``--episodes`` episodes, acted as
LeRobot's actor acts (``lerobot.rl.actor.act_with_policy``): its env (``make_robot_env``),
its processors, the checkpoint's policy (``select_action``: a sample of its Gaussian, as the
actor takes it; LeRobot has no deterministic mode) and its pre/post-processors. Success: the
env's ``info["succeed"]`` at some step. Prints a JSON line per episode, then the result.

    python -m benchmarks.versus_lerobot_eval --checkpoint DIR --config train_config.json \
        --episodes 50 --seed 0
    python -m benchmarks.versus_lerobot_eval --config train_config.json --probe 30

(LeRobot's own ``lerobot.rl.eval_policy`` cannot be used: it loads its dataset from the hub
and steps the tuple ``make_robot_env`` returns.)

``make_robot_env`` always makes gym-hil with ``image_obs=True``: every step renders two camera
views, ~0.5 s of a ~0.53 s step on a 2-core CPU without a GPU. When the policy reads no image
feature (state-only, as this benchmark trains it) the evaluation puts blank frames of the same
shape in the observation instead of rendering them (``--render`` renders anyway): the policy's
input, the physics and the success signal are the same, the evaluation ~20x faster.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", type=Path)
    ap.add_argument("--probe", type=int, default=0, help="time N zero-action steps instead")
    ap.add_argument("--config", type=Path, required=True)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--render", action="store_true", help="render the cameras even when "
                    "the policy reads no image")  # fmt: skip
    args = ap.parse_args()

    import draccus
    import torch
    from lerobot.policies import make_pre_post_processors
    from lerobot.policies.factory import get_policy_class
    from lerobot.processor import TransitionKey
    from lerobot.rl.gym_manipulator import (
        make_processors,
        make_robot_env,
        reset_and_build_transition,
        step_env_and_process_transition,
    )
    from lerobot.rl.train_rl import TrainRLServerPipelineConfig

    cfg = draccus.parse(TrainRLServerPipelineConfig, config_path=str(args.config), args=[])
    torch.manual_seed(args.seed)
    env, teleop = make_robot_env(cfg.env)
    reads_images = any("image" in k for k in cfg.policy.input_features)
    if not (args.render or reads_images or args.probe):
        blank_frames(env)
    env_proc, action_proc = make_processors(env, teleop, cfg.env, "cpu")
    if args.probe:
        return probe(env, env_proc, action_proc, args.probe)
    policy = get_policy_class(cfg.policy.type).from_pretrained(args.checkpoint / "pretrained_model")
    policy.eval()
    pre, post = make_pre_post_processors(
        policy_cfg=cfg.policy, dataset_stats=cfg.policy.dataset_stats
    )
    keys = cfg.policy.input_features
    wins, steps, t0 = 0, 0, time.perf_counter()
    for _ in range(args.episodes):  # a line per episode: a killed run's partial result
        tr = reset_and_build_transition(env, env_proc, action_proc)
        success = False
        while True:
            obs = {k: v for k, v in tr[TransitionKey.OBSERVATION].items() if k in keys}
            with torch.no_grad():
                action = post.process_action(
                    policy.select_action(batch=pre.process_observation(obs))
                )
            tr = step_env_and_process_transition(env, tr, action, env_proc, action_proc)
            steps += 1
            success = success or bool(tr[TransitionKey.INFO].get("succeed", False))
            if tr.get(TransitionKey.DONE, False) or tr.get(TransitionKey.TRUNCATED, False):
                break
        wins += success
        print(json.dumps({"episode": _, "success": success, "env_steps": steps}), flush=True)
    env.close()
    print(json.dumps({"success_rate": wins / args.episodes, "episodes": args.episodes,
                      "env_steps": steps, "eval_s": time.perf_counter() - t0}))  # fmt: skip


def blank_frames(env) -> None:
    """Make gym-hil's ``render`` return blank frames of its real frames' shape: the
    observation keeps its ``pixels`` (the processors expect them), nothing is drawn."""
    base = env.unwrapped
    frames = [np.zeros_like(f) for f in base.render()]
    base.render = lambda: list(frames)


def probe(env, env_proc, action_proc, n: int) -> None:
    """Where a step goes: ``n`` zero actions through the env and its processors, then the
    env's camera rendering alone (gym-hil's ``render``: the two 128x128 views that
    ``image_obs=True`` puts in every observation)."""
    import torch
    from lerobot.rl.gym_manipulator import (
        reset_and_build_transition,
        step_env_and_process_transition,
    )

    t = time.perf_counter()
    tr = reset_and_build_transition(env, env_proc, action_proc)
    reset_s = time.perf_counter() - t
    t = time.perf_counter()
    for _ in range(n):
        tr = step_env_and_process_transition(env, tr, torch.zeros(1, 4), env_proc, action_proc)
    step_ms = 1e3 * (time.perf_counter() - t) / n
    t = time.perf_counter()
    for _ in range(n):
        env.unwrapped.render()
    render_ms = 1e3 * (time.perf_counter() - t) / n
    print(json.dumps({"reset_s": reset_s, "step_ms": step_ms, "render_ms": render_ms}))


if __name__ == "__main__":
    main()
