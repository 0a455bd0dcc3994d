"""gym-hil's PandaPickCube (the benchmark dependency group; skipped without it): the scripted
expert succeeds, and its demos are a LeRobot dataset with gym_manipulator's features (state
observations), which both LeRobot's offline replay buffer and hilserve's importer take as it is."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest

from demos.dataset import load_transitions, record_demos
from demos.experts import expert_success
from demos.validate import import_dataset

# after robot_io.tasks (imported above) set MUJOCO_GL=egl: gym-hil renders headless then
pytest.importorskip("gym_hil")


LEROBOT_BUFFER = """
import json, sys
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.rl.buffer import ReplayBuffer

ds = LeRobotDataset("local/demos", root=sys.argv[1], video_backend="pyav")
keys = ["observation.state", "observation.environment_state"]
rb = ReplayBuffer.from_lerobot_dataset(ds, device="cpu", state_keys=keys)
n = len(rb)
print(json.dumps({"n": n, "rewards": float(rb.rewards[:n].sum()),
                  "actions": rb.actions[:n].tolist(),
                  "complementary_info": sorted(rb.complementary_info)}))
"""


def test_the_scripted_expert_picks_the_cube():
    rate, length, sps = expert_success("panda_pick_cube", 5, noise=0.2)
    print(f"panda_pick_cube expert: {rate:.0%} of 5, {length:.0f} steps, {sps:.0f} env steps/s")
    assert rate >= 0.8 and length < 100


def test_demos_have_lerobots_features_and_hilserve_imports_them(tmp_path):
    rep = record_demos("panda_pick_cube", 3, tmp_path / "demos", noise=0.2)
    assert rep.episodes == 3
    info = json.loads((tmp_path / "demos" / "meta" / "info.json").read_text())
    feats = info["features"]
    assert info["fps"] == 10
    lerobot = {"observation.state": [18], "observation.environment_state": [3], "action": [4],
               "next.reward": [1], "next.done": [1], "complementary_info.discrete_penalty": [1]}  # fmt: skip
    assert {k: list(feats[k]["shape"]) for k in lerobot} == lerobot
    assert feats["action"]["names"] == ["delta_x", "delta_y", "delta_z", "gripper"]
    (data,) = (tmp_path / "demos" / "data").rglob("*.parquet")
    actions = np.stack(pq.read_table(data).column("action").to_numpy(zero_copy_only=False))
    assert set(np.unique(actions[:, 3])) <= {0.0, 1.0, 2.0}  # gym-hil's gripper units
    assert 2.0 in actions[:, 3]  # the grasp
    # LeRobot's replay buffer, in a process of its own: lerobot.rl imports OpenCV, whose GL
    # libraries break MuJoCo's EGL rendering for the rest of a process (later gym-hil envs)
    out = subprocess.run([sys.executable, "-c", LEROBOT_BUFFER, str(tmp_path / "demos")],
                         capture_output=True, text=True, timeout=300, check=True).stdout  # fmt: skip
    rb = json.loads(out.strip().splitlines()[-1])
    assert rb["n"] == rep.frames and rb["rewards"] == 3.0
    np.testing.assert_array_equal(np.asarray(rb["actions"], np.float32), actions)
    assert rb["complementary_info"] == ["discrete_penalty"]
    stats = import_dataset(tmp_path / "demos", tmp_path / "imported", "panda_pick_cube").stats
    assert stats["episodes"] == 3 and stats["success_rate"] == 1.0
    tr = load_transitions(tmp_path / "imported", "panda_pick_cube")
    assert tr.obs.shape[1] == 21 and tr.action.shape[1] == 4
    np.testing.assert_array_equal(tr.action[:, :3], actions[: len(tr), :3])
    assert set(np.unique(tr.action[:, 3])) <= {-1.0, 0.0, 1.0}  # the spec's units again
    assert tr.done.sum() == 3 and tr.reward.sum() == 3.0
