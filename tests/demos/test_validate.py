"""Dataset validation and import: every problem is named, a mapping adapts another layout,
and an invalid dataset leaves nothing behind."""

from __future__ import annotations

import numpy as np
import pytest

from demos.dataset import ACTION, STATE, lerobot_features, load_transitions
from demos.validate import DatasetInvalid, import_dataset, validate_dataset
from robot_io.tasks import get_task
from tests.demos.test_dataset import _good_frame, _write

SPEC = get_task("lift")


def test_good_demos_pass_with_stats(lift_demos):
    rep = validate_dataset(lift_demos, "lift")
    assert rep.ok, rep.problems
    assert rep.stats["episodes"] == 4 and rep.stats["success_rate"] == 1.0
    assert rep.stats["frames"] > 4 * 20 and rep.stats["fps"] == 20


def test_every_problem_is_listed(tmp_path):
    feats = lerobot_features(SPEC)
    feats[STATE] = {"dtype": "float32", "shape": (40,), "names": None}
    feats.pop(ACTION)
    feats["actions"] = {"dtype": "float32", "shape": (7,), "names": None}
    good = _good_frame(SPEC)

    def frame(t):
        f = {**good(t), STATE: np.zeros(40, np.float32), "actions": good(t)[ACTION]}
        f.pop(ACTION)
        return f

    root = _write(tmp_path / "d", feats, frame)
    problems = validate_dataset(root, "lift").problems
    assert any("'action'" in p and "missing" in p for p in problems), problems
    assert any("'observation.state' has 40 values" in p for p in problems), problems


def test_nans_bounds_and_fps_are_named(tmp_path):
    good = _good_frame(SPEC)

    def frame(t):
        f = good(t)
        if t == 2:
            f[STATE] = np.full(SPEC.obs_dim, np.nan, np.float32)
            f[ACTION] = np.full(7, 2.0, np.float32)
        return f

    root = _write(tmp_path / "d", lerobot_features(SPEC), frame)
    problems = validate_dataset(root, "lift").problems
    assert any("NaN or Inf in 1 frames (first: 2)" in p for p in problems), problems
    assert any("leaves the task's bounds" in p for p in problems), problems

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset.create("local/slow", fps=10, features=lerobot_features(SPEC),
                               root=tmp_path / "slow", use_videos=False)  # fmt: skip
    for t in range(3):
        ds.add_frame({**good(t), "task": "x"})
    ds.save_episode()
    ds.finalize()
    assert any("fps is 10" in p for p in validate_dataset(tmp_path / "slow", "lift").problems)


def test_a_truncated_parquet_file_is_refused_and_nothing_is_left(lift_demos, tmp_path):
    import shutil

    bad = tmp_path / "cut"
    shutil.copytree(lift_demos, bad)
    f = next((bad / "data").glob("**/*.parquet"))
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    problems = validate_dataset(bad, "lift").problems
    assert any("unreadable parquet file" in p and f.name in p for p in problems), problems
    store = tmp_path / "store"
    store.mkdir()
    with pytest.raises(DatasetInvalid, match="unreadable parquet"):
        import_dataset(bad, store / "ds-1", "lift")
    assert not any(store.iterdir())


def test_a_mapping_imports_a_two_feature_layout(tmp_path):
    """Proprioception and object state kept apart, under other names: mapped and rewritten."""
    good = _good_frame(SPEC)
    feats = lerobot_features(SPEC)
    feats.pop(STATE)
    feats["observation.proprio"] = {"dtype": "float32", "shape": (32,), "names": None}
    feats["observation.object"] = {"dtype": "float32", "shape": (10,), "names": None}
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(5, SPEC.obs_dim)).astype(np.float32)

    def frame(t):
        f = good(t)
        f.pop(STATE)
        return {**f, "observation.proprio": obs[t, :32], "observation.object": obs[t, 32:]}

    root = _write(tmp_path / "two", feats, frame)
    assert not validate_dataset(root, "lift").ok
    mapping = {STATE: ["observation.proprio", "observation.object"]}
    assert validate_dataset(root, "lift", mapping).ok
    rep = import_dataset(root, tmp_path / "store" / "ds-2", "lift", mapping)
    assert rep.stats["frames"] == 5 and rep.stats["mapping"] == mapping
    tr = load_transitions(tmp_path / "store" / "ds-2", "lift")
    np.testing.assert_array_equal(tr.obs, obs)
