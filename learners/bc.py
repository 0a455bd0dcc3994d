"""Behaviour cloning baseline: the SAC actor network regressed onto demonstration actions.

Same network and size as the SAC actor (so results can be shown side by side, as in the
HIL-SERL paper's table); trained offline on the demo buffer only.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch

from learners.buffer import Batch
from learners.networks import TanhGaussianActor


@dataclass
class BCConfig:
    """BC hyper-parameters; each default names where it comes from."""

    hidden: tuple[int, ...] = (256, 256)
    """Hidden sizes: the SAC actor's, so BC and SAC differ only in how they learn."""
    lr: float = 3e-4
    """Adam learning rate, as for the SAC actor (SB3, HIL-SERL)."""
    batch_size: int = 256
    """Batch size. HIL-SERL's BC baseline and LeRobot use 256."""
    steps: int = 20_000
    """Gradient steps: the fixed budget of the lift benchmark. Measured there (20 demos), success
    peaks at 2.5k-5k steps (80-90%) and overfitting brings it to 30-60% by 20k; early stopping
    on a held-out episode is not implemented yet."""
    weight_decay: float = 0.0
    """Adam weight decay. None in HIL-SERL's BC."""

    def to_dict(self) -> dict:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d


TARGET_LIMIT = 0.98
"""Demonstrated actions are clamped to +-0.98 before regression: a tanh policy cannot reach
+-1 (the scripted gripper command), and chasing it drives the pre-tanh mean, and with it
|log pi|, without bound."""


def bc_target(action: torch.Tensor) -> torch.Tensor:
    """The demonstrated action as regression target: clamped to +-TARGET_LIMIT."""
    return action.clamp(-TARGET_LIMIT, TARGET_LIMIT)


def bc_errors(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-row sum-over-dimensions squared error against the clamped target."""
    return ((pred - bc_target(target)) ** 2).sum(-1)


def bc_mse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """:func:`bc_errors`, batch mean."""
    return bc_errors(pred, target).mean()


def bc_nll(actor: TanhGaussianActor, obs: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Negative log-likelihood of the clamped demonstrated action under pi(.|s): unlike the
    MSE it also fits the policy's spread to the demonstrations' own, so the exploration of the
    first online episodes looks like the demonstrator rather than like an untrained std."""
    mean, log_std = actor.dist_params(obs)
    a = bc_target(target)
    u = torch.atanh(a)
    logp = (-0.5 * ((u - mean) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(
        -1
    )
    return -(logp - torch.log1p(-(a**2)).sum(-1)).mean()


def bc_loss(actor: TanhGaussianActor, batch: Batch) -> torch.Tensor:
    """Mean squared error between tanh(mu(s)) and the demonstrated action."""
    return bc_mse(actor(batch.obs), batch.action)


class BC:
    """Behaviour cloning learner.

    Args:
        obs_dim: observation size.
        action_dim: action size.
        cfg: hyper-parameters.
    """

    def __init__(self, obs_dim: int, action_dim: int, cfg: BCConfig | None = None):
        self.cfg = cfg = cfg or BCConfig()
        self.actor = TanhGaussianActor(obs_dim, action_dim, cfg.hidden)
        self.opt = torch.optim.Adam(
            self.actor.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay
        )
        self.num_updates = 0

    def update(self, batch: Batch) -> dict[str, float]:
        loss = bc_loss(self.actor, batch)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.num_updates += 1
        return {"bc_loss": float(loss.detach())}
