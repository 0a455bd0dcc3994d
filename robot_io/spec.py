"""The task contract, apart from any simulator: :class:`TaskSpec` (observation slices, action
layout and bounds, horizon, control frequency), the :class:`StepResult` every backend's step
returns, and :func:`task_reward`.

Two backends implement a spec: robosuite (:class:`robot_io.tasks.TaskEnv`) and gymnasium
(:class:`robot_io.gym_env.GymTaskEnv`); both import the contract from here, and
:mod:`robot_io.tasks` registers the tasks and picks the backend.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

RewardMode = Literal["dense", "sparse"]
Backend = Literal["robosuite", "gymnasium"]


def task_reward(mode: RewardMode, success: bool, dense: float) -> float:
    """The reward of one step, the one place it is computed: ``sparse`` is 1 on success
    (HIL-SERL's reward classifier), ``dense`` the simulator's own reward (robosuite's staged
    reward, a gymnasium env's reward). The robot's env step and a human's episode label (the
    actor) both come here, and so does a demo dataset's reward when it is recomputed from
    ``next.success``."""
    return float(success) if mode == "sparse" else float(dense)


@dataclass(frozen=True)
class ObsField:
    """One named slice of the flat state observation.

    Args:
        name: robosuite observation key (e.g. ``robot0_eef_pos``); for a gymnasium task any
            name, the fields tiling the flattened observation in order.
        size: number of floats.
        group: ``proprio`` or ``object``.
    """

    name: str
    size: int
    group: Literal["proprio", "object"]


@dataclass(frozen=True)
class GripperSense:
    """Where a task's observation shows its gripper's state, for HIL-SERL's grasp penalty:
    two finger positions (their gap, first minus second) and their speeds. At rest (the
    gap's speed under ``rest_speed``) the gripper is open from a gap of ``open_gap`` on,
    else closed (shut, or closed on an object); moving, it is opening or closing.

    Args:
        qpos: the finger positions' observation field.
        qvel: the finger speeds' field.
        open_gap: the smallest gap of an open gripper.
        rest_speed: the gap's speed under which the fingers are at rest.
    """

    qpos: str
    qvel: str
    open_gap: float
    rest_speed: float


@dataclass(frozen=True)
class TaskSpec:
    """Everything a dataset, a policy or a robot driver must agree on for one task.

    Args:
        name: registry name (``lift``).
        env_name: robosuite environment class, or the gymnasium env id.
        robot: robosuite robot name ("" where there is no arm).
        obs_fields: ordered slices of the flat state vector.
        action_names: one name per action dimension.
        action_low: lower action bound, same for every dimension.
        action_high: upper action bound.
        horizon: steps before an episode is truncated.
        control_freq: control steps per second (Hz).
        env_kwargs: extra constructor arguments (robosuite's, or ``gymnasium.make``'s).
        description: task string stored with demonstrations.
        backend: ``robosuite`` or ``gymnasium``.
        discrete: the number of actions of a discrete task (0: continuous). A discrete
            action is one float, the action's index, in ``[0, discrete - 1]``.
        obs_keys: a gymnasium task with a ``Dict`` observation: ``(key, size)`` of the
            values that, flattened, are concatenated in this order into the flat vector.
        success_key: a gymnasium task: the ``info`` key that says the task succeeded (None:
            no success signal; only ``dense`` reward then).
        env_action_low: the simulator's own action bounds, per dimension, where they are not
            the spec's (empty: they are). The gymnasium adapter maps the spec's actions onto
            them, and datasets store actions in them, as LeRobot records a gym env's
            actions (:meth:`to_env_units`).
        env_action_high: the upper ones.
        info_keys: ``info`` values recorded with demonstrations (``complementary_info.<key>``,
            as LeRobot's ``gym_manipulator`` records them).
        gripper: where the observation shows the gripper's state (None: it does not say).
    """

    name: str
    env_name: str
    robot: str
    obs_fields: tuple[ObsField, ...]
    action_names: tuple[str, ...]
    horizon: int
    control_freq: float
    description: str
    action_low: float = -1.0
    action_high: float = 1.0
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    backend: Backend = "robosuite"
    discrete: int = 0
    obs_keys: tuple[tuple[str, int], ...] = ()
    success_key: str | None = None
    env_action_low: tuple[float, ...] = ()
    env_action_high: tuple[float, ...] = ()
    info_keys: tuple[str, ...] = ()
    gripper: GripperSense | None = None

    @property
    def obs_dim(self) -> int:
        return sum(f.size for f in self.obs_fields)

    @property
    def action_dim(self) -> int:
        return len(self.action_names)

    @property
    def obs_names(self) -> list[str]:
        """Per-element names of the flat observation (``robot0_eef_pos.0`` ...)."""
        return [f"{f.name}.{i}" for f in self.obs_fields for i in range(f.size)]

    def obs_slices(self) -> dict[str, slice]:
        out, start = {}, 0
        for f in self.obs_fields:
            out[f.name] = slice(start, start + f.size)
            start += f.size
        return out

    def split_obs(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """Named views of a flat observation (no copy)."""
        return {k: obs[..., s] for k, s in self.obs_slices().items()}

    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        low = np.full(self.action_dim, self.action_low, dtype=np.float32)
        high = np.full(self.action_dim, self.action_high, dtype=np.float32)
        return low, high

    def env_action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The simulator's own action bounds (the spec's where it declares none)."""
        if not self.env_action_low:
            low, high = self.action_bounds()
            return low.astype(np.float64), high.astype(np.float64)
        return np.asarray(self.env_action_low, np.float64), np.asarray(self.env_action_high)

    def _affine(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        low, high = self.env_action_bounds()
        same = (low == self.action_low) & (high == self.action_high)
        return low, (high - low) / (self.action_high - self.action_low), same

    def to_env_units(self, action) -> np.ndarray:
        """Actions (one or rows) in the spec's bounds -> the simulator's, affinely per
        dimension; a dimension whose bounds are the spec's passes bit for bit."""
        a = np.asarray(action, np.float64)
        if not self.env_action_low:
            return a
        low, scale, same = self._affine()
        return np.where(same, a, low + (a - self.action_low) * scale)

    def from_env_units(self, action) -> np.ndarray:
        """The inverse of :meth:`to_env_units` (a dataset's actions -> the spec's)."""
        a = np.asarray(action, np.float64)
        if not self.env_action_low:
            return a
        low, scale, same = self._affine()
        return np.where(same, a, self.action_low + (a - low) / scale)

    def to_dict(self) -> dict[str, Any]:
        out = {
            "name": self.name,
            "env_name": self.env_name,
            "robot": self.robot,
            "obs_dim": self.obs_dim,
            "obs_fields": [[f.name, f.size, f.group] for f in self.obs_fields],
            "action_names": list(self.action_names),
            "action_low": self.action_low,
            "action_high": self.action_high,
            "horizon": self.horizon,
            "control_freq": self.control_freq,
        }
        if self.backend != "robosuite":
            out |= {"backend": self.backend, "discrete": self.discrete,
                    "success_key": self.success_key,
                    "env_action_low": list(self.env_action_low),
                    "env_action_high": list(self.env_action_high)}  # fmt: skip
        return out


@dataclass
class StepResult:
    obs: np.ndarray
    reward: float
    terminated: bool
    truncated: bool
    success: bool
    dense_reward: float
