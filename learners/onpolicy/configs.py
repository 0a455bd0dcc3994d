"""The typed configurations of the on-policy family, one per variant, each with its ``algo``.

Every field is documented where it is declared, with the origin of its default: CleanRL's
``ppo.py``, stable-baselines3 (SB3), rl-baselines3-zoo, Sutton & Barto 2018 (S&B), the
papers, or the policy-gradient guide of issue #27 ("clip 0.1-0.2, GAE lambda 0.9-0.98, 3-10
epochs, value coefficient 0.5, entropy bonus with decay, gradient clip 0.5-1.0, critic
learning rate >= the actor's"). Where no source fixes a value, the doc says so. Per-task
settings (rl-baselines3-zoo's) are the benchmark's, not these defaults.

Each model can join :class:`learners.config.JobConfig`'s ``learner`` union by its ``algo``
tag; :data:`ONPOLICY_CONFIGS` lists them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal

from pydantic import ConfigDict, Field, model_validator

from robot_io.strict import Config


@dataclass(frozen=True)
class Schedule:
    """How a variant collects and consumes data: ``n_steps`` steps of ``n_envs`` envs per
    update, or (``n_steps`` None) whole ``episodes`` of one env; then ``epochs`` passes of
    ``minibatches`` minibatches over it."""

    n_envs: int = 1
    n_steps: int | None = 1
    episodes: int | None = None
    epochs: int = 1
    minibatches: int = 1


class OnPolicyConfig(Config):
    """What every on-policy variant shares: the networks, the optimizer and the loss weights."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True)

    hidden: tuple[Annotated[int, Field(ge=1, le=4096)], ...] = (64, 64)
    """Hidden sizes of the policy, and of the critic (a separate network). SB3's MlpPolicy
    and CleanRL's ppo.py for PPO and A2C: 64x64. The study's LunarLander A2C actor had one
    hidden layer of 64 (836 parameters). Empty: linear in the observation (the textbook
setting of S&B's chapter 13)."""
    activation: Literal["tanh", "relu"] = "tanh"
    """Torso activation. Tanh in SB3's MlpPolicy and CleanRL's ppo.py."""
    ortho_init: bool = True
    """Orthogonal init, gain sqrt(2) in the torso, 0.01 on the policy output, 1 on the value
    output (SB3's ``ortho_init``, CleanRL's ``layer_init``)."""
    gamma: float = Field(0.99, gt=0, le=1)
    """Discount. SB3, CleanRL."""
    actor_lr: float = Field(1e-3, ge=0, le=1)
    """Policy learning rate. 1e-3: torch's Adam default; no source fixes it for this variant,
    the benchmark sets it per task."""
    critic_lr: float = Field(1e-3, ge=0, le=1)
    """Critic learning rate, >= the actor's (the guide: a critic that lags gives the actor
    stale advantages)."""
    anneal_lr: bool = False
    """Anneal both learning rates linearly to 0 over the run (CleanRL's ``anneal_lr``)."""
    optimizer: Literal["adam", "rmsprop", "sgd"] = "adam"
    """Optimizer of policy and critic (one optimizer, a parameter group each, so the global
    gradient clip sees both). Adam with eps 1e-5 (SB3, CleanRL); RMSprop with alpha 0.99 and
    eps 1e-5 (SB3's A2C); SGD (the textbook updates of S&B)."""
    ent_coef: float = Field(0.0, ge=0, le=10)
    """Entropy bonus coefficient at the start of the run. 0 in SB3's PPO and A2C."""
    ent_coef_final: float | None = Field(None, ge=0, le=10)
    """Entropy coefficient at the end of the run, reached linearly (the guide's "entropy bonus
    with decay"). None: constant."""
    vf_coef: float = Field(0.5, ge=0, le=100)
    """Weight of the critic's loss (mean squared error, as SB3's). SB3, CleanRL, the guide."""
    max_grad_norm: float | None = Field(0.5, gt=0)
    """Global gradient-norm clip over policy and critic. 0.5 in SB3 and CleanRL (the guide:
    0.5-1.0). None: no clipping."""
    normalize_advantage: bool = False
    """Standardise the advantages of each minibatch (mean 0, std 1). Skipped for a minibatch
    of one."""

    explicit_grads: bool = True
    """Differentiate the minibatch loss by hand (:mod:`learners.onpolicy.grads`: the same
    loss, without autograd's graph; tested against autograd) where the variant's networks
    allow (a categorical policy and a V(s) critic). False: autograd."""

    def schedule(self) -> Schedule:
        return Schedule()


