import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from demos.dataset import (
    ACTION,
    DONE,
    REWARD,
    STATE,
    SUCCESS,
    DatasetMismatchError,
    lerobot_features,
    load_transitions,
)
from robot_io.tasks import get_task


def test_round_trip_reads_back_with_lerobot(lift_demos):
    spec = get_task("lift")
    ds = LeRobotDataset("local/lift", root=lift_demos, video_backend="pyav")
    assert ds.num_episodes == 4
    assert ds.fps == 20
    assert ds.features[STATE]["shape"] == (spec.obs_dim,)
    assert ds.features[STATE]["names"] == spec.obs_names
    item = ds[0]
    assert item[STATE].shape == (spec.obs_dim,)
    assert item[ACTION].shape == (7,)
    assert item["task"] == spec.description
    # Every episode ends with done and success (failures are not kept by default).
    ends = [ds[int(i)] for i in np.flatnonzero(np.diff(ds.hf_dataset["episode_index"], append=99))]
    assert all(bool(e[DONE]) and bool(e[SUCCESS]) for e in ends)


def test_transitions_match_dataset_frames(lift_demos):
    ds = LeRobotDataset("local/lift", root=lift_demos, video_backend="pyav")
    tr = load_transitions(lift_demos, "lift")
    assert len(tr) == ds.num_frames  # all episodes end in success: no frame is dropped
    assert tr.num_episodes == 4
    np.testing.assert_allclose(tr.obs[5], ds[5][STATE].numpy())
    np.testing.assert_allclose(tr.action[5], ds[5][ACTION].numpy())
    np.testing.assert_allclose(tr.next_obs[5], ds[6][STATE].numpy())
    # Sparse reward and terminal flag only on the success frames, one per episode.
    assert tr.done.sum() == 4 and tr.reward.sum() == 4
    assert (tr.reward == tr.done).all()
    assert not tr.is_intervention.any()


def _write(root, features, frames_fn, episodes=1, length=5):
    ds = LeRobotDataset.create("local/bad", fps=20, features=features, root=root, use_videos=False)
    for _ in range(episodes):
        for t in range(length):
            ds.add_frame({**frames_fn(t), "task": "x"})
        ds.save_episode()
    ds.finalize()
    return root


def _good_frame(spec):
    def frame(t):
        return {
            STATE: np.zeros(spec.obs_dim, np.float32),
            ACTION: np.zeros(7, np.float32),
            REWARD: np.zeros(1, np.float32),
            DONE: np.array([t == 4]),
            SUCCESS: np.array([t == 4]),
        }

    return frame


def test_wrong_state_shape_is_refused_naming_the_feature(tmp_path):
    spec = get_task("lift")
    feats = lerobot_features(spec)
    feats[STATE] = {"dtype": "float32", "shape": (40,), "names": None}
    good = _good_frame(spec)
    root = _write(tmp_path / "d", feats, lambda t: {**good(t), STATE: np.zeros(40, np.float32)})
    with pytest.raises(
        DatasetMismatchError, match=r"'observation.state' has shape \(40,\), task expects \(42,\)"
    ):
        load_transitions(root, "lift")


def test_missing_action_feature_is_refused(tmp_path):
    spec = get_task("lift")
    feats = lerobot_features(spec)
    feats["actions"] = feats.pop(ACTION)
    good = _good_frame(spec)

    def frame(t):
        f = good(t)
        f["actions"] = f.pop(ACTION)
        return f

    root = _write(tmp_path / "d", feats, frame)
    with pytest.raises(DatasetMismatchError, match="missing feature 'action'"):
        load_transitions(root, "lift")


def test_state_names_from_another_task_are_refused(tmp_path):
    lift, stack = get_task("lift"), get_task("stack")
    feats = lerobot_features(lift)
    names = list(lift.obs_names)
    names[32] = stack.obs_names[32].replace("cubeA", "cubeB")
    feats[STATE]["names"] = names
    root = _write(tmp_path / "d", feats, _good_frame(lift))
    with pytest.raises(DatasetMismatchError, match=r"names do not match.*element 32"):
        load_transitions(root, "lift")


def test_nan_and_out_of_bounds_actions_are_refused(tmp_path):
    spec = get_task("lift")
    good = _good_frame(spec)
    root = _write(
        tmp_path / "nan",
        lerobot_features(spec),
        lambda t: {**good(t), STATE: np.full(spec.obs_dim, np.nan, np.float32)},
    )
    with pytest.raises(DatasetMismatchError, match="NaN"):
        load_transitions(root, "lift")
    root = _write(
        tmp_path / "oob",
        lerobot_features(spec),
        lambda t: {**good(t), ACTION: np.full(7, 3.0, np.float32)},
    )
    with pytest.raises(DatasetMismatchError, match="bounds"):
        load_transitions(root, "lift")


def test_not_a_dataset_is_refused(tmp_path):
    with pytest.raises(DatasetMismatchError, match="not a LeRobot dataset"):
        load_transitions(tmp_path, "lift")


def test_truncated_episode_drops_its_last_frame(tmp_path):
    spec = get_task("lift")
    good = _good_frame(spec)
    root = _write(
        tmp_path / "d",
        lerobot_features(spec),
        lambda t: {
            **good(t),
            DONE: np.array([t == 4]),
            SUCCESS: np.array([False]),
            STATE: np.full(spec.obs_dim, t, np.float32),
        },
        episodes=2,
    )
    tr = load_transitions(root, "lift")
    assert len(tr) == 8  # 2 episodes x (5 frames - the last, which has no successor)
    assert tr.done.sum() == 0
    np.testing.assert_array_equal(tr.next_obs[:, 0], tr.obs[:, 0] + 1)
