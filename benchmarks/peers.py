"""Peer implementations for side-by-side speed benchmarks.

Each factory builds a third-party implementation (LeRobot 0.6 or stable-baselines3) at a
given size and returns a zero-argument callable that performs exactly one unit of work.
All set-up cost (network construction, buffer filling, warm-up of lazy state) is paid in
the factory, so timing the callable measures the steady-state cost only.

Everything runs on the CPU in float32. The caller is expected to have called
``torch.set_num_threads(1)`` (the ``__main__`` block below does so).

Run ``python -m benchmarks.peers`` (or this file directly) for a quick sanity check
that prints calls/s for each peer (the first LeRobot set-up time includes ~12 s of
``import lerobot``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import torch

OBS_KEY = "observation.state"  # lerobot.utils.constants.OBS_STATE
BUFFER_FILL = 10_000  # transitions put in the replay buffer for the update peers


# --------------------------------------------------------------------------- LeRobot helpers


def _make_lerobot_sac(
    obs_dim: int, action_dim: int, hidden: tuple[int, ...], num_critics: int
) -> tuple[Any, Any]:
    """Build a LeRobot ``GaussianActorPolicy`` and the ``SACAlgorithm`` that trains it.

    Mirrors ``lerobot.rl.learner.add_actor_information_and_train``: the policy config is a
    ``GaussianActorConfig`` with a state-only input feature, the algorithm config comes from
    ``make_algorithm_config("sac", ...)`` and the algorithm from ``make_algorithm``. The
    policy is built directly instead of via ``make_policy`` (which only derives the same
    features from an env/dataset config and calls the constructor). No pre/post-processor
    (normalisation) is used: the benchmarks feed already-normalised random data.

    Returns:
        ``(policy, algorithm)``; optimizers are not created yet.
    """
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.gaussian_actor import GaussianActorConfig, GaussianActorPolicy
    from lerobot.policies.gaussian_actor.configuration_gaussian_actor import (
        ActorNetworkConfig,
        CriticNetworkConfig,
    )
    from lerobot.rl.algorithms.factory import make_algorithm, make_algorithm_config

    policy_cfg = GaussianActorConfig(
        input_features={OBS_KEY: PolicyFeature(type=FeatureType.STATE, shape=(obs_dim,))},
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))},
        device="cpu",
        storage_device="cpu",
        dataset_stats=None,
        actor_network_kwargs=ActorNetworkConfig(hidden_dims=list(hidden)),
    )
    policy = GaussianActorPolicy(policy_cfg)
    algo_cfg = make_algorithm_config(
        "sac",
        num_critics=num_critics,
        critic_network_kwargs=CriticNetworkConfig(hidden_dims=list(hidden)),
        policy_config=policy_cfg,
    )
    return policy, make_algorithm(cfg=algo_cfg, policy=policy)


def _make_lerobot_buffer(
    obs_dim: int, action_dim: int, capacity: int, fill: int, seed: int = 0
) -> Any:
    """Create a state-only LeRobot ``ReplayBuffer`` and ``add`` ``fill`` random transitions.

    The constructor arguments match ``lerobot.rl.learner.initialize_replay_buffer`` for a
    fresh (non-resumed) run, including ``optimize_memory=True`` (``next_state`` is read
    from the following slot instead of being stored separately).
    """
    from lerobot.rl.buffer import ReplayBuffer

    buffer = ReplayBuffer(
        capacity=capacity,
        device="cpu",
        state_keys=[OBS_KEY],
        storage_device="cpu",
        optimize_memory=True,
    )
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(fill + 1, obs_dim, generator=gen)
    actions = torch.rand(fill, action_dim, generator=gen) * 2 - 1
    rewards = torch.randn(fill, generator=gen).tolist()
    dones = (torch.rand(fill, generator=gen) < 0.005).tolist()
    for i in range(fill):
        buffer.add(
            state={OBS_KEY: obs[i : i + 1]},
            action=actions[i : i + 1],
            reward=rewards[i],
            next_state={OBS_KEY: obs[i + 1 : i + 2]},
            done=dones[i],
            truncated=False,
        )
    return buffer


# --------------------------------------------------------------------------- LeRobot peers


def lerobot_sac_update(
    obs_dim: int = 60,
    action_dim: int = 7,
    hidden: tuple[int, ...] = (256, 256),
    num_critics: int = 2,
    batch_size: int = 256,
    seed: int = 0,
) -> Callable[[], None]:
    """One LeRobot 0.6 SAC optimisation step at UTD 1, as its learner runs it.

    Set-up: ``GaussianActorPolicy`` + ``SACAlgorithm`` (via ``make_algorithm``), put in
    ``policy.train()`` mode, ``SACAlgorithm.make_optimizers_and_scheduler()`` (what
    ``RLTrainer.__init__`` does), and a ``ReplayBuffer`` with ~10,000 random transitions
    wrapped in an ``OnlineOfflineMixer`` (online only). The batch iterator comes from
    ``SACAlgorithm.configure_data_iterator(mixer, batch_size, async_prefetch=False)``.

    Each call is ``RLTrainer.training_step()`` without the preprocessor:
    ``SACAlgorithm.update(iterator)`` pulls one batch (``ReplayBuffer.sample``) and runs
    ``_compute_loss_critic`` + backward + grad-clip + Adam step, ``_compute_loss_actor``
    step, ``_compute_loss_temperature`` step and ``_update_target_networks`` (Polyak),
    then returns ``TrainingStats`` (several ``.item()`` syncs, as in LeRobot).

    Args:
        obs_dim: Size of the ``observation.state`` vector.
        action_dim: Size of the continuous action.
        hidden: Hidden sizes of the actor MLP and of each critic head MLP.
        num_critics: Number of critics in the ensemble.
        batch_size: Transitions per update.
        seed: Torch seed for weights, data and sampling.

    Returns:
        Callable performing one full SAC update.
    """
    from lerobot.rl.data_sources.data_mixer import OnlineOfflineMixer

    torch.manual_seed(seed)
    policy, algorithm = _make_lerobot_sac(obs_dim, action_dim, hidden, num_critics)
    policy.train()
    algorithm.make_optimizers_and_scheduler()
    buffer = _make_lerobot_buffer(obs_dim, action_dim, 100_000, BUFFER_FILL, seed)
    # online_ratio=1.0 so the iterator yields full batches: with the learner's default of
    # 0.5 and no offline buffer, OnlineOfflineMixer.get_iterator yields batch_size // 2.
    mixer = OnlineOfflineMixer(online_buffer=buffer, offline_buffer=None, online_ratio=1.0)
    batches: Iterator[Any] = algorithm.configure_data_iterator(
        data_mixer=mixer, batch_size=batch_size, async_prefetch=False
    )

    def step() -> None:
        algorithm.update(batches)

    return step


def lerobot_buffer_sample(
    obs_dim: int = 60,
    action_dim: int = 7,
    capacity: int = 100_000,
    fill: int = 50_000,
    batch_size: int = 256,
) -> Callable[[], object]:
    """One ``lerobot.rl.buffer.ReplayBuffer.sample(batch_size)`` on a state-only buffer.

    The buffer is built like the learner's online buffer (``optimize_memory=True``,
    CPU storage and device) and filled with ``fill`` random transitions via ``add``.

    Args:
        obs_dim: Size of the ``observation.state`` vector.
        action_dim: Size of the action.
        capacity: Buffer capacity.
        fill: Number of random transitions added before timing.
        batch_size: Transitions per sample.

    Returns:
        Callable returning one ``BatchTransition`` dict.
    """
    torch.manual_seed(0)
    buffer = _make_lerobot_buffer(obs_dim, action_dim, capacity, fill)

    def sample() -> object:
        return buffer.sample(batch_size)

    return sample


def lerobot_select_action(
    obs_dim: int = 60, action_dim: int = 7, hidden: tuple[int, ...] = (256, 256)
) -> Callable[[], object]:
    """One LeRobot ``GaussianActorPolicy.select_action`` on a batch-1 observation.

    The policy is built as in :func:`lerobot_sac_update` and put in ``eval()`` mode, as
    ``lerobot.rl.actor`` does. The call runs under ``torch.no_grad()`` and skips the
    pre/post-processors (normalisation) the LeRobot actor wraps around it. Note that
    ``select_action`` *samples* from the tanh-Gaussian (it does not return the mean).

    Args:
        obs_dim: Size of the ``observation.state`` vector.
        action_dim: Size of the continuous action.
        hidden: Hidden sizes of the actor MLP.

    Returns:
        Callable returning a ``(1, action_dim)`` action tensor.
    """
    torch.manual_seed(0)
    policy, _ = _make_lerobot_sac(obs_dim, action_dim, hidden, num_critics=2)
    policy.eval()
    batch = {OBS_KEY: torch.randn(1, obs_dim)}

    def act() -> object:
        with torch.no_grad():
            return policy.select_action(batch)

    return act


# --------------------------------------------------------------------------- SB3 peer


def sb3_sac_train(
    obs_dim: int = 60,
    action_dim: int = 7,
    hidden: tuple[int, ...] = (256, 256),
    batch_size: int = 256,
    seed: int = 0,
) -> Callable[[], None]:
    """One stable-baselines3 SAC gradient step (``model.train(gradient_steps=1)``).

    SAC with ``MlpPolicy`` (``net_arch=list(hidden)``, ``n_critics=2``, ``ent_coef="auto"``)
    on a trivial gymnasium env with ``Box`` observations of shape ``(obs_dim,)`` and
    ``Box`` actions in ``[-1, 1]^action_dim``. Its ``ReplayBuffer`` (capacity 100,000)
    gets ~10,000 random transitions via ``replay_buffer.add``. A no-output SB3 ``Logger``
    is installed with ``set_logger`` so ``train()`` works outside ``learn()``.

    Each call is ``SAC.train(gradient_steps=1, batch_size=batch_size)``: buffer sample,
    entropy-coefficient, critic and actor updates, and the Polyak target update.

    Args:
        obs_dim: Observation size.
        action_dim: Action size.
        hidden: Hidden sizes shared by actor and critic MLPs.
        batch_size: Transitions per update.
        seed: Seed for SB3 (weights, sampling) and the random data.

    Returns:
        Callable performing one SAC update.
    """
    import gymnasium as gym
    from stable_baselines3 import SAC
    from stable_baselines3.common.logger import Logger

    class _BoxEnv(gym.Env):
        observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (action_dim,), np.float32)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            return np.zeros(obs_dim, np.float32), {}

        def step(self, action):
            return np.zeros(obs_dim, np.float32), 0.0, False, False, {}

    model = SAC(
        "MlpPolicy",
        _BoxEnv(),
        buffer_size=100_000,
        batch_size=batch_size,
        policy_kwargs={"net_arch": list(hidden), "n_critics": 2},
        device="cpu",
        seed=seed,
    )
    model.set_logger(Logger(folder=None, output_formats=[]))

    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((BUFFER_FILL + 1, 1, obs_dim), dtype=np.float32)
    actions = rng.uniform(-1, 1, (BUFFER_FILL, 1, action_dim)).astype(np.float32)
    rewards = rng.standard_normal((BUFFER_FILL, 1), dtype=np.float32)
    dones = rng.random((BUFFER_FILL, 1)) < 0.005
    for i in range(BUFFER_FILL):
        model.replay_buffer.add(obs[i], obs[i + 1], actions[i], rewards[i], dones[i], [{}])

    def step() -> None:
        model.train(gradient_steps=1, batch_size=batch_size)

    return step


# --------------------------------------------------------------------------- sanity check


def _calls_per_second(
    fn: Callable[[], object], seconds: float = 3.0, warmup_s: float = 0.5
) -> float:
    """Call ``fn`` for ``warmup_s`` seconds (at least 5 times), then time it for ``seconds``.

    Returns:
        Calls per second over the timed window.
    """
    n, start = 0, time.perf_counter()
    while n < 5 or time.perf_counter() - start < warmup_s:
        fn()
        n += 1
    n, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        fn()
        n += 1
    return n / elapsed


if __name__ == "__main__":
    torch.set_num_threads(1)
    peers: dict[str, Callable[[], Callable[[], object]]] = {
        "lerobot_sac_update": lerobot_sac_update,
        "lerobot_buffer_sample": lerobot_buffer_sample,
        "sb3_sac_train": sb3_sac_train,
        "lerobot_select_action": lerobot_select_action,
    }
    for name, factory in peers.items():
        t0 = time.perf_counter()
        fn = factory()
        setup = time.perf_counter() - t0
        rate = _calls_per_second(fn)
        print(f"{name:24s} {rate:10.1f} calls/s  {1e3 / rate:8.3f} ms/call  (setup {setup:.1f}s)")
