"""Soft Actor-Critic with RLPD-style demo mixing, a critic ensemble and an optional BC term.

Layout follows LeRobot / TorchRL: the acting policy (:class:`TanhGaussianActor`) is apart from
the learning state (critics, targets, temperature); each loss term is a small named function;
:meth:`SAC.update` only orchestrates and returns named metrics.
"""

from __future__ import annotations

import contextlib
import copy
import math
from dataclasses import asdict, dataclass, field

import torch
from torch import Tensor

from learners import grads
from learners.bc import bc_errors, bc_mse, bc_nll
from learners.buffer import Batch
from learners.networks import CriticEnsemble, ResidualActor, TanhGaussianActor


@dataclass
class SACConfig:
    """SAC hyper-parameters; each default names where it comes from."""

    hidden: tuple[int, ...] = (256, 256)
    """Hidden sizes of actor and critics. SAC paper, SB3, CleanRL, HIL-SERL all use 256x256."""
    num_critics: int = 2
    """Critic ensemble size. 2 in SAC (clipped double Q); RLPD and REDQ use 10."""
    critic_subset: int | None = None
    """Members drawn at random for the target min (REDQ/RLPD: 2 of 10). None = min over all."""
    layer_norm: bool = True
    """LayerNorm in the critics. RLPD (Ball et al. 2023): the key to stable offline-data mixing."""
    actor_layer_norm: bool = False
    """LayerNorm in the actor. Off in SAC, SB3 and RLPD."""
    gamma: float = 0.97
    """Discount. 0.97 in HIL-SERL (short, success-terminated episodes); 0.99 in SAC/SB3."""
    tau: float = 0.005
    """Polyak rate of the target critics. SAC paper, SB3, CleanRL, RLPD."""
    actor_lr: float = 1e-4
    """Actor learning rate. 3e-4 in SAC, SB3, CleanRL, HIL-SERL; measured here, 3e-4 moved the
    behaviour-cloned actor off the demonstrations within a few hundred updates (lift success
    0.85 -> 0.35 at 1k env steps); 1e-4 with the critic warm-up and bc_alpha 0.5 holds it near
    its BC level (60-78% after 30k steps, docs/BENCHMARKS.md)."""
    critic_lr: float = 3e-4
    """Critic learning rate. SAC paper, SB3, HIL-SERL (CleanRL uses 1e-3)."""
    temperature_lr: float = 3e-4
    """Temperature learning rate. SAC paper, SB3, HIL-SERL."""
    init_temperature: float = 0.01
    """Initial entropy temperature alpha. 0.01 in HIL-SERL; 1.0 in SB3/RLPD. A large one pulls
    the squashed mean toward 0 (maximal tanh entropy), which opens a demonstrated grasp."""
    init_std: float | None = None
    """Initial std of the actor's pre-tanh Gaussian, the same in every state (log-std layer
    zeroed). None: whatever the random init gives (~0.22 in every dimension). Measured on
    lift: at 0.22 the behaviour-cloned policy that succeeds in 64% of deterministic
    evaluations succeeded in 8% of its first 50 stochastic training episodes, so the online
    buffer filled with failures."""
    target_entropy: float | None = None
    """Entropy target; None = -|A|/2 (HIL-SERL, LeRobot). SAC/SB3/CleanRL use -|A|."""
    backup_entropy: bool = False
    """Subtract alpha * log pi in the TD target. On in SAC/SB3; off in HIL-SERL (rewards are 0/1
    and the entropy bonus would dominate them)."""
    batch_size: int = 256
    """Batch size (online + offline rows). SAC paper, SB3, CleanRL, HIL-SERL, RLPD."""
    utd_ratio: int = 1
    """Critic updates per env step (update-to-data ratio); the actor and the temperature are
    updated once per env step, as in RLPD."""
    offline_ratio: float = 0.5
    """Fraction of each batch drawn from the demo/intervention buffer. RLPD, HIL-SERL: 0.5."""
    bc_alpha: float = 0.5
    """TD3+BC-style actor loss (Fujimoto & Gu 2021): ``temperature * log pi - alpha / mean|Q| * Q
    + MSE(pi(s), a)``, the MSE on the offline rows, so the pull toward demos and interventions
    does not depend on the scale of Q. TD3+BC uses 2.5; measured here on lift with 20 demos,
    2.5 let the Q term walk the behaviour-cloned actor off the demos (eval success 0.84 -> 0.38
    at 5k env steps, 2 seeds), 0.5 kept it at 0.6-0.9 over 5k steps. 0 disables the BC term
    (plain SAC with RLPD mixing)."""
    actor_objective: str = "q"
    """How the actor improves after pre-training. ``q``: SAC's reparameterised loss (follow the
    critics' action-gradient), with the BC term above. ``awr``: advantage-weighted regression
    (AWR, Peng et al. 2019; AWAC, Nair et al. 2020): regress the actor's mean onto the batch's
    own actions, demo and online rows alike, each weighted by ``exp(A / (awr_beta * std A))``
    with ``A = Q(s, a) - Q(s, mean(s))``; the actor never follows the critics' gradient into
    actions no one tried. The entropy term still sets the exploration std."""
    awr_beta: float = 1.0
    """AWR temperature, in units of the batch's advantage std (1: a row one std better than the
    policy's own action counts e times more)."""
    awr_max_weight: float = 20.0
    """Clip of the AWR weights before they are normalised to mean 1 (AWAC/CRR clip at 20-100)."""
    bc_only_dims: tuple[int, ...] = ()
    """Action dimensions that take no gradient from Q in the actor loss, only from the BC
    term (and the entropy term). For a gripper whose command only counts by its sign (robosuite's
    Panda gripper integrates ``sign(a)``), Q is flat in that dimension almost everywhere and
    its action-gradient is noise; HIL-SERL gives the gripper a separate discrete critic for
    the same reason. ``(6,)``: the gripper of the OSC tasks. Empty: every dimension follows Q."""
    bc_nll_weight: float = 0.0
    """Weight of the demo-action likelihood in BC pre-training (it also fits the policy's std).
    0: the std is left at its initial ~0.22 (measured: the fitted std of the gripper, which
    switches between -1 and 1, came out >2 and made the first online episodes random)."""
    pretrain_lr: float = 3e-4
    """Learning rate of the actor's behaviour-cloning pre-training (BCConfig.lr), with an
    optimizer of its own so the RL phase starts with fresh Adam moments."""
    residual_scale: float = 0.0
    """> 0: after pre-training, freeze the behaviour-cloned actor and learn a bounded residual
    correction on top of it (:class:`ResidualActor`), at most this much per action dimension.
    0: fine-tune the whole actor."""
    bc_proposal: bool = False
    """IBRL (Hu et al. 2023): after pre-training, a frozen copy of the behaviour-cloned actor
    proposes an action beside the actor's; acting and the TD target take whichever the critics
    value more. The policy can then never fall below the BC policy where the critics are right.
    Acting then needs the critics too: ``policy/`` still exports the actor alone."""
    max_grad_norm: float | None = None
    """Clip gradients to this norm. None: no clipping (SAC, SB3, RLPD)."""
    fused_adam: bool = True
    """Use torch's fused Adam kernel (same maths, fewer kernel launches)."""
    explicit_grads: bool = True
    """Compute the gradients of the critic and actor losses by hand (:mod:`learners.grads`:
    the same losses, differentiated without autograd's graph; tested against autograd) where
    :func:`learners.grads.supported` covers the configuration. False: autograd always."""
    precision: str = "fp32"
    """``fp32`` or ``bf16`` (autocast of the loss computations; weights and optimizer state stay
    fp32). Acting always runs in fp32: bf16 is 5-8x slower at batch 1 on this CPU."""

    def resolved_target_entropy(self, action_dim: int) -> float:
        return -action_dim / 2 if self.target_entropy is None else self.target_entropy

    def to_dict(self) -> dict:
        d = asdict(self)
        d["hidden"], d["bc_only_dims"] = list(self.hidden), list(self.bc_only_dims)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> SACConfig:
        d = dict(d)
        for k in ("hidden", "bc_only_dims"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)


