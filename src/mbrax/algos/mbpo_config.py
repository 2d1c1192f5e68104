"""MBPO's configuration and the paper's per-task presets.

The paper's values (Janner et al. 2019, appendix C; the official implementation's
per-environment configs and its model): an epoch of 1000 env steps (250 for InvertedPendulum), a
model refit every 250 env steps, 100k branched rollouts started after each refit, 5% real data
in every SAC minibatch, 20 SAC updates per env step (10 for InvertedPendulum), the model buffer
keeping one epoch of rollouts, a probabilistic ensemble of 7 members of 4 hidden layers of 200
units with the 5 best by holdout error used for rollouts, 5000 env steps of random exploration
before the first fit (500 for InvertedPendulum), and the rollout length linear in the epoch,
``(min_epoch, max_epoch, min_length, max_length)``: Hopper ``(20, 150, 1, 15)`` (as the official
config has it), InvertedPendulum ``(1, 15, 1, 1)`` (one step throughout).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

from mbrax.models.ensemble import ModelConfig
from mbrax.models.fit import FitConfig
from mbrax.planners.config import PlannerConfig
from mbrax.policies.sac import SACConfig
from mbrax.policy_prior import check_share

PAPER_ENSEMBLE = ModelConfig(kind="gaussian", members=7, hidden=(200, 200, 200, 200))
PAPER_FITTING = FitConfig(elites=5, holdout=0.2, patience=5)
# CPU-sized defaults: a smaller ensemble, a cap on the epochs of each (warm-started) refit
DEFAULT_ENSEMBLE = ModelConfig(kind="gaussian", members=7, hidden=(200, 200, 200))
DEFAULT_FITTING = FitConfig(elites=5, max_epochs=30, patience=5)
CPU_ENSEMBLE = ModelConfig(kind="gaussian", members=5, hidden=(128, 128, 128))
CPU_FITTING = FitConfig(elites=4, max_epochs=5, patience=5)
DEFAULT_SAC = SACConfig(buffer_capacity=100_000, warmup_steps=0, chunk_steps=250)
# act="plan": iCEM through the ensemble, short (the SAC critic closes the return), executing the
# best candidate evaluated, so a plan is the policy's exactly when it is one of its candidates
PLAN_PLANNER = PlannerConfig(name="icem", horizon=10, population=100, elites=10, iterations=2)
ACTS = ("policy", "plan")


@dataclass(frozen=True)
class MBPOConfig:
    """Everything an MBPO run needs besides the task (defaults: the paper's where it fits on 2
    CPU cores; the CPU-sized ones say so)."""

    sac: SACConfig = field(default_factory=lambda: DEFAULT_SAC)
    """the policy learner; its buffer is the real-data buffer (buffer_capacity). Its
    warmup_steps, updates_per_step and chunk_steps are not used: init_steps, updates_per_step
    and model_train_freq below take their place; n_envs must be 1"""
    ensemble: ModelConfig = field(default_factory=lambda: DEFAULT_ENSEMBLE)
    """the probabilistic ensemble (paper: 7 members of 4 x 200 units; default 3 x 200)"""
    fitting: FitConfig = field(default_factory=lambda: DEFAULT_FITTING)
    """how the ensemble is refitted, warm-started, on all real data (elites: the members
    rollouts draw from, paper 5 of 7; max_epochs caps each refit, the paper trains to early
    stopping)"""
    epoch_length: int = 1000
    """env steps per epoch, the unit of the rollout-length schedule and of model_retain_epochs
    (paper: 1000; 250 for InvertedPendulum)"""
    model_train_freq: int = 250
    """F: env steps between model refits, each followed by a batch of rollouts (paper: 250);
    also the env steps of one compiled chunk"""
    rollout_batch_size: int = 1000
    """M: branched model rollouts started after each refit, from real states (paper: 100000;
    CPU-sized default 1000)"""
    rollout_schedule: tuple[int, int, int, int] = (20, 150, 1, 15)
    """(min_epoch, max_epoch, min_length, max_length): the rollout length k is min_length up
    to min_epoch, then linear in the epoch up to max_length at max_epoch, epochs counted from
    the first fit (Hopper's: (20, 150, 1, 15))"""
    real_ratio: float = 0.05
    """share of real transitions in every SAC minibatch, the rest from the model buffer
    (paper: 0.05)"""
    updates_per_step: int = 10
    """G: SAC gradient updates after every env step (paper: 20; CPU-sized default 10)"""
    model_retain_epochs: int = 1
    """epochs of rollouts the model buffer keeps: it samples from the newest
    model_retain_epochs x (rollout_batch_size x epoch_length / model_train_freq) x k
    transitions (paper: 1)"""
    termination: Literal["task", "model"] = "task"
    """what ends a model rollout: the task's terminated(next_obs) on the predicted observation,
    or the ensemble's learned termination head (needs --ensemble.learn-termination)"""
    init_steps: int = 5000
    """env steps of uniformly random actions before the first fit; no SAC update before it
    (paper: 5000; 500 for InvertedPendulum); a multiple of model_train_freq"""
    act: Literal["policy", "plan"] = "policy"
    """how MBPO acts in the environment and is evaluated: its SAC actor (the paper), or MPC
    through its own ensemble with the planner below (SAC still learns as before, from the
    planner's real transitions and the model rollouts)"""
    planner: PlannerConfig = field(default_factory=lambda: PLAN_PLANNER)
    """act plan: the sampling planner (random, cem, icem, mppi), its candidates propagated by
    TS-inf with one particle per elite"""
    policy_share: float = 0.0
    """act plan: this share of the planner's population follows the SAC actor closed loop
    through the ensemble's mean, at equal total population (mbrax.policy_prior); 0: none"""
    policy_noise: float = 1.0
    """the SAC actor's own noise on its candidates, scaled: 1 samples its stochastic policy,
    0 follows its mean"""
    plan_value: bool = True
    """act plan: the SAC critic Q(s, a) closes every candidate's return at the horizon,
    discounted by sac.discount (as LOOP); false: the plain H-step return"""

    def __post_init__(self):
        for name in ("epoch_length", "model_train_freq", "rollout_batch_size",
                     "updates_per_step", "model_retain_epochs"):  # fmt: skip
            if getattr(self, name) <= 0:
                raise ValueError(f"{name.replace('_', ' ')} must be positive, "
                                 f"got {getattr(self, name)}")  # fmt: skip
        if len(self.rollout_schedule) != 4:
            raise ValueError(f"rollout schedule needs (min_epoch, max_epoch, min_length, "
                             f"max_length), got {self.rollout_schedule}")  # fmt: skip
        e0, e1, k0, k1 = self.rollout_schedule
        if not (0 <= e0 <= e1 and 1 <= k0 <= k1):
            raise ValueError("rollout schedule needs 0 <= min_epoch <= max_epoch and 1 <= "
                             f"min_length <= max_length, got {self.rollout_schedule}")  # fmt: skip
        if not 0.0 <= self.real_ratio <= 1.0:
            raise ValueError(f"real ratio must be in [0, 1], got {self.real_ratio}")
        if self.init_steps < 0 or self.init_steps % self.model_train_freq:
            raise ValueError(f"init steps ({self.init_steps}) must be a non-negative multiple "
                             f"of model train freq ({self.model_train_freq})")  # fmt: skip
        if self.sac.n_envs != 1:
            raise ValueError(f"MBPO steps one environment; got n_envs {self.sac.n_envs}")
        if self.termination == "model" and not self.ensemble.learn_termination:
            raise ValueError("termination 'model' needs an ensemble with a termination head "
                             "(--ensemble.learn-termination)")  # fmt: skip
        if self.act not in ACTS:
            raise ValueError(f"unknown act '{self.act}'; choose one of: {', '.join(ACTS)}")
        check_share(self.policy_share, self.planner.population, self.planner.name)
        if self.policy_share and self.act != "plan":
            raise ValueError("a policy share seeds the planner: it needs act plan")
        if self.policy_share and self.planner.name != "mppi" and self.planner.execute != "best":
            raise ValueError("a policy share with --planner.execute mean cannot tell the "
                             "policy's plans: execute best")  # fmt: skip
        if self.policy_noise < 0:
            raise ValueError(f"policy noise must be >= 0, got {self.policy_noise}")
        if self.model_capacity < self.rollout_batch_size * self.max_length:
            raise ValueError(f"the model buffer ({self.model_capacity}) must hold one batch of "
                             f"rollouts ({self.rollout_batch_size} x {self.max_length}): "
                             "epoch length must be at least model train freq")  # fmt: skip

    @property
    def max_length(self) -> int:
        return self.rollout_schedule[3]

    @property
    def rollouts_per_epoch(self) -> int:
        return self.rollout_batch_size * self.epoch_length // self.model_train_freq

    @property
    def model_capacity(self) -> int:
        """The model buffer's fixed capacity: the retained epochs at the longest rollouts."""
        return self.model_retain_epochs * self.rollouts_per_epoch * self.max_length

    @property
    def n_real(self) -> int:
        """Real transitions in each SAC minibatch of ``sac.batch_size``."""
        return int(round(self.real_ratio * self.sac.batch_size))

    def rollout_length(self, epoch: int) -> int:
        """k at ``epoch`` (epochs counted from the first fit, as the paper's training loop)."""
        e0, e1, k0, k1 = self.rollout_schedule
        if e1 == e0:
            return k1 if epoch >= e1 else k0
        frac = min(max((epoch - e0) / (e1 - e0), 0.0), 1.0)
        return int(k0 + frac * (k1 - k0))


def _paper(**kw) -> MBPOConfig:
    base = dict(ensemble=PAPER_ENSEMBLE, fitting=PAPER_FITTING, rollout_batch_size=100_000,
                updates_per_step=20)  # fmt: skip
    return MBPOConfig(**(base | kw))


def _sac(**kw) -> SACConfig:
    return dataclasses.replace(DEFAULT_SAC, **kw)


# the built-ins, CPU-sized (see PRESETS below), one config for both swing-ups
BUILTIN = MBPOConfig(
    sac=_sac(hidden=(128, 128), buffer_capacity=50_000),
    ensemble=CPU_ENSEMBLE,
    fitting=CPU_FITTING,
    model_train_freq=200,
    rollout_batch_size=1000,
    rollout_schedule=(0, 5, 1, 10),
    updates_per_step=5,
    init_steps=400,
)

PRESETS: dict[str, MBPOConfig] = {
    # the paper's values (Table 1 / the official per-environment configs)
    "hopper": _paper(
        sac=_sac(target_entropy=-1.0, buffer_capacity=1_000_000),
        rollout_schedule=(20, 150, 1, 15),
        init_steps=5000,
    ),  # fmt: skip
    "inverted-pendulum": _paper(
        sac=_sac(target_entropy=-0.05),
        epoch_length=250,
        updates_per_step=10,
        rollout_schedule=(1, 15, 1, 1),
        init_steps=500,
    ),  # fmt: skip
    # the built-ins, CPU-sized (about 40 ms of CPU per env step on 2 cores): SAC with two
    # layers of 128 and 5 updates per env step, PETS's ensemble (5 x 128 x 3, the best 4 roll
    # out) refitted for at most 5 epochs after every 200-step episode, two random episodes
    # first, the rollout length growing from 1 to 10 over the first 5 epochs of 1000 steps
    "cartpole-swingup": BUILTIN,
    "pendulum-swingup": BUILTIN,
}

__all__ = ["MBPOConfig", "PRESETS"]
