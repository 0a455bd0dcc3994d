"""Policy and value heads of the on-policy family, each on an MLP torso of its own.

A policy head is the acting policy, apart from the learning state (critics, optimizers,
traces), so an actor needs only its weights and :meth:`config`. Both kinds share one
interface: ``sample`` (action and log-prob), ``log_prob_entropy`` (of given actions, for the
losses), ``greedy`` (argmax / the mean) and ``to_env`` (the env's action: an index, or the
tanh-squashed mean scaled to the bounds and clipped there). The distributions are written out
(``log_softmax``, the tanh-Gaussian density of :mod:`learners.networks`) rather than built as
``torch.distributions`` objects each step: the per-step acting cost is the on-policy loop's
overhead.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from learners.networks import ObsNorm, tanh_gaussian_log_prob

ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU}
HALF_LOG_2PI_E = 0.5 * math.log(2 * math.pi * math.e)


def layer_init(layer: nn.Linear, gain: float = math.sqrt(2), ortho: bool = True) -> nn.Linear:
    """Orthogonal weights of ``gain`` and zero biases (CleanRL's ``layer_init``, SB3's
    ``ortho_init``: sqrt(2) in the torso, 0.01 on the policy output, 1 on the value output;
    Andrychowicz et al. 2021 found the small policy-output gain among the choices that matter).
    ``ortho`` False: torch's default init."""
    if ortho:
        nn.init.orthogonal_(layer.weight, gain)
        nn.init.zeros_(layer.bias)
    return layer


def mlp(
    in_dim: int,
    hidden: Sequence[int],
    out_dim: int,
    activation: str = "tanh",
    ortho: bool = True,
    out_gain: float = 1.0,
) -> nn.Sequential:
    """Linear-activation torso with a linear output layer of ``out_gain``."""
    act = ACTIVATIONS[activation]
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [layer_init(nn.Linear(in_dim, h), ortho=ortho), act()]
        in_dim = h
    layers.append(layer_init(nn.Linear(in_dim, out_dim), out_gain, ortho))
    return nn.Sequential(*layers)


class PolicyHead(nn.Module):
    """What both policy heads share: acting on numpy observations through ``greedy``,
    ``sample`` and ``to_env``, and the config fields every head has."""

    @torch.no_grad()
    def act(self, obs, deterministic: bool = True) -> np.ndarray:
        """Numpy observations ``(B, obs_dim)`` (or one, ``(obs_dim,)``) in, env actions out."""
        x = torch.as_tensor(obs, dtype=torch.float32)
        a = self.greedy(x) if deterministic else self.sample(x)[0]
        return self.to_env(a)

    def _config(self, kind: str) -> dict:
        return {
            "kind": kind,
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "hidden": list(self.hidden),
            "activation": self.activation,
        }


class CategoricalHead(PolicyHead):
    """pi(a|s) = softmax(logits(s)) over ``n_actions`` discrete actions.

    Args:
        obs_dim: observation size.
        n_actions: number of actions.
        hidden: torso sizes.
        activation: ``tanh`` or ``relu``.
        ortho_init: orthogonal init (:func:`layer_init`).
    """

    discrete = True

    def __init__(
        self,
        obs_dim: int,
        n_actions: int,
        hidden: Sequence[int] = (64, 64),
        activation: str = "tanh",
        ortho_init: bool = True,
    ):
        super().__init__()
        self.obs_dim, self.action_dim = obs_dim, n_actions
        self.hidden, self.activation, self.ortho_init = tuple(hidden), activation, ortho_init
        self.net = mlp(obs_dim, hidden, n_actions, activation, ortho_init, out_gain=0.01)

    def forward(self, obs: Tensor) -> Tensor:
        """Log-probabilities of every action, ``(B, n_actions)``."""
        return F.log_softmax(self.net(obs), dim=-1)

    def sample(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        """(actions ``(B,)`` int64, their log-probs ``(B,)``)."""
        logp = self(obs)
        a = torch.multinomial(logp.exp(), 1)
        return a.squeeze(-1), logp.gather(-1, a).squeeze(-1)

    def log_prob_entropy(self, obs: Tensor, actions: Tensor) -> tuple[Tensor, Tensor]:
        """log pi(a|s) of ``actions`` and the entropy of pi(.|s), both ``(B,)``."""
        logp = self(obs)
        entropy = -(logp.exp() * logp).sum(-1)
        return logp.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1), entropy

    def greedy(self, obs: Tensor) -> Tensor:
        """The most probable action."""
        return self.net(obs).argmax(-1)

    def to_env(self, actions: Tensor) -> np.ndarray:
        return actions.numpy()

    def config(self) -> dict:
        return self._config("categorical")