# -- loss terms -------------------------------------------------------------------------------


def td_target(sac: SAC, batch: Batch) -> Tensor:
    """r + gamma * (1 - done) * min_subset Q_target(s', a'), a' ~ pi(s')."""
    with torch.no_grad():
        next_a, next_logp, _ = sac.actor.sample(batch.next_obs)
        cfg = sac.cfg
        n = len(next_a)
        if sac.reference is not None:  # IBRL: score the BC proposal in the same forward pass
            obs2 = torch.cat([batch.next_obs, batch.next_obs])
            q_all = sac.critic_target(obs2, torch.cat([next_a, sac.reference(batch.next_obs)]))
        else:
            q_all = sac.critic_target(batch.next_obs, next_a)
        if cfg.critic_subset is not None and cfg.critic_subset < cfg.num_critics:
            q_all = q_all[torch.randperm(cfg.num_critics)[: cfg.critic_subset]]
        q_all = q_all.min(dim=0).values
        q_next = q_all[:n]
        if cfg.backup_entropy:
            q_next = q_next - sac.temperature * next_logp
        if sac.reference is not None:
            q_next = torch.maximum(q_next, q_all[n:])
        return batch.reward + cfg.gamma * (1.0 - batch.done) * q_next


def critic_loss(sac: SAC, batch: Batch) -> tuple[Tensor, Tensor]:
    """Sum over members of the mean squared TD error. Returns (loss, Q of the batch)."""
    target = td_target(sac, batch)
    q = sac.critic(batch.obs, batch.action)
    return ((q - target) ** 2).mean(dim=1).sum(), q


