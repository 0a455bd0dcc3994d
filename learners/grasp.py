"""HIL-SERL's grasp critic, the parts apart from the network (``networks.GraspCritic``): its
double-DQN loss with DQfD's margin, and the gripper penalty's rule (which commands change what
the gripper does, read off the observation). :class:`learners.sac.SAC` calls them with
``gripper_critic``."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import Tensor

from learners.buffer import Batch
from learners.networks import gripper_index
from robot_io.spec import GripperSense

if TYPE_CHECKING:
    from learners.sac import SAC


def grasp_loss(sac: SAC, batch: Batch) -> tuple[Tensor, Tensor]:
    """The grasp critic's double-DQN TD error plus DQfD's margin loss on the offline rows;
    ``batch`` holds the full actions (the gripper's the last). Returns (loss, TD part)."""
    idx = gripper_index(batch.action[:, -1]).unsqueeze(-1)
    with torch.no_grad():
        best = sac.grasp(batch.next_obs).argmax(-1, keepdim=True)
        q_next = sac.grasp_target(batch.next_obs).gather(-1, best).squeeze(-1)
        reward = batch.reward
        if sac.cfg.grasp_penalty:  # SAC refuses a penalty without gripper_changes
            changed = sac.gripper_changes(batch.obs, idx[:, 0])
            reward = reward + sac.cfg.grasp_penalty * changed.to(reward.dtype)
        target = reward + sac.cfg.gamma * (1.0 - batch.done) * q_next
    q = sac.grasp(batch.obs)
    taken = q.gather(-1, idx).squeeze(-1)
    td = (taken - target).square().mean()
    k, m = batch.num_offline, sac.cfg.gripper_margin
    if not (k and m):
        return td, td
    margins = m * (1.0 - F.one_hot(idx[:k, 0], q.shape[-1]).to(q.dtype))
    large_margin = ((q[:k] + margins).max(-1).values - taken[:k]).mean()
    return td + large_margin, td


def gripper_changes(sense: GripperSense, slices: dict[str, slice]):
    """``changes(obs, idx)``: which rows' gripper command (``gripper_index``: 0 open, 1 hold,
    2 close) changes what the gripper does. gym-hil's ``GripperPenaltyWrapper`` costs a
    close while the gripper is open and an open while it is closed; a robosuite gripper
    also moves a step per command, so a command against the fingers' motion (a reversal) is
    a change too. At rest the gripper is opening when open, closing when closed (``sense``);
    moving, it is doing what its gap's speed says. "Hold" changes nothing."""
    qpos, qvel = slices[sense.qpos], slices[sense.qvel]

    def changes(obs: Tensor, idx: Tensor) -> Tensor:
        gap = obs[:, qpos.start] - obs[:, qpos.start + 1]
        speed = obs[:, qvel.start] - obs[:, qvel.start + 1]
        rest = speed.abs() < sense.rest_speed  # both fingers moving alike: the hand moves
        opening = torch.where(rest, gap >= sense.open_gap, speed > 0)
        return ((idx == 2) & opening) | ((idx == 0) & ~opening)

    return changes