class PPOConfig(OnPolicyConfig):
    """PPO (Schulman et al. 2017): clipped surrogate on GAE advantages, ``epochs`` passes of
    ``minibatches`` minibatches over each rollout of vectorised envs (``"algo": "ppo"``).
    Defaults are CleanRL's ppo.py (tuned on CartPole-v1) unless said otherwise."""

    algo: Literal["ppo"] = "ppo"
    """Proximal Policy Optimization with the clipped objective."""
    n_envs: int = Field(4, ge=1, le=1024)
    """Parallel envs (gymnasium's SyncVectorEnv). CleanRL: 4."""
    n_steps: int = Field(128, ge=1, le=100_000)
    """Steps per env in each rollout. CleanRL: 128 (SB3: 2048)."""
    epochs: int = Field(4, ge=1, le=100)
    """Passes over each rollout. CleanRL: 4 (SB3: 10; the guide: 3-10)."""
    minibatches: int = Field(4, ge=1, le=4096)
    """Minibatches per pass (of n_envs x n_steps / minibatches steps). CleanRL: 4."""
    clip_range: float = Field(0.2, gt=0, le=1)
    """Surrogate clip epsilon. SB3, CleanRL, the PPO paper (the guide: 0.1-0.2)."""
    clip_range_vf: float | None = Field(None, gt=0)
    """Clip the new value within this distance of the rollout's. None: no value clipping
    (SB3; CleanRL clips with the surrogate's epsilon, which Andrychowicz et al. 2021 found
    no better or worse)."""
    gae_lambda: float = Field(0.95, ge=0, le=1)
    """GAE lambda. SB3, CleanRL (the guide: 0.9-0.98)."""
    target_kl: float | None = Field(None, gt=0)
    """Stop the update's passes once a minibatch's approximate KL to the rollout's policy
    exceeds 1.5 x this (SB3's early stop). None: never (SB3, CleanRL); 0.01-0.05 are
    typical where it is used."""
    actor_lr: float = Field(2.5e-4, ge=0, le=1)
    """Policy learning rate. CleanRL: 2.5e-4 (SB3: 3e-4)."""
    critic_lr: float = Field(2.5e-4, ge=0, le=1)
    """Critic learning rate: the actor's (CleanRL and SB3 use one rate; the guide: >=)."""
    anneal_lr: bool = True
    """Anneal the learning rates linearly to 0. CleanRL: on."""
    ent_coef: float = Field(0.01, ge=0, le=10)
    """Entropy bonus at the start. CleanRL: 0.01 (SB3: 0)."""
    ent_coef_final: float | None = Field(0.0, ge=0, le=10)
    """Entropy bonus at the end: decayed linearly to 0 (the guide's decay; CleanRL keeps it
    constant)."""
    normalize_advantage: bool = True
    """Per-minibatch advantage standardisation. SB3, CleanRL: on."""

    def schedule(self) -> Schedule:
        return Schedule(self.n_envs, self.n_steps, None, self.epochs, self.minibatches)


