"""Soft Actor-Critic with RLPD-style demo mixing, a critic ensemble and an optional BC term.

Layout follows LeRobot / TorchRL: the acting policy (:class:`TanhGaussianActor`) is apart from
the learning state (critics, targets, temperature); each loss term is a small named function;
:meth:`SAC.update` only orchestrates and returns named metrics.
"""

from __future__ import annotations

import contextlib
import copy
import math
from dataclasses import asdict, dataclass
from typing import Annotated, Literal

import torch
from pydantic import ConfigDict, Field
from torch import Tensor

from learners import grads
from learners.bc import bc_mse
from learners.buffer import Batch
from learners.grasp import grasp_loss, gripper_changes
from learners.networks import (
    CriticEnsemble,
    GraspCritic,
    HybridActor,
    TanhGaussianActor,
)
from robot_io.spec import GripperSense
from robot_io.strict import Config


class SACConfig(Config):
    """SAC with demos (RLPD mixing, BC pre-training, a critic warm-up and a TD3+BC term):
    the learner of a job (``"learner": {"algo": "sac", ...}``). Each default names where it
    comes from; docs/BENCHMARKS.md has the measurements behind the local choices."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True)

    algo: Literal["sac"] = "sac"
    """Soft Actor-Critic (Haarnoja et al. 2018) with demos mixed in (RLPD, Ball et al. 2023)."""
    hidden: tuple[Annotated[int, Field(ge=1, le=4096)], ...] = Field((256, 256), min_length=1)
    """Hidden sizes of actor and critics. SAC paper, SB3, CleanRL, HIL-SERL all use 256x256."""
    num_critics: int = Field(2, ge=1, le=20)
    """Critic ensemble size. 2 in SAC (clipped double Q); RLPD and REDQ use 10."""
    critic_subset: int | None = Field(None, ge=1, le=20)
    """Members drawn at random for the target min (REDQ/RLPD: 2 of 10). None (or as many as
    ``num_critics``): the min over all."""
    layer_norm: bool = True
    """LayerNorm in the critics. RLPD (Ball et al. 2023): the key to stable offline-data mixing."""
    actor_layer_norm: bool = False
    """LayerNorm in the actor. Off in SAC, SB3 and RLPD."""
    gamma: float = Field(0.97, gt=0, le=1)
    """Discount. 0.97 in HIL-SERL (short, success-terminated episodes); 0.99 in SAC/SB3."""
    tau: float = Field(0.005, gt=0, le=1)
    """Polyak rate of the target critics. SAC paper, SB3, CleanRL, RLPD."""
    actor_lr: float = Field(1e-4, ge=0, le=1)
    """Actor learning rate. 3e-4 in SAC, SB3, CleanRL, HIL-SERL; measured here, 3e-4 moved the
    behaviour-cloned actor off the demonstrations within a few hundred updates (lift success
    0.85 -> 0.35 at 1k env steps); 1e-4 with the critic warm-up and bc_alpha 0.5 holds it."""
    critic_lr: float = Field(3e-4, ge=0, le=1)
    """Critic learning rate. SAC paper, SB3, HIL-SERL (CleanRL uses 1e-3)."""
    temperature_lr: float = Field(3e-4, ge=0, le=1)
    """Temperature learning rate. SAC paper, SB3, HIL-SERL."""
    init_temperature: float = Field(0.01, gt=0, le=100)
    """Initial entropy temperature alpha. 0.01 in HIL-SERL; 1.0 in SB3/RLPD. A large one pulls
    the squashed mean toward 0 (maximal tanh entropy), which opens a demonstrated grasp."""
    target_entropy: float | None = None
    """Entropy target; None = -|A|/2 (HIL-SERL, LeRobot). SAC/SB3/CleanRL use -|A|."""
    backup_entropy: bool = False
    """Subtract alpha * log pi in the TD target. On in SAC/SB3; off in HIL-SERL (rewards are 0/1
    and the entropy bonus would dominate them)."""
    batch_size: int = Field(256, ge=2, le=65_536)
    """Batch size (online + offline rows). SAC paper, SB3, CleanRL, HIL-SERL, RLPD."""
    utd_ratio: int = Field(1, ge=1, le=64)
    """Critic updates per env step (update-to-data ratio); the actor and the temperature are
    updated once per env step, as in RLPD."""
    offline_ratio: float = Field(0.5, ge=0, le=1)
    """Fraction of each batch drawn from the demo/intervention buffer. RLPD, HIL-SERL: 0.5."""
    bc_alpha: float = Field(0.5, ge=0, le=100)
    """TD3+BC-style actor loss (Fujimoto & Gu 2021): ``temperature * log pi - alpha / mean|Q| * Q
    + MSE(pi(s), a)``, the MSE on the offline rows, so the pull toward demos and interventions
    does not depend on the scale of Q. TD3+BC uses 2.5; measured here on lift with 20 demos,
    2.5 let the Q term walk the behaviour-cloned actor off the demos (eval success 0.84 -> 0.38
    at 5k env steps, 2 seeds), 0.5 kept it at 0.6-0.9 over 5k steps. 0 disables the BC term
    (plain SAC with RLPD mixing: 0.10 final on lift)."""
    pretrain_steps: int = Field(2_000, ge=0, le=1_000_000)
    """Offline updates on the demos before any env step: the critics learn TD on the demos
    while the actor is behaviour-cloned (the BC-initialised actor of IBRL, Hu et al. 2023).
    0 disables."""
    gripper_critic: bool = False
    """HIL-SERL's grasp critic: the gripper (the task's last action) is driven by the greedy
    command of a DQN over open / hold / close (double-DQN targets on the same reward), the
    continuous actor and critics see the arm's actions only. The continuous actor's
    gripper output otherwise sits near 0 after RL and flips sign from step to step (measured
    on stack: 11-20 flips an episode against BC's 3.4), and a robosuite gripper follows the
    sign. Needs a task whose last action is named ``gripper``. Off by default: on stack's
    probes (journal 2026-12-20) the greedy command flipped as often (9.1 an episode at 10k
    env steps), with ``grasp_penalty`` -0.02 6.9 times, and both probes ended below the
    defaults' (0.10 and 0.00 of 20 at 12k env steps against 0.20)."""
    gripper_margin: float = Field(0.05, ge=0, le=10)
    """DQfD's large-margin loss on the offline rows (Hester et al. 2018), ``max_g [Q(s, g) +
    margin * (g != g_demo)] - Q(s, g_demo)``: the demonstrated (or the human's) command
    ranks first by this much, so the greedy gripper follows the demos where it has no
    experience of its own. DQfD uses 0.8 for Atari's Q-values; with 0/1 rewards Q is 0.2-0.3
    on stack (measured), so 0.05. 0 disables."""
    grasp_penalty: float = Field(0.0, ge=-1, le=0)
    """HIL-SERL's gripper penalty, added to the grasp critic's reward (only its) on every
    command that changes what the gripper does: close while it is open or opening, open
    while it is closed or closing (read off the observation: ``TaskSpec.gripper``).
    hil-serl and gym-hil's ``GripperPenaltyWrapper`` default to -0.05, LeRobot's gym-hil
    guide uses -0.02. 0 disables; needs ``gripper_critic`` and a task whose spec says where
    its gripper is."""
    pretrain_lr: float = Field(3e-4, ge=0, le=1)
    """Learning rate of the actor's behaviour-cloning pre-training (BCConfig.lr), with an
    optimizer of its own so the RL phase starts with fresh Adam moments."""
    actor_warmup_steps: int = Field(1_500, ge=0)
    """Online env steps during which only the critics learn (the actor keeps its pre-trained
    weights), so Q is calibrated on the policy's own failures before the actor follows it
    (the warm-up of WSRL, Zhou et al. 2024). 0 disables."""
    learning_starts: int = Field(256, ge=1)
    """Env steps before the first update (one batch of online data)."""
    random_steps: int = Field(0, ge=0)
    """Uniform-random actions before the policy acts. SB3: 100, CleanRL: 5,000; with demos the
    (pre-trained) policy already acts sensibly, so 0."""
    explore_std: float | None = Field(None, gt=0, le=1)
    """Training actions as fixed Gaussian noise on the greedy one: ``tanh(mean + explore_std *
    N(0, 1))`` on the actor's pre-squash mean, in place of a sample at the actor's own learned
    std (the gripper of ``gripper_critic`` is unaffected). None: SAC's sample. TD3 (Fujimoto
    et al. 2018) explores with N(0, 0.1) on its deterministic action. Measured on stack with
    its 20 demos (docs/BENCHMARKS.md, "Critic calibration"): SAC's sample moves the data off
    the cloned policy and the grasp breaks first (greedy 0.35 -> 0.10-0.25 by 40k); 0.1 with
    ``actor_lr`` 1e-5 kept it near (0.50-0.75 from 40-65k, both seeds). Through the service
    (docs/RESULTS.md, seed 0): SAC + demos 64% against the defaults' 46%, but with the
    simulated human 36% against 64%, so it is not a default."""
    buffer_capacity: int = Field(1_000_000, ge=1, le=100_000_000)
    """Online buffer size (SB3/HIL-SERL default)."""
    obs_norm: bool = True
    """Standardise observations, in actor and critics alike, by the demos' per-feature mean
    and std (std floored at ``OBS_SCALE_FLOOR``), as LeRobot normalises state by its
    dataset's stats. Raw, lift's grasp features (gripper-to-cube offset, finger positions)
    are centimetres in a vector of unit-scale joint cosines. No demos: no standardisation."""
    max_grad_norm: float | None = Field(None, gt=0)
    """Clip gradients to this norm. None: no clipping (SAC, SB3, RLPD)."""
    fused_adam: bool = True
    """Use torch's fused Adam kernel (same maths, fewer kernel launches)."""
    explicit_grads: bool = True
    """Compute the gradients of the critic and actor losses by hand (:mod:`learners.grads`:
    the same losses, differentiated without autograd's graph; tested against autograd).
    False: autograd."""
    precision: Literal["fp32", "bf16"] = "fp32"
    """``fp32`` or ``bf16`` (the hidden layers in bf16; weights and optimizer state stay fp32).
    Acting always runs in fp32: bf16 is 5-8x slower at batch 1 on a CPU. bf16 pays off only
    on CPUs with AMX (1.2x faster updates measured there); elsewhere it is far slower."""

    def resolved_target_entropy(self, action_dim: int) -> float:
        return -action_dim / 2 if self.target_entropy is None else self.target_entropy


# -- loss terms -------------------------------------------------------------------------------


def td_target(sac: SAC, batch: Batch) -> Tensor:
    """r + gamma * (1 - done) * min_subset Q_target(s', a'), a' ~ pi(s')."""
    with torch.no_grad():
        next_a, next_logp, _ = sac.actor.sample(batch.next_obs)
        cfg = sac.cfg
        q_all = sac.critic_target(batch.next_obs, next_a)
        if cfg.critic_subset is not None and cfg.critic_subset < cfg.num_critics:
            q_all = q_all[torch.randperm(cfg.num_critics)[: cfg.critic_subset]]
        q_next = q_all.min(dim=0).values
        if cfg.backup_entropy:
            q_next = q_next - sac.temperature * next_logp
        return batch.reward + cfg.gamma * (1.0 - batch.done) * q_next


def critic_loss(sac: SAC, batch: Batch) -> tuple[Tensor, Tensor]:
    """Sum over members of the mean squared TD error. Returns (loss, Q of the batch)."""
    target = td_target(sac, batch)
    q = sac.critic(batch.obs, batch.action)
    return ((q - target) ** 2).mean(dim=1).sum(), q


def actor_loss(sac: SAC, batch: Batch, bc_only: bool = False) -> tuple[Tensor, Tensor, Tensor]:
    """alpha * log pi(a|s) - mean_E Q(s, a) [+ BC term on the offline rows].

    The critics are evaluated with detached weights: gradients flow to the action only.
    With ``bc_only`` (offline pre-training) the loss is behaviour cloning alone (the MSE of
    the mean against the demonstrated actions). Returns (loss, log_prob, bc_mse).
    """
    action, logp, det = sac.actor.sample(batch.obs)
    k = batch.num_offline
    if bc_only:
        bc = bc_mse(det[:k], batch.action[:k])
        return bc, logp, bc
    params = tuple([p.detach() for p in group] for group in sac.critic.param_groups())
    q = sac.critic(batch.obs, action, params).mean(dim=0)
    entropy_term = (sac.temperature.detach() * logp).mean()
    if sac.cfg.bc_alpha > 0 and k > 0:
        bc = bc_mse(det[:k], batch.action[:k])
        lam = sac.cfg.bc_alpha / (q.abs().mean().detach() + 1e-6)
        return entropy_term - lam * q.mean() + bc, logp, bc
    return entropy_term - q.mean(), logp, torch.zeros(())


def temperature_loss(sac: SAC, logp: Tensor) -> tuple[Tensor, Tensor]:
    """-log_alpha * (log pi + target entropy), the SAC paper's automatic temperature.

    Returns (loss, d loss / d log_alpha). The loss is linear in log_alpha, so its gradient is
    written down rather than built by autograd (a whole graph and backward for one scalar).
    """
    gap = logp.detach().float().mean() + sac.target_entropy
    return -sac.log_alpha.detach() * gap, -gap


# -- the algorithm ----------------------------------------------------------------------------


def _grad_norm(params) -> Tensor:
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.zeros(())
    return torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))


