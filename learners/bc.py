"""Behaviour cloning baseline: the SAC actor network regressed onto demonstration actions.

Same network and size as the SAC actor (so results can be shown side by side, as in the
HIL-SERL paper's table); trained offline on the demo buffer only.
"""

from __future__ import annotations

from typing import Annotated, Literal

import torch
from pydantic import ConfigDict, Field

from learners.buffer import Batch
from learners.networks import TanhGaussianActor
from robot_io.strict import Config


class BCConfig(Config):
    """Behaviour cloning on the demos alone (``"learner": {"algo": "bc"}``): offline, so the
    job's ``steps`` count gradient steps. Each default names where it comes from."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True)

    algo: Literal["bc"] = "bc"
    """Behaviour cloning: the SAC actor's network regressed onto the demonstrated actions."""
    hidden: tuple[Annotated[int, Field(ge=1, le=4096)], ...] = Field((256, 256), min_length=1)
    """Hidden sizes: the SAC actor's, so BC and SAC differ only in how they learn."""
    lr: float = Field(3e-4, ge=0, le=1)
    """Adam learning rate, as for the SAC actor (SB3, HIL-SERL)."""
    batch_size: int = Field(256, ge=1, le=65_536)
    """Batch size. HIL-SERL's BC baseline and LeRobot use 256."""
    weight_decay: float = Field(0.0, ge=0)
    """Adam weight decay. None in HIL-SERL's BC."""
    obs_norm: bool = True
    """Standardise observations by the demos' per-feature stats, as the SAC learner does."""


TARGET_LIMIT = 0.98
"""Demonstrated actions are clamped to +-0.98 before regression: a tanh policy cannot reach
+-1 (the scripted gripper command), and chasing it drives the pre-tanh mean, and with it
|log pi|, without bound."""


def bc_target(action: torch.Tensor) -> torch.Tensor:
    """The demonstrated action as regression target: clamped to +-TARGET_LIMIT."""
    return action.clamp(-TARGET_LIMIT, TARGET_LIMIT)


def bc_mse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Sum-over-dimensions squared error against the clamped target, batch mean."""
    return ((pred - bc_target(target)) ** 2).sum(-1).mean()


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

    def networks(self) -> list[torch.nn.Module]:
        return [self.actor]

    def update(self, batch: Batch) -> dict[str, float]:
        loss = bc_loss(self.actor, batch)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.num_updates += 1
        return {"bc_loss": float(loss.detach())}

    def state_dicts(self) -> dict[str, dict]:
        return {
            "actor": self.actor.state_dict(),
            "train_state": {
                "opt": self.opt.state_dict(),
                "num_updates": self.num_updates,
                "config": self.cfg.model_dump(mode="json"),
            },
        }

    def load_state_dicts(self, d: dict[str, dict]) -> None:
        self.actor.load_state_dict(d["actor"])
        self.opt.load_state_dict(d["train_state"]["opt"])
        self.num_updates = d["train_state"]["num_updates"]
