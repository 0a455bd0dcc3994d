"""The versus-LeRobot harness's cheap parts (the benchmark group; skipped without it): the
train config it writes is one LeRobot's own parser takes, with the state-only inputs and
the variants' knobs, and its log readers read LeRobot's log lines."""

from __future__ import annotations

import importlib.util
import json

import pytest

if not all(importlib.util.find_spec(m) for m in ("gym_hil", "grpc")):  # not imported here
    pytest.skip("needs the benchmark group (uv sync --group benchmark)", allow_module_level=True)


def _demos(tmp_path):
    d = tmp_path / "demos"
    (d / "meta").mkdir(parents=True)
    stats = {"observation.state": {"min": [0.0] * 18, "max": [1.0] * 18, "mean": [0.5] * 18},
             "action": {"min": [-1.0, -1.0, -1.0, 0.0], "max": [1.0, 1.0, 1.0, 2.0]}}  # fmt: skip
    (d / "meta" / "stats.json").write_text(json.dumps(stats))
    return d


PARSE = """
import json, sys
import draccus
from lerobot.rl.train_rl import TrainRLServerPipelineConfig

p = draccus.parse(TrainRLServerPipelineConfig, config_path=sys.argv[1], args=[])
print(json.dumps({"task": p.env.task, "fps": p.env.fps,
                  "features": list(p.policy.input_features), "online_steps": p.policy.online_steps,
                  "seed": p.seed, "batch_size": p.batch_size,
                  "port": p.policy.actor_learner_config.learner_port,
                  "action_max": p.policy.dataset_stats["action"]["max"],
                  "temperature_init": p.algorithm.temperature_init,
                  "discount": p.algorithm.discount}))
"""


@pytest.mark.parametrize("variant", ["defaults", "matched"])
def test_lerobots_parser_takes_the_config(tmp_path, variant):
    """LeRobot's own parser, in a process of its own: importing lerobot loads OpenCV, whose
    GL libraries break MuJoCo's EGL rendering for the rest of a process (gym-hil's envs)."""
    import subprocess
    import sys

    from benchmarks.versus_lerobot_side import lerobot_config

    cfg = lerobot_config(_demos(tmp_path), 3, 500, 50123, variant, 200)
    path = tmp_path / "train_config.json"
    path.write_text(json.dumps(cfg))
    out = subprocess.run([sys.executable, "-c", PARSE, str(path)], capture_output=True,
                         text=True, timeout=120, check=True).stdout  # fmt: skip
    parsed = json.loads(out.strip().splitlines()[-1])
    assert parsed["task"] == "PandaPickCube-v0" and parsed["fps"] == 10
    assert parsed["features"] == ["observation.state"]
    assert (parsed["online_steps"], parsed["seed"], parsed["batch_size"]) == (500, 3, 256)
    assert parsed["port"] == 50123
    assert parsed["action_max"] == [1.0, 1.0, 1.0, 2.0]
    assert parsed["temperature_init"] == 0.01
    assert parsed["discount"] == (0.97 if variant == "matched" else 0.99)


def test_the_log_readers(tmp_path):
    from benchmarks.versus_lerobot_side import _error_of, actor_episodes, learner_steps, rate

    actor = tmp_path / "actor.log"
    actor.write_text(
        "INFO 2026-12-19 20:20:01 ctor.py:395 [ACTOR] Global step 99: Episode reward: 0.0\n"
        "INFO 2026-12-19 20:20:11 ctor.py:395 [ACTOR] Global step 199: Episode reward: 1.0\n"
    )
    eps = actor_episodes(actor)
    assert [e["step"] for e in eps] == [100, 200] and eps[1]["reward"] == 1.0
    assert rate([(e["time"], e["step"]) for e in eps]) == pytest.approx(10.0)
    learner = tmp_path / "learner.log"
    learner.write_text(
        "Traceback (most recent call last):\n  File torchcodec\nOSError: no FFmpeg\n"
        "INFO 2026-12-19 20:20:00 rner.py:442 [LEARNER] Optimization frequency loop [Hz]: 3\n"
        "INFO 2026-12-19 20:20:02 rner.py:442 [LEARNER] Optimization frequency loop [Hz]: 3\n"
        "INFO 2026-12-19 20:20:04 rner.py:442 [LEARNER] Optimization frequency loop [Hz]: 3\n"
        "Traceback (most recent call last):\n  File x\nRuntimeError: boom\nINFO later\n"
    )
    assert rate(learner_steps(learner)) == pytest.approx(0.5)
    assert _error_of(learner) == "RuntimeError: boom"
