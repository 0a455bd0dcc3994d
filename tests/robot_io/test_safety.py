"""The actor's safety layer, independent of any policy."""

from __future__ import annotations

import numpy as np

from robot_io.safety import SafetyConfig, SafetyLayer
from robot_io.tasks import get_task

SPEC = get_task("lift")
EEF = SPEC.obs_slices()["robot0_eef_pos"]


def obs_at(x, y, z):
    o = np.zeros(SPEC.obs_dim, dtype=np.float32)
    o[EEF] = (x, y, z)
    return o


def test_inside_the_box_actions_pass_unchanged():
    s = SafetyLayer(SPEC)
    a = np.array([0.5, -0.5, 0.2, 0.1, 0.0, -0.1, 1.0], dtype=np.float32)
    np.testing.assert_array_equal(s(obs_at(0, 0, 1.0), a), a)
    assert s.counters["safety.clipped_steps"] == 0


def test_motion_out_of_the_box_is_clipped_at_the_wall_and_counted():
    s = SafetyLayer(SPEC, SafetyConfig(workspace_low=(-0.3, -0.3, 0.8)))
    out = s(obs_at(0, 0, 0.81), np.array([0, 0, -1, 0, 0, 0, 0], dtype=np.float32))
    # 1 cm above the floor of the box, 5 cm per unit: at most -0.2 of a unit downwards
    assert np.isclose(out[2], -0.2, atol=1e-5)
    assert s.counters["safety.workspace_clips"] == 1
    assert s.counters["safety.clipped_steps"] == 1


def test_outside_the_box_only_motion_back_in_is_allowed():
    s = SafetyLayer(SPEC)
    below = obs_at(0, 0, 0.7)
    assert s(below, np.array([0, 0, -1, 0, 0, 0, 0], dtype=np.float32))[2] == 0.0
    assert s(below, np.array([0, 0, 0.5, 0, 0, 0, 0], dtype=np.float32))[2] == 0.5


def test_per_step_limits_and_non_finite_actions():
    s = SafetyLayer(SPEC, SafetyConfig(max_action=0.5))
    out = s(obs_at(0, 0, 1.0), np.array([0.9, 0, 0, 0, 0, 0, -1], dtype=np.float32))
    assert out[0] == 0.5 and out[6] == -0.5
    assert s.counters["safety.limit_clips"] == 1
    nan = np.full(7, np.nan, dtype=np.float32)
    np.testing.assert_array_equal(s(obs_at(0, 0, 1.0), nan), np.zeros(7))
    assert s.counters["safety.nonfinite"] == 1
    assert s.counters["safety.clipped_steps"] == 2
