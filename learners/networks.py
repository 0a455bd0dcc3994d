"""Networks: a tanh-Gaussian actor and a critic ensemble fused into batched matmuls.

The critic ensemble keeps every member's weights stacked as ``(E, in, out)`` tensors so that
one ``baddbmm`` evaluates all members; it takes an explicit parameter list so the actor step
can use detached critic weights (no weight gradients are computed there at all).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0  # CleanRL / SpinUp bounds for tanh-squashed log std
LOG_STD_HALF_RANGE = 0.5 * (LOG_STD_MAX - LOG_STD_MIN)


def squashed_log_std(t: Tensor) -> Tensor:
    """The actor's log std from ``t``, the tanh of its raw log-std output: [-1, 1] mapped
    onto [LOG_STD_MIN, LOG_STD_MAX]."""
    return LOG_STD_MIN + LOG_STD_HALF_RANGE * (t + 1)


def tanh_gaussian_log_prob(z: Tensor, u: Tensor, log_std: Tensor) -> Tensor:
    """log pi(tanh(u)) for ``u ~ N(mean, std)``, ``z = (u - mean) / std``: log N(u) minus
    log|d tanh(u)/du|, the latter in the stable form of SpinUp / CleanRL. Summed over the
    last dimension."""
    log_prob = (-0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
    return log_prob - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)


def mlp(sizes: Sequence[int], layer_norm: bool = False) -> nn.Sequential:
    """Linear-ReLU stack (optionally Linear-LayerNorm-ReLU) with no activation on the output."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            if layer_norm:
                layers.append(nn.LayerNorm(sizes[i + 1]))
            layers.append(nn.ReLU(inplace=True))  # Linear/LayerNorm do not save their output
    return nn.Sequential(*layers)


OBS_SCALE_FLOOR = 0.01
"""Smallest per-feature scale of the observation standardisation: features that hardly vary
in the demos (the cube's height on the table, a quaternion component) would otherwise be
blown up by a tiny std as soon as they move online."""


def obs_stats(obs, floor: float = OBS_SCALE_FLOOR) -> tuple[Tensor, Tensor]:
    """(mean, max(std, floor)) per feature of an (N, obs_dim) array: the standardisation of
    :class:`ObsNorm`, computed from the demos (LeRobot normalises state the same way, from
    its dataset's stats)."""
    o = torch.as_tensor(obs, dtype=torch.float32)
    return o.mean(0), o.std(0, correction=0).clamp(min=floor)


class ObsNorm(nn.Module):
    """``(obs - loc) / scale`` with fixed buffers (identity until :meth:`set` is called).

    The buffers are part of the state dict, so an exported actor carries its own
    standardisation and acts on raw observations. State dicts from before it existed load as
    the identity."""

    def __init__(self, obs_dim: int):
        super().__init__()
        self.register_buffer("loc", torch.zeros(obs_dim))
        self.register_buffer("scale", torch.ones(obs_dim))
        self._register_load_state_dict_pre_hook(self._fill_missing)

    def _fill_missing(self, state_dict, prefix, *args) -> None:
        for name in ("loc", "scale"):
            state_dict.setdefault(prefix + name, getattr(self, name).detach().clone())

    @torch.no_grad()
    def set(self, loc: Tensor, scale: Tensor) -> None:
        self.loc.copy_(loc)
        self.scale.copy_(scale)

    def forward(self, obs: Tensor) -> Tensor:
        return (obs - self.loc) / self.scale


def set_obs_norm(modules, loc: Tensor, scale: Tensor) -> None:
    """Set every :class:`ObsNorm` inside ``modules`` (actors, critics, their targets)."""
    for m in modules:
        for sub in m.modules():
            if isinstance(sub, ObsNorm):
                sub.set(loc, scale)


