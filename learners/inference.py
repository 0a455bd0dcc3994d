"""Batch-1 policy inference in numpy, for the actor process.

The actor runs its policy once per robot step, right after it has waited several
milliseconds for the robot's observation. After such a wait the CPU runs cold, and the cost
of a call grows with the number of operations it dispatches. Timed inside the actor loop
of one ``benchmarks.link`` round (lift, 2-core machine), a torch ``act`` took 0.53 ms, against
0.10 ms back to back. ``python -m benchmarks.link`` (inference, idle penalty) sleeps 6 ms
before each call: torch ``act`` took 0.40-0.60 ms there, and this module's ``act`` 0.10-0.13
ms. Back to back they took 0.11-0.12 ms and 0.016 ms. A torch call dispatches about 25
operators; this module makes three BLAS matrix-vector products and a few ufunc calls.

:func:`fast_policy` wraps an actor module when it can and returns the module unchanged
otherwise. The numpy arrays are views of the module's CPU fp32 tensors, not copies. An
optimizer step or ``load_state_dict`` on the module, both in place, show through at once.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn

from learners.networks import (
    GRIPPER_COMMANDS,
    HybridActor,
    TanhGaussianActor,
    build_actor,
    squashed_log_std,
)
from learners.onpolicy.heads import TanhGaussianHead
from learners.onpolicy.heads import build_policy as build_head

if TYPE_CHECKING:
    from robot_io.messages import PolicyWeights


def _view(t: torch.Tensor) -> np.ndarray:
    return t.detach().numpy()


def supports(actor: nn.Module) -> bool:
    """A tanh-Gaussian actor (SAC's, with or without a grasp critic, or PPO's) whose tensors
    are fp32 on the CPU."""
    if type(actor) not in (TanhGaussianActor, HybridActor, TanhGaussianHead):
        return False
    return all(
        t.device.type == "cpu" and t.dtype == torch.float32 for t in actor.state_dict().values()
    )


class _NumpyMLP:
    """A module's ``net(obs_norm(obs))`` (Linear, LayerNorm and ReLU layers) at batch 1, in
    numpy, on views of its tensors."""

    def __init__(self, module: nn.Module):
        self.loc, self.scale = _view(module.obs_norm.loc), _view(module.obs_norm.scale)
        # (kind, arrays): "linear" (weight (out, in), bias), "ln" (weight, bias, eps), "relu"
        self.layers: list[tuple] = []
        for m in module.net:
            if isinstance(m, nn.Linear):
                self.layers.append(("linear", _view(m.weight), _view(m.bias)))
            elif isinstance(m, nn.LayerNorm):
                self.layers.append(("ln", _view(m.weight), _view(m.bias), m.eps))
            elif isinstance(m, nn.ReLU):
                self.layers.append(("relu",))
            else:
                raise TypeError(f"no numpy form for {type(m).__name__}")

    def __call__(self, obs) -> np.ndarray:
        x = (np.asarray(obs, dtype=np.float32) - self.loc) / self.scale
        for layer in self.layers:
            kind = layer[0]
            if kind == "linear":
                x = layer[1] @ x
                x += layer[2]
            elif kind == "relu":
                np.maximum(x, 0.0, out=x)
            else:  # LayerNorm over the features, as torch's (biased variance)
                _, w, b, eps = layer
                x = x - x.mean()
                x *= w / np.sqrt(np.dot(x, x) / x.size + eps)
                x += b
        return x


class NumpyActor:
    """``act(obs, deterministic)`` of a :class:`TanhGaussianActor`, in numpy.

    The deterministic action is ``tanh(mean)``, as ``TanhGaussianActor.act``; a sample is
    ``tanh(mean + std * eps)`` with ``eps`` drawn from ``rng``, a numpy Generator (torch's
    ``act`` draws from torch's RNG instead), and ``std`` the actor's own, or ``explore_std``
    where one is given (``SACConfig.explore_std``). It holds views of the module's tensors,
    so a change to them in place shows through.
    """

    def __init__(self, actor: TanhGaussianActor, rng: np.random.Generator | None = None,
                 explore_std: float | None = None):  # fmt: skip
        self.action_dim = actor.action_dim
        self.rng = rng if rng is not None else np.random.default_rng()
        self.explore_std = explore_std
        self.mlp = _NumpyMLP(actor)

    def _out(self, obs) -> np.ndarray:
        return self.mlp(obs)

    def mean_std(self, obs) -> tuple[np.ndarray, np.ndarray]:
        """The pre-tanh Gaussian's mean and std (as ``TanhGaussianActor.dist_params``)."""
        out = self._out(obs)
        n = self.action_dim
        return out[:n], np.exp(squashed_log_std(np.tanh(out[n:])))

    def act(self, obs, deterministic: bool = True) -> np.ndarray:
        if deterministic:
            return np.tanh(self._out(obs)[: self.action_dim])
        if self.explore_std is None:
            mean, std = self.mean_std(obs)
        else:
            mean, std = self._out(obs)[: self.action_dim], np.float32(self.explore_std)
        eps = self.rng.standard_normal(self.action_dim, dtype=np.float32)
        return np.tanh(mean + std * eps)


class NumpyHybridActor:
    """``act(obs, deterministic)`` of a :class:`~learners.networks.HybridActor`, in numpy:
    the arm as :class:`NumpyActor`, the gripper the grasp critic's greedy command."""

    def __init__(self, actor: HybridActor, rng: np.random.Generator | None = None,
                 explore_std: float | None = None):  # fmt: skip
        self.action_dim = actor.action_dim
        self.arm = NumpyActor(actor.arm, rng, explore_std)
        self.grasp = _NumpyMLP(actor.grasp)
        self.commands = np.asarray(GRIPPER_COMMANDS, dtype=np.float32)

    def act(self, obs, deterministic: bool = True) -> np.ndarray:
        g = self.commands[int(np.argmax(self.grasp(obs)))]
        return np.append(self.arm.act(obs, deterministic), g).astype(np.float32)


class NumpyGaussianHead:
    """``act(obs, deterministic)`` and ``sample(obs)`` of PPO's
    :class:`~learners.onpolicy.heads.TanhGaussianHead`, in numpy, on views of its tensors
    (an optimizer step on the module shows through). The deterministic action is the tanh of
    the mean; a sample draws ``u ~ N(mean, exp(log_std))`` from ``rng``; both are scaled onto
    the head's bounds as its ``to_env``."""

    def __init__(self, head: TanhGaussianHead, rng: np.random.Generator | None = None):
        self.action_dim = head.action_dim
        self.rng = rng if rng is not None else np.random.default_rng()
        self.log_std, self.low, self.high = (_view(t) for t in (head.log_std, head.low, head.high))
        self.loc, self.scale = _view(head.obs_norm.loc), _view(head.obs_norm.scale)
        self.layers = [
            (_view(m.weight), _view(m.bias)) if isinstance(m, nn.Linear) else type(m).__name__
            for m in head.net
        ]

    def mean(self, obs) -> np.ndarray:
        x = (np.asarray(obs, dtype=np.float32) - self.loc) / self.scale
        for layer in self.layers:
            if not isinstance(layer, str):
                x = layer[0] @ x + layer[1]
            elif layer == "Tanh":
                x = np.tanh(x)
            else:  # ReLU
                x = np.maximum(x, 0.0)
        return x

    def to_env(self, u: np.ndarray) -> np.ndarray:
        a = self.low + 0.5 * (np.tanh(u) + 1.0) * (self.high - self.low)
        return np.clip(a, self.low, self.high)

    def sample(self, obs) -> tuple[np.ndarray, np.ndarray]:
        """(the pre-squash draw u, the env action)."""
        eps = self.rng.standard_normal(self.action_dim, dtype=np.float32)
        u = self.mean(obs) + np.exp(self.log_std) * eps
        return u, self.to_env(u)

    def act(self, obs, deterministic: bool = True) -> np.ndarray:
        return self.to_env(self.mean(obs)) if deterministic else self.sample(obs)[1]


def fast_policy(actor: nn.Module, rng: np.random.Generator | None = None,
                explore_std: float | None = None):  # fmt: skip
    """The numpy form of ``actor`` where :func:`supports` says there is one, else ``actor``
    itself. Either has ``act(obs, deterministic)``. ``explore_std`` (SAC's actor only):
    sampled actions at that fixed std (:class:`NumpyActor`); an actor without a numpy form
    then refuses, so no job explores otherwise than its config says."""
    if type(actor) is TanhGaussianHead:
        return NumpyGaussianHead(actor, rng) if supports(actor) else actor
    if not supports(actor):
        if explore_std is not None:
            raise ValueError(f"explore_std needs a CPU fp32 actor, not this {type(actor).__name__}")
        return actor
    cls = NumpyHybridActor if type(actor) is HybridActor else NumpyActor
    return cls(actor, rng, explore_std)


def build_policy(config: dict) -> nn.Module:
    """An (untrained) policy of the shape ``config`` (a policy's ``config()``) describes,
    whichever learner made it: SAC's actor or an on-policy head."""
    if config.get("kind", "tanh_gaussian") in ("tanh_gaussian", "hybrid_gripper"):
        return build_actor(config)
    return build_head(config)


def load_policy(msg: PolicyWeights, into: nn.Module | None = None):
    """The actor module ``msg`` carries. With ``into``, a module of the same configuration,
    its weights are overwritten in place instead, so views of them, as
    :mod:`learners.inference` holds, stay valid. No module is built: for the default actor,
    0.22 ms instead of 1.09 ms back to back (and 1.6-1.8 ms a swap inside the actor loop)."""
    from safetensors.torch import load

    if into is not None and into.config() == msg.config:
        with torch.no_grad():
            into.load_state_dict(load(msg.data))
        return into
    actor = build_policy(msg.config)
    actor.load_state_dict(load(msg.data))
    actor.eval().requires_grad_(False)
    return actor