class TanhGaussianHead(PolicyHead):
    """a = tanh(u), u ~ N(mu(s), exp(log_std)), scaled onto ``[low, high]``.

    The log std is one learned vector, not a function of the state (SB3's and CleanRL's PPO;
    the SAC actor of :mod:`learners.networks` makes it state-dependent). The rollout keeps
    the pre-squash ``u``, so the log-prob of a stored action is exact (no ``atanh`` of a
    clipped action). Observations are standardised first (:class:`ObsNorm`, identity until
    set: the robot jobs' ``obs_norm``), so an exported head acts on raw observations.

    Args:
        obs_dim: observation size.
        action_dim: action size.
        hidden: torso sizes.
        activation: ``tanh`` or ``relu``.
        ortho_init: orthogonal init (:func:`layer_init`).
        log_std_init: initial log std. 0 in SB3 (std 1).
        low, high: the env's action bounds.
    """

    discrete = False

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden: Sequence[int] = (64, 64),
        activation: str = "tanh",
        ortho_init: bool = True,
        log_std_init: float = 0.0,
        low: float | Sequence[float] = -1.0,
        high: float | Sequence[float] = 1.0,
    ):
        super().__init__()
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.hidden, self.activation, self.ortho_init = tuple(hidden), activation, ortho_init
        self.obs_norm = ObsNorm(obs_dim)
        self.net = mlp(obs_dim, hidden, action_dim, activation, ortho_init, out_gain=0.01)
        self.log_std = nn.Parameter(torch.full((action_dim,), float(log_std_init)))
        self.register_buffer(
            "low", torch.as_tensor(low, dtype=torch.float32).expand(action_dim).clone()
        )
        self.register_buffer(
            "high", torch.as_tensor(high, dtype=torch.float32).expand(action_dim).clone()
        )

    def forward(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        """(mean of u ``(B, A)``, log std broadcast to it)."""
        mean = self.greedy(obs)
        return mean, self.log_std.expand_as(mean)

    def sample(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        """(pre-squash samples u ``(B, A)``, log pi(tanh u) ``(B,)``: the density of tanh u on
        [-1, 1]; the affine map onto the bounds adds a constant, which no loss sees)."""
        mean, log_std = self(obs)
        z = torch.randn_like(mean)
        u = mean + log_std.exp() * z
        return u, tanh_gaussian_log_prob(z, u, log_std)

    def log_prob_entropy(self, obs: Tensor, actions: Tensor) -> tuple[Tensor, Tensor]:
        """log pi(tanh u) of the pre-squash ``actions`` u, and the entropy of the Gaussian on
        u (closed form; an upper bound of the squashed distribution's, which has none: SB3
        falls back to -log pi there)."""
        mean, log_std = self(obs)
        z = (actions - mean) / log_std.exp()
        entropy = (log_std + HALF_LOG_2PI_E).sum(-1)
        return tanh_gaussian_log_prob(z, actions, log_std), entropy

    def greedy(self, obs: Tensor) -> Tensor:
        """The mean of u (its tanh is the deterministic action)."""
        return self.net(self.obs_norm(obs))

    def to_env(self, actions: Tensor) -> np.ndarray:
        """tanh(u) scaled onto [low, high], clipped there (float error at the bounds)."""
        a = self.low + 0.5 * (torch.tanh(actions) + 1.0) * (self.high - self.low)
        return torch.maximum(torch.minimum(a, self.high), self.low).numpy()

    def config(self) -> dict:
        return {
            **self._config("tanh_gaussian_ppo"),
            "low": self.low.tolist(),
            "high": self.high.tolist(),
        }


PolicyHead = CategoricalHead | TanhGaussianHead


def build_policy(config: dict) -> PolicyHead:
    """An (untrained) policy head of the shape ``config`` (from ``head.config()``) describes;
    load its state dict to act."""
    kw = {"hidden": config["hidden"], "activation": config["activation"]}
    if config["kind"] == "categorical":
        return CategoricalHead(config["obs_dim"], config["action_dim"], **kw)
    if config["kind"] == "tanh_gaussian_ppo":
        return TanhGaussianHead(
            config["obs_dim"], config["action_dim"], low=config["low"], high=config["high"], **kw
        )
    raise ValueError(f"unknown policy kind {config['kind']!r}")


class ValueHead(nn.Module):
    """V(s), ``(B,)``: the critic of PPO, A2C, REINFORCE's learned baseline, TD(lambda);
    observations standardised as the policy's (:class:`ObsNorm`, identity until set)."""

    def __init__(self, obs_dim: int, hidden=(64, 64), activation="tanh", ortho_init=True):
        super().__init__()
        self.obs_norm = ObsNorm(obs_dim)
        self.net = mlp(obs_dim, hidden, 1, activation, ortho_init, out_gain=1.0)

    def forward(self, obs: Tensor) -> Tensor:
        return self.net(self.obs_norm(obs)).squeeze(-1)


class QHead(nn.Module):
    """Q(s, .) for every discrete action, ``(B, n_actions)``: the Q actor-critic's critic."""

    def __init__(
        self, obs_dim: int, n_actions: int, hidden=(64, 64), activation="tanh", ortho_init=True
    ):
        super().__init__()
        self.net = mlp(obs_dim, hidden, n_actions, activation, ortho_init, out_gain=1.0)

    def forward(self, obs: Tensor) -> Tensor:
        return self.net(obs)