def actor_loss(sac: SAC, batch: Batch, bc_only: bool = False) -> tuple[Tensor, Tensor, Tensor]:
    """alpha * log pi(a|s) - mean_E Q(s, a) [+ BC term on the offline rows].

    The critics are evaluated with detached weights: gradients flow to the action only.
    With ``bc_only`` (offline pre-training) the loss is behaviour cloning alone: the MSE of the
    mean plus the likelihood of the demonstrated actions (which also fits the policy's std).
    Returns (loss, log_prob, bc_mse).
    """
    action, logp, det = sac.actor.sample(batch.obs)
    if bc_only:
        k = batch.num_offline
        bc = bc_mse(det[:k], batch.action[:k])
        loss = bc
        if sac.cfg.bc_nll_weight > 0:
            loss = bc + sac.cfg.bc_nll_weight * bc_nll(sac.actor, batch.obs[:k], batch.action[:k])
        return loss, logp, bc
    if sac.cfg.actor_objective == "awr":
        return awr_loss(sac, batch, logp, det)
    params = tuple([p.detach() for p in group] for group in sac.critic.param_groups())
    if sac.bc_only_mask is not None:  # these dimensions learn from the BC term alone
        action = torch.where(sac.bc_only_mask, action.detach(), action)
    q = sac.critic(batch.obs, action, params).mean(dim=0)
    entropy_term = (sac.temperature.detach() * logp).mean()
    k = batch.num_offline
    if sac.cfg.bc_alpha > 0 and k > 0:
        bc = bc_mse(det[:k], batch.action[:k])
        lam = sac.cfg.bc_alpha / (q.abs().mean().detach() + 1e-6)
        return entropy_term - lam * q.mean() + bc, logp, bc
    return entropy_term - q.mean(), logp, torch.zeros(())


def awr_weights(sac: SAC, batch: Batch, det: Tensor) -> Tensor:
    """exp(A / (beta * std A)), clipped and normalised to mean 1, A = Q(s, a) - Q(s, mean(s))."""
    with torch.no_grad():
        obs = torch.cat([batch.obs, batch.obs])
        q = sac.critic(obs, torch.cat([batch.action, det.detach()])).mean(dim=0)
        n = len(batch.obs)
        adv = q[:n] - q[n:]
        z = adv / (sac.cfg.awr_beta * adv.std() + 1e-6)
        w = z.clamp(max=math.log(sac.cfg.awr_max_weight)).exp()
        return w / w.mean()


