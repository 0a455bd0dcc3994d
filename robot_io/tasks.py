"""The task registry: the one source of truth for observation and action specs.

A :class:`TaskSpec` (:mod:`robot_io.spec`) names every slice of the flat state observation,
the action layout and bounds, the horizon and control frequency. Datasets, policies and the
zenoh link are all checked against it. :class:`TaskEnv` wraps a robosuite environment behind
that spec with seeded, reproducible resets and both dense and sparse rewards;
:class:`robot_io.gym_env.GymTaskEnv` does the same for gymnasium envs, and :func:`make_env`
picks the spec's backend.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import logging
import os
import warnings
from typing import Any

import numpy as np

from robot_io.spec import GripperSense, ObsField, RewardMode, StepResult, TaskSpec, task_reward

__all__ = ["ObsField", "RewardMode", "StepResult", "TaskSpec", "task_reward"]  # (re-exported)

# Episode seeds: scripted demos are recorded from seed 0 up, training episodes from
# TRAIN_SEED_OFFSET up, evaluation from EVAL_SEED_BASE up: no two sets share an initial state.
TRAIN_SEED_OFFSET = 500_000
EVAL_SEED_BASE = 1_000_000
EVAL_EPISODE_BASE = 10_000_000
"""The actor numbers its evaluation episodes from here (training episodes count from 0)."""


def train_seed_base(seed: int, actor: int = 0) -> int:
    """First episode seed of a training run (``+ episode`` for the following ones)."""
    return TRAIN_SEED_OFFSET + seed * 1_000_003 + actor * 100_000


# Offscreen rendering (cameras) without a display.
os.environ.setdefault("MUJOCO_GL", "egl")


PANDA_PROPRIO: tuple[ObsField, ...] = (
    ObsField("robot0_eef_pos", 3, "proprio"),
    ObsField("robot0_eef_quat", 4, "proprio"),
    ObsField("robot0_gripper_qpos", 2, "proprio"),
    ObsField("robot0_gripper_qvel", 2, "proprio"),
    ObsField("robot0_joint_pos_cos", 7, "proprio"),
    ObsField("robot0_joint_pos_sin", 7, "proprio"),
    ObsField("robot0_joint_vel", 7, "proprio"),
)

# The Panda gripper at rest: open at a gap of 0.078-0.079 m, shut on lift's and stack's cube at
# 0.040 and on the can at 0.050 (the scripted experts' episodes, seed 0); moving, its fingers
# go at 0.02-0.06, at rest under 0.001.
PANDA_GRIPPER = GripperSense("robot0_gripper_qpos", "robot0_gripper_qvel", 0.07, 0.005)

# OSC_POSE deltas (position in metres x 0.05, axis-angle x 0.5 at |a| = 1) and the gripper.
OSC_ACTION_NAMES: tuple[str, ...] = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")


def _obj(*fields: tuple[str, int]) -> tuple[ObsField, ...]:
    return tuple(ObsField(n, s, "object") for n, s in fields)


def _gym(
    name: str,
    env_id: str,
    fields,
    hz: float,
    horizon: int,
    about: str,
    robot: str = "",
    action_names: tuple[str, ...] = ("action",),
    **kw: Any,
) -> TaskSpec:
    return TaskSpec(name=name, env_name=env_id, robot=robot,
                    obs_fields=tuple(ObsField(n, s, g) for n, s, g in fields),
                    action_names=action_names, horizon=horizon, control_freq=hz,
                    description=about, backend="gymnasium", **kw)  # fmt: skip


def _discrete(n: int) -> dict[str, Any]:
    return {"discrete": n, "action_low": 0.0, "action_high": float(n - 1)}


GYM_TASKS: dict[str, TaskSpec] = {
    # gymnasium's classic control and Box2D tasks (the on-policy family's), under their ids:
    # discrete actions, the index as one float; rates from their time steps.
    "CartPole-v1": _gym(
        "CartPole-v1", "CartPole-v1",
        [(n, 1, "object") for n in ("cart_pos", "cart_vel", "pole_angle", "pole_vel")],
        50.0, 500, "Balance the pole on the cart.", **_discrete(2),
    ),
    "Acrobot-v1": _gym(
        "Acrobot-v1", "Acrobot-v1",
        [("cos_theta1", 1, "object"), ("sin_theta1", 1, "object"), ("cos_theta2", 1, "object"),
         ("sin_theta2", 1, "object"), ("theta1_vel", 1, "object"), ("theta2_vel", 1, "object")],
        5.0, 500, "Swing the acrobot's tip above the bar.", **_discrete(3),
    ),
    "LunarLander-v3": _gym(
        "LunarLander-v3", "LunarLander-v3",
        [("pos", 2, "object"), ("vel", 2, "object"), ("angle", 1, "object"),
         ("angular_vel", 1, "object"), ("leg_contact", 2, "object")],
        50.0, 1000, "Land on the pad.", **_discrete(4),
    ),
    # gym-hil's PandaPickCube (LeRobot's HIL-SERL sim; the benchmark dependency group), with
    # state observations: agent_pos (joints, gripper command 0-255, pinch point) and
    # environment_state (the cube). The block starts where gym-hil puts it by default (fixed,
    # as LeRobot's gym_manipulator makes it); no 1 s sleep per reset (ResetDelayWrapper).
    # Actions: x, y, z moves of 2.5 cm at |a| = 1 and the gripper (-1 open, +1 close), mapped
    # onto gym-hil's [0, 2] gripper range.
    "panda_pick_cube": _gym(
        "panda_pick_cube", "gym_hil:gym_hil/PandaPickCube-v0",
        [("joint_pos", 7, "proprio"), ("joint_vel", 7, "proprio"), ("gripper", 1, "proprio"),
         ("tcp_pos", 3, "proprio"), ("block_pos", 3, "object")],
        10.0, 100, "Pick up the cube.", robot="panda",
        action_names=("delta_x", "delta_y", "delta_z", "gripper"),
        obs_keys=(("agent_pos", 18), ("environment_state", 3)), success_key="succeed",
        env_action_low=(-1.0, -1.0, -1.0, 0.0), env_action_high=(1.0, 1.0, 1.0, 2.0),
        info_keys=("discrete_penalty",),
        env_kwargs={"image_obs": False, "reset_delay_seconds": 0.0},
    ),
}  # fmt: skip
# The same with the block placed at random on each reset (gym-hil's random_block_position:
# x 0.3-0.5 m, y +-0.15 m, drawn from NumPy's global RNG, which a seeded reset seeds).
GYM_TASKS["panda_pick_cube_random"] = dataclasses.replace(
    GYM_TASKS["panda_pick_cube"],
    name="panda_pick_cube_random",
    description="Pick up the cube, placed at random.",
    env_kwargs=GYM_TASKS["panda_pick_cube"].env_kwargs | {"random_block_position": True},
)
"""The gymnasium tasks (:mod:`robot_io.gym_env`); ``gym:<id>`` names any other env id."""


TASKS: dict[str, TaskSpec] = {
    "lift": TaskSpec(
        name="lift",
        env_name="Lift",
        robot="Panda",
        obs_fields=PANDA_PROPRIO
        + _obj(("cube_pos", 3), ("cube_quat", 4), ("gripper_to_cube_pos", 3)),
        action_names=OSC_ACTION_NAMES,
        horizon=100,
        control_freq=20.0,
        description="Lift the red cube off the table.",
        gripper=PANDA_GRIPPER,
    ),
    "stack": TaskSpec(
        name="stack",
        env_name="Stack",
        robot="Panda",
        obs_fields=PANDA_PROPRIO
        + _obj(
            ("cubeA_pos", 3),
            ("cubeA_quat", 4),
            ("cubeB_pos", 3),
            ("cubeB_quat", 4),
            ("gripper_to_cubeA", 3),
            ("gripper_to_cubeB", 3),
            ("cubeA_to_cubeB", 3),
        ),
        action_names=OSC_ACTION_NAMES,
        horizon=200,
        control_freq=20.0,
        description="Stack the red cube on the green cube.",
        gripper=PANDA_GRIPPER,
    ),
    "pick_place_can": TaskSpec(
        name="pick_place_can",
        env_name="PickPlace",
        robot="Panda",
        obs_fields=PANDA_PROPRIO
        + _obj(
            ("Can_pos", 3),
            ("Can_quat", 4),
            ("Can_to_robot0_eef_pos", 3),
            ("Can_to_robot0_eef_quat", 4),
        ),
        action_names=OSC_ACTION_NAMES,
        horizon=250,
        control_freq=20.0,
        description="Pick the can and place it in its bin.",
        env_kwargs={"single_object_mode": 2, "object_type": "can"},
        gripper=PANDA_GRIPPER,
    ),
    **GYM_TASKS,
}


class UnknownTaskError(KeyError):
    pass


def get_task(name: str) -> TaskSpec:
    """The registered task, or for ``gym:<env id>`` a spec read off that gymnasium env
    (:func:`robot_io.gym_env.spec_from_env`)."""
    if name.startswith("gym:"):
        from robot_io.gym_env import spec_from_env

        try:
            return spec_from_env(name.removeprefix("gym:"))
        except Exception as e:
            raise UnknownTaskError(f"task {name!r}: {e}") from None
    try:
        return TASKS[name]
    except KeyError:
        raise UnknownTaskError(
            f"unknown task {name!r}; registered: {sorted(TASKS)}, or gym:<gymnasium env id>"
        ) from None


def is_task(name: str) -> bool:
    """``name`` is a registered task or a ``gym:<id>`` whose env can be made here."""
    try:
        get_task(name)
    except UnknownTaskError:
        return False
    return True


def import_robosuite():
    """Import robosuite without its page of start-up warnings (private macros, optional
    robot models, whole-body IK) and keep its loggers at ERROR afterwards. Its logger must not
    propagate: a root handler installed earlier (lerobot configures one) would print anyway."""
    logging.getLogger("robosuite_logs").propagate = False
    with (
        warnings.catch_warnings(),
        contextlib.redirect_stdout(io.StringIO()),
        contextlib.redirect_stderr(io.StringIO()),
    ):
        warnings.simplefilter("ignore")
        import robosuite
    for name in ("robosuite", "robosuite_logs"):
        logging.getLogger(name).setLevel(logging.ERROR)
    return robosuite


class TaskEnv:
    """A robosuite environment behind a :class:`TaskSpec`.

    Args:
        spec: the task.
        reward: ``sparse`` (1 on success, else 0) or ``dense`` (robosuite's shaped reward,
            scaled so that success is 1).
        terminate_on_success: end the episode when the task's success flag is first set, as
            HIL-SERL does with its reward classifier.
        hard_reset: rebuild the MuJoCo model at every reset (robosuite's default). Off by
            default: it costs ~200-270 ms per reset here and changes nothing for state obs.
        cameras: camera names to render (off by default: ~20x slower on this CPU).
        offscreen: create robosuite's offscreen renderer without camera observations, for
            :meth:`render` (the robot's low-rate camera frames).
        model_seed: seed of NumPy's global RNG while robosuite builds the model. robosuite
            draws model properties at build time (Lift's cube edge, 2.0-2.2 cm), so without
            it two processes simulate different cubes and a seeded episode differs between
            them by ~1 mm; with it every process builds the same model.
    """

    def __init__(
        self,
        spec: TaskSpec,
        reward: RewardMode = "sparse",
        terminate_on_success: bool = True,
        hard_reset: bool = False,
        cameras: tuple[str, ...] = (),
        camera_size: int = 128,
        model_seed: int | None = 0,
        offscreen: bool = False,
    ):
        suite = import_robosuite()
        self.spec = spec
        self.reward_mode = reward
        self.terminate_on_success = terminate_on_success
        self.cameras = cameras
        rng_state = np.random.get_state()
        if model_seed is not None:
            np.random.seed(model_seed)
        try:
            self.env = self._make(suite, spec, cameras, camera_size, hard_reset, offscreen)
        finally:
            np.random.set_state(rng_state)
        low, _ = self.env.action_spec
        if low.shape != (spec.action_dim,):
            raise ValueError(
                f"{spec.name}: robosuite action dim {low.shape} != spec {spec.action_dim}"
            )
        self._t = 0
        self._raw: dict[str, Any] = {}

    @staticmethod
    def _make(suite, spec, cameras, camera_size, hard_reset, offscreen=False):
        return suite.make(
            spec.env_name,
            robots=spec.robot,
            has_renderer=False,
            has_offscreen_renderer=bool(cameras) or offscreen,
            use_camera_obs=bool(cameras),
            camera_names=list(cameras) or "agentview",
            camera_heights=camera_size,
            camera_widths=camera_size,
            control_freq=int(spec.control_freq),
            horizon=10 * spec.horizon,
            ignore_done=True,
            hard_reset=hard_reset,
            reward_shaping=True,
            **spec.env_kwargs,
        )

    @property
    def sim(self):
        return self.env.sim

    def _flatten(self, raw: dict[str, Any]) -> np.ndarray:
        parts = []
        for f in self.spec.obs_fields:
            v = np.asarray(raw[f.name], dtype=np.float32).reshape(-1)
            if v.size != f.size:
                raise ValueError(
                    f"{self.spec.name}: obs {f.name} has {v.size} values, spec says {f.size}"
                )
            parts.append(v)
        return np.concatenate(parts)

    def snapshot(self, camera: str = "agentview", size: int = 128) -> np.ndarray:
        """Render an RGB frame (rows top to bottom) from ``camera`` now; needs ``offscreen``
        or cameras."""
        img = self.env.sim.render(width=size, height=size, camera_name=camera)
        return np.ascontiguousarray(img[::-1])

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Start an episode. The same seed gives the same initial state.

        robosuite draws object placements and joint noise from NumPy's global RNG, so the seed
        is applied to it for the duration of the reset only.
        """
        if seed is None:
            raw = self.env.reset()
        else:
            state = np.random.get_state()
            np.random.seed(seed)
            try:
                raw = self.env.reset()
            finally:
                np.random.set_state(state)
        self._t = 0
        self._raw = raw
        return self._flatten(raw)

    def _clip(self, action) -> np.ndarray:
        return np.clip(
            np.asarray(action, dtype=np.float64), self.spec.action_low, self.spec.action_high
        )

    def step(self, action: np.ndarray, substep=None) -> StepResult:
        """One control step. ``substep(i, n)``, when given, is called before each physics
        substep ``i`` in ``1..n-1`` of the step (a real arm's servo loop between two control
        ticks); a new action it returns is applied from that substep on, as a new controller
        goal, and the step's reward and observation follow as usual."""
        action = self._clip(action)
        if substep is None:
            raw, dense, _, _ = self.env.step(action)
        else:
            raw, dense = self._step_with(action, substep)
        self._t += 1
        self._raw = raw
        success = bool(self.env._check_success())
        reward = task_reward(self.reward_mode, success, dense)
        terminated = success and self.terminate_on_success
        truncated = (not terminated) and self._t >= self.spec.horizon
        return StepResult(self._flatten(raw), reward, terminated, truncated, success, float(dense))

    def _step_with(self, action: np.ndarray, substep) -> tuple[dict, float]:
        """robosuite's ``MujocoEnv.step`` (1.5), with ``substep`` consulted between the physics
        substeps; ``policy_step`` is set again on the substep where a new action lands, so the
        controller takes it as a fresh goal from the pose it is in."""
        env = self.env
        if env.done:
            raise ValueError("executing action in terminated episode")
        env.timestep += 1
        n = int(env.control_timestep / env.model_timestep)
        policy_step = True
        for i in range(n):
            if i > 0 and (new := substep(i, n)) is not None:
                action, policy_step = self._clip(new), True
            if env.lite_physics:
                env.sim.step1()
            else:
                env.sim.forward()
            env._pre_action(action, policy_step)
            if env.lite_physics:
                env.sim.step2()
            else:
                env.sim.step()
            env._update_observables()
            policy_step = False
        env.cur_time += env.control_timestep
        dense, _, _ = env._post_action(action)
        return env._get_observations(), dense

    def render(self, camera: str | None = None) -> np.ndarray | None:
        """Last rendered image of ``camera`` (HxWx3 uint8), if cameras are on."""
        if not self.cameras:
            return None
        cam = camera or self.cameras[0]
        return np.ascontiguousarray(self._raw[f"{cam}_image"][::-1])

    @property
    def t(self) -> int:
        return self._t

    def close(self) -> None:
        self.env.close()


def make_env(task: str | TaskSpec, **kwargs: Any):
    """The task's env on its backend: :class:`TaskEnv` (robosuite) or
    :class:`robot_io.gym_env.GymTaskEnv`, with the same interface (``reset(seed)``,
    ``step(action, substep)``, ``t``, ``snapshot``, ``close``)."""
    spec = get_task(task) if isinstance(task, str) else task
    if spec.backend == "gymnasium":
        from robot_io.gym_env import GymTaskEnv

        return GymTaskEnv(spec, **kwargs)
    return TaskEnv(spec, **kwargs)