class A2CConfig(OnPolicyConfig):
    """A2C (Mnih et al. 2016, synchronous): one gradient step per short rollout of vectorised
    envs, on n-step or GAE advantages (``"algo": "a2c"``). Defaults are SB3's A2C."""

    algo: Literal["a2c"] = "a2c"
    """Advantage actor-critic."""
    n_envs: int = Field(8, ge=1, le=1024)
    """Parallel envs. rl-baselines3-zoo's CartPole-v1 and LunarLander A2C: 8."""
    n_steps: int = Field(5, ge=1, le=100_000)
    """Steps per env in each rollout. SB3: 5 (A3C's t_max)."""
    advantage: Literal["gae", "nstep"] = "gae"
    """``gae``: GAE(``gae_lambda``); with lambda 1 that is each step's return bootstrapped at
    the rollout's end (A3C's and SB3's). ``nstep``: fixed ``n_step``-step targets."""
    gae_lambda: float = Field(1.0, ge=0, le=1)
    """GAE lambda. SB3's A2C: 1.0."""
    n_step: int = Field(5, ge=1, le=100_000)
    """n of the ``nstep`` targets (cut at the rollout's end, so n >= n_steps is lambda 1)."""
    optimizer: Literal["adam", "rmsprop", "sgd"] = "rmsprop"
    """SB3's A2C: RMSprop (alpha 0.99, eps 1e-5)."""
    actor_lr: float = Field(7e-4, ge=0, le=1)
    """SB3's A2C: 7e-4 (one rate for both)."""
    critic_lr: float = Field(7e-4, ge=0, le=1)
    """SB3's A2C: 7e-4."""

    def schedule(self) -> Schedule:
        return Schedule(self.n_envs, self.n_steps, None, 1, 1)


class RobotOnPolicy(Config):
    """What an on-policy learner of a job on a robot task (:class:`RobotPPOConfig`,
    :class:`RobotA2CConfig`) adds to its algorithm's settings: a tanh-Gaussian policy over the
    task's continuous actions, and one rollout per policy version. Over the link every robot
    is one env: each actor collects ``n_steps`` steps with one version, then waits for the
    next; the learner updates once it holds ``n_steps x n_envs`` steps of its current
    version and drops (and counts, ``stale``) any of an older one."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True)

    n_envs: int = Field(1, ge=1, le=8)
    """Envs: the job's robots (it must equal ``num_actors``); ``hilserve train`` steps as
    many envs in its one process. CleanRL's continuous PPO: 1."""
    explicit_grads: bool = False
    """The hand-written gradients cover a categorical policy only: autograd here."""
    rollout_wait: Literal["step", "episode"] = "step"
    """Where an actor waits for the next version once its ``n_steps`` are sent. ``step``: at
    once, mid-episode (a lockstep robot holds still): no step is wasted. ``episode``: at the
    end of its episode (a realtime robot keeps moving while an actor waits): the steps after
    the rollout, chosen by the old version, reach the learner after its update and are
    dropped as stale; a realtime job must use it. No source; this project's choice."""
    obs_norm: Literal["running", "none"] = "running"
    """``running``: observations standardised (inside the policy and critic, so an export acts
    on raw ones) by the mean and variance of every observation so far: the demos' if the job
    has any, then each rollout's, folded in after its update, so the version that acted is
    the one whose statistics it used (CleanRL's continuous PPO wraps its envs in gymnasium's
    ``NormalizeObservation``; SB3's ``VecNormalize`` updates at every step). ``none``."""
    bc_init_steps: int = Field(0, ge=0, le=1_000_000)
    """Behaviour cloning on the job's demos (``datasets``) before the first rollout: this
    many gradient steps regress the policy's mean action onto the demos' actions (squared
    error in [-1, 1], as :mod:`learners.bc`) and the critic onto their discounted returns
    (so the first advantages are not a random critic's). 0: from scratch, as the textbook;
    demos need it. No source; the lecture's "PPO initialised by BC on the demos"."""
    bc_init_batch: int = Field(256, ge=1, le=65_536)
    """Demo transitions per behaviour-cloning step (:class:`learners.bc.BCConfig`'s)."""
    bc_init_lr: float = Field(3e-4, gt=0, le=1)
    """Adam learning rate of behaviour cloning (:class:`learners.bc.BCConfig`'s)."""
    bc_init_std: Literal["fit", "keep"] = "fit"
    """After behaviour cloning, ``fit``: the policy's log std set to the demos' spread about
    the cloned mean (per action dim, the maximum-likelihood std of their pre-squash actions
    ``atanh(a)``, ``a`` clipped to +-0.995; kept within [0.05, 1]), so the first rollouts act
    near the cloned policy; ``keep``: the initial std 1 (``log_std_init`` 0, SB3's), whose
    rollouts act mostly at random around it. No source; measured on lift (seed 0, 20 demos,
    ``benchmarks.ppo_vs_sac``, 20-episode evaluations): from the cloned 60%, ``fit`` 25%, 15%,
    25% at 10k, 20k, 30k env steps, ``keep`` 5%, 10%, 5%."""
    demo_bc_coef: float = Field(0.0, ge=0, le=100)
    """Weight of a behaviour-cloning term on the demos (``datasets``) in every minibatch's
    loss, times ``demo_bc_decay`` to the power of the updates done: the negative
    log-likelihood of a demo minibatch's actions under the policy, as many demo steps as the
    minibatch has rollout steps. The demos hold the policy near them while its own rollouts
    are poor, and let go as training goes on: DAPG's augmented policy gradient (Rajeswaran et
    al. 2018: lambda0 0.1 times the largest advantage, lambda1 0.95 an iteration) in PPO's
    loss. A likelihood, not the squared error of ``bc_init_steps``: with the small std of a
    cloned start the policy gradient grows as 1/std^2 and a squared error's pull is lost
    beside it (measured on lift, weight 1: the demos' squared error 0.04 -> 0.46 in the
    second update). Measured on lift (``benchmarks.ppo_vs_sac``, 3 seeds, 30k env steps,
    after 5,000 cloning steps): 0.3 with decay 0.95 ended at 90 / 90 / 85% (90% reached on
    two seeds), 0 at 25 / 85 / 5%. 0: none, the default (CleanRL's PPO)."""
    demo_bc_decay: float = Field(0.95, gt=0, le=1)
    """The BC term's factor per update (DAPG's lambda1: 0.95). 1: a constant weight."""
    rollout_timeout_s: float = Field(10.0, gt=0, le=3600)
    """How long the learner waits for its rollout to grow before it updates on what it
    holds (``short_updates``): a robot that left the job, or hangs, would otherwise stall
    the robots that sent their share and wait. In a realtime job the learner waits at least
    three of an actor's batches at the task's control rate (a slow robot's steps come in
    batches of ``actor.batch_size``). No source; this project's choice."""