def awr_loss(sac: SAC, batch: Batch, logp: Tensor, det: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """alpha * log pi + sum_i w_i |mean(s_i) - a_i|^2 / B over the whole batch (AWR/AWAC)."""
    w = awr_weights(sac, batch, det)
    err = bc_errors(det, batch.action)
    entropy_term = (sac.temperature.detach() * logp).mean()
    k = batch.num_offline
    bc = err[:k].detach().mean() if k > 0 else torch.zeros(())
    return entropy_term + (w * err).mean(), logp, bc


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
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = asdict(self)
        d.update(d.pop("extra"))
        return d


class SAC:
    """SAC learner state: actor, critic ensemble, target critics, temperature, optimizers.

    Args:
        obs_dim: observation size.
        action_dim: action size.
        cfg: hyper-parameters.
        device: where the networks live.
    """

    def __init__(self, obs_dim: int, action_dim: int, cfg: SACConfig | None = None, device="cpu"):
        self.cfg = cfg = cfg or SACConfig()
        if cfg.actor_objective not in ("q", "awr"):
            raise ValueError(f"actor_objective must be q or awr, got {cfg.actor_objective!r}")
        if cfg.precision not in ("fp32", "bf16"):
            raise ValueError(f"precision must be fp32 or bf16, got {cfg.precision!r}")
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.device = torch.device(device)
        self.actor = TanhGaussianActor(obs_dim, action_dim, cfg.hidden, cfg.actor_layer_norm).to(
            device
        )
        if cfg.init_std is not None:
            self.actor.set_std(cfg.init_std)
        self.critic = CriticEnsemble(
            obs_dim, action_dim, cfg.hidden, cfg.num_critics, cfg.layer_norm
        ).to(device)
        self.critic_target = CriticEnsemble(
            obs_dim, action_dim, cfg.hidden, cfg.num_critics, cfg.layer_norm
        ).to(device)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.log_alpha = torch.tensor(
            math.log(cfg.init_temperature), device=device, requires_grad=True
        )
        self.target_entropy = cfg.resolved_target_entropy(action_dim)
        fused = cfg.fused_adam
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr, fused=fused)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr, fused=fused)
        self.temperature_opt = torch.optim.Adam(
            [self.log_alpha], lr=cfg.temperature_lr, fused=fused
        )
        self.bc_only_mask: Tensor | None = None
        if cfg.bc_only_dims:
            if not all(0 <= d < action_dim for d in cfg.bc_only_dims):
                raise ValueError(f"bc_only_dims {cfg.bc_only_dims} outside 0..{action_dim - 1}")
            mask = torch.zeros(1, action_dim, dtype=torch.bool, device=device)
            mask[0, list(cfg.bc_only_dims)] = True
            self.bc_only_mask = mask
        self.reference: TanhGaussianActor | None = None  # IBRL's frozen BC proposal
        self._pretrain_opt: torch.optim.Optimizer | None = None
        self._critic_params = list(self.critic.parameters())
        self._target_params = list(self.critic_target.parameters())
        self._actor_params = list(self.actor.parameters())
        self.num_updates = 0

    def networks(self) -> list[torch.nn.Module]:
        """Actor, critics, target critics (and IBRL's reference): what holds an ObsNorm."""
        ref = [] if self.reference is None else [self.reference]
        return [self.actor, self.critic, self.critic_target, *ref]

    @property
    def temperature(self) -> Tensor:
        return self.log_alpha.exp()

    def freeze_reference(self) -> None:
        """Keep a frozen copy of the current (behaviour-cloned) actor as IBRL's proposal."""
        self.reference = copy.deepcopy(self.actor).requires_grad_(False)

    def start_residual(self) -> None:
        """Freeze the current actor as the base of a :class:`ResidualActor` and optimise only
        the residual from here on."""
        self.actor = ResidualActor(self.actor, self.cfg.residual_scale, self.cfg.hidden).to(
            self.device
        )
        self._actor_params = list(self.actor.residual.parameters())
        self.actor_opt = torch.optim.Adam(
            self._actor_params, lr=self.cfg.actor_lr, fused=self.cfg.fused_adam
        )

    def policy(self) -> TanhGaussianActor | ProposalPolicy:
        """What acts: the actor, or actor + BC proposal arbitrated by the critics (IBRL)."""
        if self.reference is None:
            return self.actor
        return ProposalPolicy(self.actor, self.reference, self.critic)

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

    def update_critic(self, batch: Batch, metrics: bool = True) -> tuple[Tensor, Tensor, Tensor]:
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
        for _ in range(n):
            batch = draw()
            c_loss, q, c_norm = self.update_critic(batch, metrics)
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
        )

    # -- state for checkpoints --------------------------------------------------------------
    def state_dicts(self) -> dict[str, dict]:
        ref = {} if self.reference is None else {"reference": self.reference.state_dict()}
        return {
            **ref,
            "actor": self.actor.state_dict(),
            "critic": {
                "critic": self.critic.state_dict(),
                "critic_target": self.critic_target.state_dict(),
            },
            "train_state": {
                "log_alpha": self.log_alpha.detach().clone(),
                "actor_opt": self.actor_opt.state_dict(),
                "critic_opt": self.critic_opt.state_dict(),
                "temperature_opt": self.temperature_opt.state_dict(),
                "num_updates": self.num_updates,
                "actor_kind": self.actor.config()["kind"],
                "config": self.cfg.to_dict(),
                "obs_dim": self.obs_dim,
                "action_dim": self.action_dim,
            },
        }

    def load_state_dicts(self, d: dict[str, dict]) -> None:
        if d["train_state"].get("actor_kind") == "residual" and not isinstance(
            self.actor, ResidualActor
        ):
            self.start_residual()
        self.actor.load_state_dict(d["actor"])
        if "reference" in d:
            self.reference = copy.deepcopy(self.actor).requires_grad_(False)
            self.reference.load_state_dict(d["reference"])
        self.critic.load_state_dict(d["critic"]["critic"])
        self.critic_target.load_state_dict(d["critic"]["critic_target"])
        ts = d["train_state"]
        with torch.no_grad():
            self.log_alpha.copy_(ts["log_alpha"])
        self.actor_opt.load_state_dict(ts["actor_opt"])
        self.critic_opt.load_state_dict(ts["critic_opt"])
        self.temperature_opt.load_state_dict(ts["temperature_opt"])
        self.num_updates = ts["num_updates"]


@torch.no_grad()
def polyak_update(params: list[Tensor], target_params: list[Tensor], tau: float) -> None:
    """target <- (1 - tau) * target + tau * params, in one fused foreach kernel (SB3's
    ``polyak_update`` without the per-tensor Python loop)."""
    torch._foreach_lerp_(target_params, params, tau)


class ProposalPolicy:
    """IBRL's acting rule: of the actor's action and the frozen BC policy's, execute the one
    with the higher mean critic value. Batch-1 numpy in, numpy out, like the actor's ``act``."""

    def __init__(
        self, actor: TanhGaussianActor, reference: TanhGaussianActor, critic: CriticEnsemble
    ):
        self.actor, self.reference, self.critic = actor, reference, critic
        self.obs_dim, self.action_dim = actor.obs_dim, actor.action_dim

    @torch.no_grad()
    def act(self, obs, deterministic: bool = True):
        x = torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0)
        a_rl = self.actor(x) if deterministic else self.actor.sample(x)[0]
        cand = torch.cat([a_rl, self.reference(x)])
        q = self.critic(x.expand(2, -1), cand).mean(dim=0)
        return cand[int(q.argmax())].numpy()