@dataclass
class UpdateStats:
    """Named metrics of one :meth:`SAC.update` (floats, ready to log)."""

    critic_loss: float
    actor_loss: float
    temperature: float
    temperature_loss: float
    entropy: float
    q_mean: float
    bc_mse: float
    critic_grad_norm: float
    actor_grad_norm: float
    grasp_loss: float | None = None
    """The grasp critic's TD error (``gripper_critic``), else None (and left out of the row)."""

    def to_dict(self) -> dict:
        return {k: v for k, v in asdict(self).items() if v is not None}


class SAC:
    """SAC learner state: actor, critic ensemble, target critics, temperature, optimizers.

    Args:
        obs_dim: observation size.
        action_dim: action size.
        cfg: hyper-parameters.
        device: where the networks live.
        gripper: the task's gripper state (``TaskSpec.gripper``) and observation slices,
            which ``grasp_penalty`` needs.
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        cfg: SACConfig | None = None,
        device="cpu",
        gripper: tuple[GripperSense, dict[str, slice]] | None = None,
    ):
        self.cfg = cfg = cfg or SACConfig()
        self.obs_dim, self.action_dim = obs_dim, action_dim
        if cfg.gripper_critic and action_dim < 2:
            raise ValueError("gripper_critic needs an arm action besides the gripper")
        if cfg.grasp_penalty and not (cfg.gripper_critic and gripper):
            raise ValueError("grasp_penalty needs gripper_critic and the gripper's state")
        self.gripper_changes = gripper_changes(*gripper) if gripper else None
        # the continuous actor and critics act in every action but a grasp critic's
        arm_dim = action_dim - 1 if cfg.gripper_critic else action_dim
        self.device = torch.device(device)
        self.actor = TanhGaussianActor(obs_dim, arm_dim, cfg.hidden, cfg.actor_layer_norm).to(
            device
        )
        self.critic = CriticEnsemble(
            obs_dim, arm_dim, cfg.hidden, cfg.num_critics, cfg.layer_norm
        ).to(device)
        self.critic_target = CriticEnsemble(
            obs_dim, arm_dim, cfg.hidden, cfg.num_critics, cfg.layer_norm
        ).to(device)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.log_alpha = torch.tensor(
            math.log(cfg.init_temperature), device=device, requires_grad=True
        )
        self.target_entropy = cfg.resolved_target_entropy(arm_dim)
        fused = cfg.fused_adam
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr, fused=fused)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr, fused=fused)
        self.temperature_opt = torch.optim.Adam(
            [self.log_alpha], lr=cfg.temperature_lr, fused=fused
        )
        self.grasp: GraspCritic | None = None
        self.grasp_target: GraspCritic | None = None
        self.policy: TanhGaussianActor | HybridActor = self.actor
        """What acts: the actor, or with ``gripper_critic`` the actor and the grasp critic."""
        if cfg.gripper_critic:
            self.grasp = GraspCritic(obs_dim, cfg.hidden, cfg.layer_norm).to(device)
            self.grasp_target = copy.deepcopy(self.grasp).requires_grad_(False)
            self.grasp_opt = torch.optim.Adam(
                self.grasp.parameters(), lr=cfg.critic_lr, fused=fused
            )
            self._grasp_params = list(self.grasp.parameters())
            self._grasp_target_params = list(self.grasp_target.parameters())
            self.policy = HybridActor(self.actor, self.grasp)
        self._pretrain_opt: torch.optim.Optimizer | None = None
        self._critic_params = list(self.critic.parameters())
        self._target_params = list(self.critic_target.parameters())
        self._actor_params = list(self.actor.parameters())
        self.num_updates = 0

    def networks(self) -> list[torch.nn.Module]:
        """Actor, critics, target critics (and grasp critics): what holds an ObsNorm."""
        grasp = [self.grasp, self.grasp_target] if self.grasp is not None else []
        return [self.actor, self.critic, self.critic_target, *grasp]

    def _arm(self, batch: Batch) -> Batch:
        """``batch`` as the continuous actor and critics see it: with a grasp critic, the
        gripper's action column left out."""
        return batch._replace(action=batch.action[:, :-1]) if self.grasp is not None else batch

    @property
    def temperature(self) -> Tensor:
        return self.log_alpha.exp()

    def _step(self, opt, loss: Tensor, params, metrics: bool = True) -> Tensor:
        opt.zero_grad(set_to_none=True)
        loss.backward()
        return self._apply(opt, params, metrics)

    def _apply(self, opt, params, metrics: bool, grads_: list[Tensor] | None = None) -> Tensor:
        """Clip (or measure) the gradients in ``.grad`` (first set to ``grads_``, the
        hand-written ones, if given) and take the optimizer step."""
        if grads_ is not None:
            for p, g in zip(params, grads_, strict=True):
                p.grad = g
        if self.cfg.max_grad_norm is not None:
            norm = torch.nn.utils.clip_grad_norm_(params, self.cfg.max_grad_norm)
        elif metrics:
            norm = _grad_norm(params)
        else:
            norm = torch.full((), float("nan"))
        grads.adam_step(opt)
        return norm

    def _autocast(self):
        if self.cfg.precision == "bf16":
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _explicit(self, bc_only: bool = False) -> bool:
        return self.cfg.explicit_grads and grads.supported(self, bc_only)

    def update_grasp(self, batch: Batch) -> Tensor:
        """One step of the grasp critic (autograd: a small head) and its target; the TD
        error."""
        with self._autocast():
            loss, td = grasp_loss(self, batch)
        self.grasp_opt.zero_grad(set_to_none=True)
        loss.backward()
        if self.cfg.max_grad_norm is not None:
            torch.nn.utils.clip_grad_norm_(self._grasp_params, self.cfg.max_grad_norm)
        grads.adam_step(self.grasp_opt)
        polyak_update(self._grasp_params, self._grasp_target_params, self.cfg.tau)
        return td.detach()

    def update_critic(self, batch: Batch, metrics: bool = True) -> tuple[Tensor, Tensor, Tensor]:
        batch = self._arm(batch)
        if self._explicit():
            with torch.no_grad():
                with self._autocast():
                    target = td_target(self, batch).float()
                loss, q, gs = grads.critic_grads(self, batch, target)
            norm = self._apply(self.critic_opt, self._critic_params, metrics, gs)
        else:
            with self._autocast():
                loss, q = critic_loss(self, batch)
            norm = self._step(self.critic_opt, loss, self._critic_params, metrics)
        polyak_update(self._critic_params, self._target_params, self.cfg.tau)
        return loss.detach(), q.detach(), norm

    def update_actor(
        self, batch: Batch, bc_only: bool = False, metrics: bool = True
    ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        opt = self.actor_opt
        if bc_only:
            if self._pretrain_opt is None:
                self._pretrain_opt = torch.optim.Adam(self._actor_params, lr=self.cfg.pretrain_lr)
            opt = self._pretrain_opt
        batch = self._arm(batch)
        if self._explicit(bc_only):
            with torch.no_grad():
                loss, logp, bc, gs = grads.actor_grads(self, batch)
            norm = self._apply(opt, self._actor_params, metrics, gs)
        else:
            with self._autocast():
                loss, logp, bc = actor_loss(self, batch, bc_only)
            norm = self._step(opt, loss, self._actor_params, metrics)
        t_loss, t_grad = temperature_loss(self, logp)
        if bc_only:  # the temperature stays where it was configured until RL starts
            return loss.detach(), logp.detach(), bc.detach(), norm, t_loss
        self.log_alpha.grad = t_grad.reshape(self.log_alpha.shape)
        grads.adam_step(self.temperature_opt)
        return loss.detach(), logp.detach(), bc.detach(), norm, t_loss.detach()

    def update(
        self, batches, update_actor: bool = True, bc_only: bool = False, metrics: bool = True
    ) -> UpdateStats | None:
        """``len(batches)`` critic updates (the UTD ratio), then one actor + temperature update
        on the last batch. ``batches`` is a list of :class:`Batch` or a callable that returns
        one (so a reused batch tensor can be refilled between critic steps). ``bc_only``
        trains the actor by behaviour cloning alone (offline pre-training). With ``metrics``
        off, gradient norms are not computed and None is returned (for the steps whose
        metrics nobody logs)."""
        draw = batches if callable(batches) else iter(batches).__next__
        n = self.cfg.utd_ratio if callable(batches) else len(batches)
        g_loss = None
        for _ in range(n):
            batch = draw()
            c_loss, q, c_norm = self.update_critic(batch, metrics)
            if self.grasp is not None:
                g_loss = self.update_grasp(batch)
        a_loss = logp = bc = a_norm = t_loss = torch.zeros(())
        if update_actor:
            a_loss, logp, bc, a_norm, t_loss = self.update_actor(batch, bc_only, metrics)
        self.num_updates += n
        if not metrics:
            return None
        return UpdateStats(
            critic_loss=float(c_loss),
            actor_loss=float(a_loss),
            temperature=float(self.log_alpha.detach().exp()),
            temperature_loss=float(t_loss),
            entropy=float(-logp.mean()),
            q_mean=float(q.mean()),
            bc_mse=float(bc),
            critic_grad_norm=float(c_norm),
            actor_grad_norm=float(a_norm),
            grasp_loss=None if g_loss is None else float(g_loss),
        )

    # -- state for checkpoints --------------------------------------------------------------
    def state_dicts(self) -> dict[str, dict]:
        grasp = {}
        if self.grasp is not None:
            grasp = {
                "grasp": self.grasp.state_dict(),
                "grasp_target": self.grasp_target.state_dict(),
            }
        return {
            "actor": self.actor.state_dict(),
            "critic": {
                "critic": self.critic.state_dict(),
                "critic_target": self.critic_target.state_dict(),
                **grasp,
            },
            "train_state": {
                "log_alpha": self.log_alpha.detach().clone(),
                "actor_opt": self.actor_opt.state_dict(),
                "critic_opt": self.critic_opt.state_dict(),
                "temperature_opt": self.temperature_opt.state_dict(),
                "num_updates": self.num_updates,
                "grasp_opt": None if self.grasp is None else self.grasp_opt.state_dict(),
                "config": self.cfg.model_dump(mode="json"),
                "obs_dim": self.obs_dim,
                "action_dim": self.action_dim,
            },
        }

    def load_state_dicts(self, d: dict[str, dict]) -> None:
        self.actor.load_state_dict(d["actor"])
        self.critic.load_state_dict(d["critic"]["critic"])
        self.critic_target.load_state_dict(d["critic"]["critic_target"])
        ts = d["train_state"]
        with torch.no_grad():
            self.log_alpha.copy_(ts["log_alpha"])
        self.actor_opt.load_state_dict(ts["actor_opt"])
        self.critic_opt.load_state_dict(ts["critic_opt"])
        self.temperature_opt.load_state_dict(ts["temperature_opt"])
        self.num_updates = ts["num_updates"]
        if self.grasp is not None:
            self.grasp.load_state_dict(d["critic"]["grasp"])
            self.grasp_target.load_state_dict(d["critic"]["grasp_target"])
            self.grasp_opt.load_state_dict(ts["grasp_opt"])


@torch.no_grad()
def polyak_update(params: list[Tensor], target_params: list[Tensor], tau: float) -> None:
    """target <- (1 - tau) * target + tau * params, in one fused foreach kernel (SB3's
    ``polyak_update`` without the per-tensor Python loop)."""
    torch._foreach_lerp_(target_params, params, tau)