class RobotPPOConfig(RobotOnPolicy, PPOConfig):
    """PPO as a job's learner on the robot tasks (``"learner": {"algo": "ppo"}`` in a
    :class:`learners.config.JobConfig`; :class:`RobotOnPolicy`). Defaults are CleanRL's
    ``ppo_continuous_action.py`` (MuJoCo tasks) unless said otherwise; none of them is tuned
    on the robot tasks yet."""

    n_steps: int = Field(2048, ge=2, le=100_000)
    """Steps per env (robot) with one policy version. CleanRL: 2048 (SB3: 2048)."""
    epochs: int = Field(10, ge=1, le=100)
    """Passes over each rollout. CleanRL: 10 (SB3: 10)."""
    minibatches: int = Field(32, ge=1, le=4096)
    """Minibatches per pass (of 64 steps at the defaults). CleanRL: 32."""
    actor_lr: float = Field(3e-4, ge=0, le=1)
    """Policy learning rate. CleanRL, SB3: 3e-4."""
    critic_lr: float = Field(3e-4, ge=0, le=1)
    """Critic learning rate: the actor's (CleanRL and SB3 use one rate)."""
    ent_coef: float = Field(0.0, ge=0, le=10)
    """Entropy bonus. CleanRL's continuous PPO, SB3: 0 (the learned log std explores)."""
    ent_coef_final: float | None = Field(None, ge=0, le=10)
    """Entropy bonus at the end. None: constant (CleanRL)."""


class RobotA2CConfig(RobotOnPolicy, A2CConfig):
    """A2C as a job's learner on the robot tasks (``"learner": {"algo": "a2c"}``;
    :class:`RobotOnPolicy`): one gradient step per rollout. Defaults are SB3's A2C (which its
    MuJoCo settings in rl-baselines3-zoo keep, bar normalisation); none is tuned on the robot
    tasks yet. Over the link its short rollouts cost a weights round trip every ``n_steps``
    steps."""

    n_steps: int = Field(5, ge=2, le=100_000)
    """Steps per env (robot) with one policy version. SB3: 5 (A3C's t_max)."""