class TanhGaussianActor(nn.Module):
    """pi(a|s) = tanh(N(mu(s), sigma(s))): the acting policy, kept apart from the critics.

    Args:
        obs_dim: observation size.
        action_dim: action size (actions in [-1, 1]).
        hidden: hidden layer sizes.
        layer_norm: LayerNorm after each hidden layer.
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden: Sequence[int] = (256, 256),
        layer_norm: bool = False,
    ):
        super().__init__()
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.hidden, self.layer_norm = tuple(hidden), layer_norm
        self.obs_norm = ObsNorm(obs_dim)
        self.net = mlp([obs_dim, *hidden, 2 * action_dim], layer_norm)

    def _out(self, obs: Tensor) -> Tensor:
        """The network's output; under bf16 autocast its last layer runs in fp32, so means,
        stds and log-probs keep fp32 precision."""
        x = self.obs_norm(obs)
        if not torch.is_autocast_enabled(x.device.type):
            return self.net(x)
        for i in range(len(self.net) - 1):
            x = self.net[i](x)
        with torch.autocast(x.device.type, enabled=False):
            return self.net[-1](x.float())

    def dist_params(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        mean, log_std = self._out(obs).chunk(2, dim=-1)
        return mean, squashed_log_std(torch.tanh(log_std))

    def sample(self, obs: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Reparameterised sample. Returns (action, log_prob, deterministic action)."""
        mean, log_std = self.dist_params(obs)
        std = log_std.exp()
        u = mean + std * torch.randn_like(mean)
        log_prob = tanh_gaussian_log_prob((u - mean) / std, u, log_std)
        return torch.tanh(u), log_prob, torch.tanh(mean)

    def forward(self, obs: Tensor) -> Tensor:
        """Deterministic action tanh(mu(s))."""
        mean, _ = self._out(obs).chunk(2, dim=-1)
        return torch.tanh(mean)

    @torch.no_grad()
    def act(self, obs, deterministic: bool = True):
        """One numpy observation in, one numpy action out (batch 1, fp32, no autograd)."""
        x = torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0)
        a = self(x) if deterministic else self.sample(x)[0]
        return a[0].numpy()

    def config(self) -> dict:
        return {
            "kind": "tanh_gaussian",
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "hidden": list(self.hidden),
            "layer_norm": self.layer_norm,
        }


GRIPPER_COMMANDS = (-1.0, 0.0, 1.0)
"""The discrete gripper commands of :class:`GraspCritic`, by index: open, hold, close. A
robosuite gripper moves by ``sign(a)`` a step (``PandaGripper.format_action``), so these
three are every command it distinguishes."""


def gripper_index(a: Tensor) -> Tensor:
    """The :data:`GRIPPER_COMMANDS` index of continuous gripper commands: ``sign(a) + 1``, as
    the robosuite gripper reads them (HIL-SERL rounds; its commands are already -1, 0, 1)."""
    return (torch.sign(a) + 1).long()


class GraspCritic(nn.Module):
    """Q(s, g) for the three gripper commands (HIL-SERL's grasp critic, a DQN head): the
    gripper acts by ``argmax_g Q(s, g)``, apart from the continuous actor.

    Args:
        obs_dim: observation size.
        hidden: hidden layer sizes.
        layer_norm: LayerNorm after each hidden layer (as the critics).
    """

    def __init__(self, obs_dim: int, hidden: Sequence[int] = (256, 256), layer_norm: bool = True):
        super().__init__()
        self.obs_dim, self.hidden, self.layer_norm = obs_dim, tuple(hidden), layer_norm
        self.obs_norm = ObsNorm(obs_dim)
        self.net = mlp([obs_dim, *hidden, len(GRIPPER_COMMANDS)], layer_norm)

    def forward(self, obs: Tensor) -> Tensor:
        """Q-values, shape (B, 3)."""
        return self.net(self.obs_norm(obs))

    def command(self, obs: Tensor) -> Tensor:
        """The greedy gripper command (-1, 0 or 1) per row, shape (B, 1)."""
        commands = torch.tensor(GRIPPER_COMMANDS, device=obs.device)
        return commands[self(obs).argmax(-1)].unsqueeze(-1)


class HybridActor(nn.Module):
    """The acting policy of SAC with a grasp critic: the tanh-Gaussian actor moves the arm
    (every action but the last) and the grasp critic's greedy command drives the gripper
    (the last), in sampled and deterministic acting alike (HIL-SERL's ``sample_actions``).
    It holds the two modules themselves, so an optimizer step on either shows through."""

    def __init__(self, arm: TanhGaussianActor, grasp: GraspCritic):
        super().__init__()
        self.arm, self.grasp = arm, grasp
        self.obs_dim, self.action_dim = arm.obs_dim, arm.action_dim + 1

    def forward(self, obs: Tensor) -> Tensor:
        """Deterministic action: tanh(mu(s)) for the arm, the greedy gripper command."""
        return torch.cat([self.arm(obs), self.grasp.command(obs)], dim=-1)

    @torch.no_grad()
    def act(self, obs, deterministic: bool = True):
        x = torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0)
        arm = self.arm(x) if deterministic else self.arm.sample(x)[0]
        return torch.cat([arm, self.grasp.command(x)], dim=-1)[0].numpy()

    def config(self) -> dict:
        g = self.grasp
        return {"kind": "hybrid_gripper", "obs_dim": self.obs_dim, "action_dim": self.action_dim,
                "arm": self.arm.config(),
                "grasp": {"hidden": list(g.hidden), "layer_norm": g.layer_norm}}  # fmt: skip


