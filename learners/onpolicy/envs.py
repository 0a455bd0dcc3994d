"""The gymnasium tasks of the on-policy family: a small registry and the env factories.

:data:`GYM_TASKS` names each task's id, action kind, sizes, horizon and the return that
counts as solved. It is apart from :data:`robot_io.tasks.TASKS` (the robosuite arms) for now;
:func:`gym_task` is the one lookup, so the task registry can take it over.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, SyncVectorEnv


@dataclass(frozen=True)
class GymTask:
    """One gymnasium task, as the learners see it."""

    id: str
    """gymnasium's env id."""
    discrete: bool
    """Discrete actions (an index) or continuous (a box)."""
    obs_dim: int
    action_dim: int
    """Number of actions (discrete) or the action vector's size."""
    max_episode_steps: int
    """gymnasium's TimeLimit: the episode is truncated (not terminated) there."""
    solved: float
    """Mean return that counts as solved: gymnasium's ``reward_threshold`` (CartPole-v1 475;
    LunarLander-v3 200), or the study's best where it is the issue's target."""
    target: float | None = None
    """The issue's target where it is above ``solved`` (LunarLander: A2C's 231.6 in the study,
    so 232)."""
    action_low: float = -1.0
    action_high: float = 1.0


GYM_TASKS: dict[str, GymTask] = {
    "CartPole-v1": GymTask("CartPole-v1", True, 4, 2, 500, 475.0),
    # gymnasium's reward_threshold is -100; the study's best (A2C) reached -85.9: the target.
    "Acrobot-v1": GymTask("Acrobot-v1", True, 6, 3, 500, -86.0),
    "LunarLander-v3": GymTask("LunarLander-v3", True, 8, 4, 1000, 200.0, target=232.0),
}
"""The discrete-action tasks of issue #27 (the study's three)."""


def gym_task(env_id: str) -> GymTask:
    """The registered task; an unknown id raises a KeyError that lists the known ones."""
    try:
        return GYM_TASKS[env_id]
    except KeyError:
        raise KeyError(
            f"unknown gymnasium task {env_id!r}; known: {', '.join(GYM_TASKS)}"
        ) from None


def make_env(env_id: str) -> gym.Env:
    """One env of the task (gymnasium's own wrappers: the time limit among them). A task
    whose physics package is missing (LunarLander without Box2D) raises an error saying so."""
    try:
        return gym.make(env_id)
    except gym.error.DependencyNotInstalled as e:
        raise RuntimeError(f"{env_id} needs an optional package: {e}") from e


def make_vec_env(env_id: str, n_envs: int) -> SyncVectorEnv:
    """``n_envs`` copies in one process, reset in the same step they end: the step that ends
    an episode returns the next episode's first observation and puts the last one in
    ``info["final_obs"]`` (to bootstrap a truncated episode from)."""
    return SyncVectorEnv(
        [lambda: make_env(env_id) for _ in range(n_envs)], autoreset_mode=AutoresetMode.SAME_STEP
    )


def final_observations(info: dict, truncated: np.ndarray) -> np.ndarray:
    """The final observations of the envs that were truncated this step, stacked."""
    return np.stack([info["final_obs"][i] for i in np.flatnonzero(truncated)])