class REINFORCEConfig(OnPolicyConfig):
    """REINFORCE (Williams 1992): Monte Carlo policy gradient on whole episodes of one env
    (``"algo": "reinforce"``), weighted by the total or the future return, less a baseline."""

    algo: Literal["reinforce"] = "reinforce"
    """Monte Carlo policy gradient."""
    returns: Literal["total", "future"] = "future"
    """``total``: every step weighted by its episode's return G_0 (Williams 1992);
    ``future``: by the reward-to-go G_t (S&B section 13.3), less variance, same expectation."""
    baseline: Literal["value", "running_mean", "none"] = "value"
    """What is subtracted from the return: a learned V(s) fitted to the reward-to-go (S&B
    section 13.4, "REINFORCE with baseline"); a running mean of the returns (Williams 1992's
    reinforcement baseline); nothing."""
    baseline_decay: float = Field(0.9, ge=0, lt=1)
    """Running-mean baseline: b <- decay * b + (1 - decay) * mean(returns) after each update.
    No source fixes it."""
    episodes: int = Field(1, ge=1, le=1000)
    """Episodes per update. S&B: 1."""
    normalize_advantage: bool = False
    """Standardise the weights of each update. Off: standardising subtracts the update's mean
    return, a baseline of its own that hides the ``baseline`` options (measured here: future
    return with and without the running mean gave the same run). pytorch/examples'
    reinforce.py standardises."""

    def schedule(self) -> Schedule:
        return Schedule(1, None, self.episodes, 1, 1)


class QACConfig(OnPolicyConfig):
    """Q actor-critic (``"algo": "qac"``, discrete actions): the actor follows a learned
    Q(s, a), the critic learns by expected SARSA, r + gamma * sum_a' pi(a'|s') Q(s', a').
    The study's per-step form updates after every step, its per-episode form once per
    episode; both optionally normalised and with a baseline."""

    algo: Literal["qac"] = "qac"
    """Q actor-critic (S&B section 13.5 with a Q critic; Konda & Tsitsiklis 2000)."""
    form: Literal["step", "episode"] = "episode"
    """``step``: an update after every env step; ``episode``: one per episode."""
    baseline: bool = True
    """Weight the log-probs by Q(s,a) - V(s), V(s) = sum_a pi(a|s) Q(s,a) (the advantage);
    off, by Q(s,a) itself (the study's plain form)."""
    normalize_advantage: bool = True
    """Standardise the weights of each update (the study's "normalised" per-episode form;
    the per-step form's batch of one is left as it is)."""
    episodes: int = Field(1, ge=1, le=1000)
    """Episodes per update of the per-episode form."""
    n_envs: int = Field(1, ge=1, le=1024)
    """Parallel envs of the per-step form, each update a batch of one step of each (1: the
    study's single stream). The per-episode form runs one env."""
    critic_lr: float = Field(1e-2, ge=0, le=1)
    """Critic learning rate, 10x the actor's. Measured here (CartPole-v1, seed 0, the
    per-episode form with baseline): with 1e-3 the actor followed the barely trained critic's
    preference for one action and collapsed onto it (greedy return 9 at 20k env steps);
    with 1e-2, 380."""

    @model_validator(mode="after")
    def _one_env_per_episode(self):
        if self.form == "episode" and self.n_envs != 1:
            raise ValueError("qac's per-episode form runs one env: n_envs > 1 needs form step")
        return self

    def schedule(self) -> Schedule:
        if self.form == "step":
            return Schedule(n_envs=self.n_envs)
        return Schedule(1, None, self.episodes, 1, 1)


class TracedConfig(OnPolicyConfig):
    """What the per-step variants with eligibility traces share: their env streams."""

    n_envs: int = Field(1, ge=1, le=1024)
    """Parallel envs, each with its own traces; the update after every step of all of them
    is the mean of their traced steps. 1: the textbook's single stream (S&B; Konda and
    Tsitsiklis). More cost about as much per update (the per-env gradients are one
    vectorised call), so they multiply env steps per second."""

    def schedule(self) -> Schedule:
        return Schedule(n_envs=self.n_envs)