def build_actor(config: dict) -> TanhGaussianActor | HybridActor:
    """An (untrained) actor of the shape ``config`` (from ``actor.config()``) describes."""
    kind = config.get("kind", "tanh_gaussian")
    if kind == "hybrid_gripper":
        g = config["grasp"]
        grasp = GraspCritic(config["obs_dim"], g["hidden"], g["layer_norm"])
        return HybridActor(build_actor(config["arm"]), grasp)
    if kind != "tanh_gaussian":
        raise ValueError(f"unknown actor kind {kind!r}")
    return TanhGaussianActor(
        config["obs_dim"], config["action_dim"], config["hidden"], config["layer_norm"]
    )


def bias_relu_(z: Tensor, bias: Tensor) -> Tensor:
    """``relu(z + bias)`` in place, in one pass over ``z`` for fp32 on the CPU (aten's
    ``_add_relu_``, which has no CUDA or bf16 kernel). Not for tensors autograd records."""
    if z.device.type == "cpu" and z.dtype == torch.float32:
        return torch.ops.aten._add_relu_(z, bias)
    return z.add_(bias).relu_()


class CriticEnsemble(nn.Module):
    """E independent Q(s, a) networks evaluated together.

    Args:
        obs_dim: observation size.
        action_dim: action size.
        hidden: hidden layer sizes.
        num_members: ensemble size E.
        layer_norm: LayerNorm (with per-member scale and shift) after each hidden layer, as
            in RLPD (Ball et al. 2023).
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden: Sequence[int] = (256, 256),
        num_members: int = 2,
        layer_norm: bool = True,
    ):
        super().__init__()
        self.num_members, self.layer_norm = num_members, layer_norm
        self.obs_norm = ObsNorm(obs_dim)
        sizes = [obs_dim + action_dim, *hidden, 1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        self.ln_scales = nn.ParameterList()
        self.ln_shifts = nn.ParameterList()
        for i in range(len(sizes) - 1):
            fan_in, fan_out = sizes[i], sizes[i + 1]
            bound = 1 / math.sqrt(fan_in)  # nn.Linear's default init, per member
            self.weights.append(
                nn.Parameter(torch.empty(num_members, fan_in, fan_out).uniform_(-bound, bound))
            )
            self.biases.append(
                nn.Parameter(torch.empty(num_members, 1, fan_out).uniform_(-bound, bound))
            )
            if layer_norm and i < len(sizes) - 2:
                self.ln_scales.append(nn.Parameter(torch.ones(num_members, 1, fan_out)))
                self.ln_shifts.append(nn.Parameter(torch.zeros(num_members, 1, fan_out)))

    def param_groups(self) -> tuple[list[Tensor], list[Tensor], list[Tensor], list[Tensor]]:
        return list(self.weights), list(self.biases), list(self.ln_scales), list(self.ln_shifts)

    def forward(self, obs: Tensor, action: Tensor, params=None) -> Tensor:
        """Q-values of every member, shape (E, B).

        Args:
            params: (weights, biases, ln_scales, ln_shifts) to use instead of this module's
                own, e.g. detached ones for the actor loss.
        """
        w, b, g, s = params if params is not None else self.param_groups()
        x = torch.cat([self.obs_norm(obs), action], dim=-1)
        # Every layer is one baddbmm; the input is shared by the members through a stride-0
        # expand, not copied. (torch.matmul's broadcasting of (B, in) @ (E, in, h) copies
        # (E, B, h) tensors in forward and backward: measured, 3 copies per SAC update.)
        h = x.expand(self.num_members, *x.shape) if x.dim() == 2 else x
        last = len(w) - 1
        dev = x.device.type
        fused = not (self.layer_norm or torch.is_grad_enabled() or torch.is_autocast_enabled(dev))
        for i in range(last):
            if fused:  # inference in fp32
                h = bias_relu_(torch.bmm(h, w[i]), b[i])
                continue
            h = torch.baddbmm(b[i], h, w[i])
            if self.layer_norm:  # the affine in the activations' dtype (bf16 under autocast)
                h = torch.addcmul(s[i].to(h.dtype), F.layer_norm(h, h.shape[-1:]), g[i].to(h.dtype))
            h = F.relu(h, inplace=True)  # safe: baddbmm and addcmul do not save their output
        if torch.is_autocast_enabled(h.device.type):  # Q-values in fp32 precision
            with torch.autocast(h.device.type, enabled=False):
                return torch.baddbmm(b[last], h.float(), w[last]).squeeze(-1)
        return torch.baddbmm(b[last], h, w[last]).squeeze(-1)