class TDLambdaACConfig(TracedConfig):
    """Actor-critic with eligibility traces (S&B section 13.6, "Actor-Critic with Eligibility
    Traces (episodic)"), ``"algo": "td_lambda_ac"``: after every env step,
    z_w <- gamma lam_w z_w + grad V(s), z_th <- gamma lam_th z_th + I grad log pi(a|s),
    w <- w + a_w delta z_w, th <- th + a_th delta z_th, with the TD error delta."""

    algo: Literal["td_lambda_ac"] = "td_lambda_ac"
    """Online TD(lambda) actor-critic with accumulating traces."""
    lam_critic: float = Field(0.9, ge=0, le=1)
    """The critic's trace decay lambda^w. No source fixes it; 0.9 sits in the guide's GAE
    range."""
    lam_actor: float = Field(0.9, ge=0, le=1)
    """The actor's trace decay lambda^theta, as the critic's."""
    discount_actor: bool = False
    """Weight the actor's t-th step by I = gamma^t, as S&B's box does. Off: as most
    implementations (Thomas 2014: biased, but the late steps of long episodes still learn)."""
    max_grad_norm: float | None = Field(None, gt=0)
    """Clip the traced update. None: none (S&B)."""
    actor_lr: float = Field(1e-4, ge=0, le=1)
    """Policy learning rate. Measured here (CartPole-v1, seed 0, Adam): 1e-3 gave greedy
    return 52 at 5k env steps, 1e-4 gave 345 (404 at 10k)."""
    critic_lr: float = Field(1e-3, ge=0, le=1)
    """Critic learning rate, 10x the actor's (S&B's examples step the critic faster)."""


class KondaACConfig(TracedConfig):
    """The Konda-Tsitsiklis actor-critic (Konda & Tsitsiklis 2000), ``"algo": "konda_ac"``:
    the critic Q(s, a) = V(s) + w . phi(s, a) is linear in the compatible features
    phi = grad_theta log pi(a|s) (Sutton et al. 2000), learnt by TD(lambda); the actor steps
    along (w . phi) phi. phi has zero mean under pi, so w . phi is an advantage and
    E_pi Q(s', .) = V(s'), the expected-SARSA bootstrap."""

    algo: Literal["konda_ac"] = "konda_ac"
    """Actor-critic with a compatible (linear in grad log pi) critic."""
    lam: float = Field(1.0, ge=0, le=1)
    """Trace decay of the critic's TD(lambda). The study's variant is "kondaTD(1)"; Konda and
    Tsitsiklis show the critic's bias vanishes as lambda -> 1."""
    advantage_lr: float = Field(1e-3, ge=0, le=1)
    """Learning rate of w (the compatible part of the critic); no source fixes it."""
    max_grad_norm: float | None = Field(None, gt=0)
    """Clip the traced update. None: none (Konda & Tsitsiklis)."""
    actor_lr: float = Field(1e-4, ge=0, le=1)
    """Policy learning rate. Measured here (CartPole-v1, seed 0): 1e-3 gave greedy return 28
    at 5k env steps, 1e-4 gave 123 (218 at 10k and 15k)."""
    critic_lr: float = Field(1e-3, ge=0, le=1)
    """Learning rate of V, 10x the actor's, as for TD(lambda)."""


ONPOLICY_CONFIGS = (
    PPOConfig,
    A2CConfig,
    REINFORCEConfig,
    QACConfig,
    TDLambdaACConfig,
    KondaACConfig,
)
"""The on-policy learners' configs, for :class:`learners.config.JobConfig`'s union."""

ONPOLICY_ALGOS = tuple(c.model_fields["algo"].default for c in ONPOLICY_CONFIGS)
"""Their ``algo`` tags: ppo, a2c, reinforce, qac, td_lambda_ac, konda_ac."""

OnPolicyLearner = (
    PPOConfig | A2CConfig | REINFORCEConfig | QACConfig | TDLambdaACConfig | KondaACConfig
)
