"""MPQ(lambda)'s configuration: everything a run needs besides the task.

Defaults are sized for cartpole-swingup on 2 CPU cores (``benchmarks/mpq_cartpole.py``): the
PETS ensemble (five Gaussian members of three 128-unit layers), MPPI with 200 samples and 2
iterations at horizon 8 and temperature 0.1, twin 128 x 128 critics learned by 8 rounds of
fitted Q iteration after every episode (2048 soft targets, 100 Adam steps each), discount 0.95.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from mbrax.models.ensemble import ModelConfig
from mbrax.models.fit import FitConfig
from mbrax.planners.config import PlannerConfig
from mbrax.policy_prior import check_share
from mbrax.rollout import METHODS

DEFAULT_PLANNER = PlannerConfig(name="mppi", horizon=8, population=200, iterations=2,
                                temperature=0.1, noise_std=0.5)  # fmt: skip
DEFAULT_ENSEMBLE = ModelConfig(kind="gaussian", members=5, hidden=(128, 128, 128))
DEFAULT_FITTING = FitConfig(max_epochs=50, patience=10)
MODELS = ("ensemble", "oracle")


@dataclass(frozen=True)
class MPQConfig:
    """Everything an MPQ(lambda) run needs besides the task."""

    episodes: int = 50
    """real episodes, the random seed episodes included (cartpole-swingup: 200 steps each)"""
    seed_episodes: int = 1
    """episodes of uniformly random actions before the first fit (model ensemble only)"""
    model: Literal["ensemble", "oracle"] = "ensemble"
    """what MPPI plans through: the MLP ensemble fitted on the real data, or the task's true
    dynamics from the true state (oracle: pure-JAX tasks whose observation determines the
    state, for the Q targets)"""
    lam: float = 1.0
    """lambda_0, the blend's weight at the first MPC episode, in [0, 1]: 1 is MPC through the
    model closed by the learned Q, 0 the learned Q alone"""
    lam_decay: float = 0.1
    """kappa of the paper's schedule lambda_t = lambda_0 / (1 + kappa sqrt(t)), t the MPC
    episodes done (0: lambda stays lambda_0)"""
    lam_min: float = 0.0
    """the schedule never goes below this"""
    discount: float = 0.95
    """gamma of the estimates and of the Q targets, in (0, 1] (cartpole-swingup: at 0.99 the
    soft targets' optimism, amplified by 1 / (1 - gamma^H), ran Q up to 60 with the real
    returns near 0)"""
    q_hidden: tuple[int, ...] = (128, 128)
    """hidden layer sizes of each twin critic"""
    q_lr: float = 1e-3
    """Adam learning rate of the critics"""
    q_rounds: int = 8
    """rounds of fitted Q iteration after every episode: each computes the targets of
    ``q_targets`` transitions with the planner under the critics of its start, then takes
    ``q_updates`` Adam steps on them"""
    q_targets: int = 2048
    """real transitions (drawn from the whole buffer) whose targets a round computes"""
    q_updates: int = 100
    """Adam steps of a round, on minibatches of ``q_batch`` of its targets"""
    q_batch: int = 128
    """targets per Adam step"""
    target_samples: int = 32
    """MPPI samples around the warm start at s' whose free energy is the soft target"""
    target_members: int = 1
    """ensemble members (drawn at random among the elites for every update) that the targets'
    samples are rolled through, one particle each"""
    propagation: Literal["ts1", "tsinf", "mean", "all"] = "tsinf"
    """trajectory sampling of the planner's candidates (see PETS)"""
    particles: int | None = None
    """trajectories per candidate (ts1/tsinf: a multiple of the members used); None: one per
    member"""
    policy_share: float = 0.0
    """MPC with a policy: this share of MPPI's population follows a student that imitates the
    executed actions (mbrax.policy_prior), closed loop through the model's mean (the true
    dynamics for the oracle), at equal total population; 0: none"""
    policy_noise: float = 0.2
    """the std of the noise on the policy's actions, in half-widths of the action box"""
    policy_steps: int = 500
    """Adam steps of the policy's behaviour cloning before every MPC episode"""
    policy_hidden: tuple[int, ...] = (64, 64)
    """the policy's hidden layers"""
    planner: PlannerConfig = field(default_factory=lambda: DEFAULT_PLANNER)
    """the MPC planner: MPPI (the soft targets are its free energy)"""
    ensemble: ModelConfig = field(default_factory=lambda: DEFAULT_ENSEMBLE)
    fitting: FitConfig = field(default_factory=lambda: DEFAULT_FITTING)

    def __post_init__(self):
        if self.episodes <= 0:
            raise ValueError(f"episodes must be positive, got {self.episodes}")
        if self.seed_episodes < 0:
            raise ValueError(f"seed episodes must be non-negative, got {self.seed_episodes}")
        if self.model not in MODELS:
            raise ValueError(f"unknown model '{self.model}'; choose one of: {', '.join(MODELS)}")
        if self.planner.name != "mppi":
            raise ValueError(f"MPQ plans with MPPI (its targets are MPPI's free energy), not "
                             f"'{self.planner.name}'")  # fmt: skip
        for name in ("lam", "lam_min"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if not self.lam_decay >= 0:
            raise ValueError(f"lam decay must be >= 0, got {self.lam_decay}")
        if not 0.0 < self.discount <= 1.0:
            raise ValueError(f"discount must be in (0, 1], got {self.discount}")
        if not self.q_hidden or any(h <= 0 for h in self.q_hidden):
            raise ValueError(f"q hidden sizes must be positive and non-empty, got "
                             f"{self.q_hidden}")  # fmt: skip
        if not self.q_lr > 0:
            raise ValueError(f"q lr must be positive, got {self.q_lr}")
        for name in ("q_batch", "q_targets", "q_updates", "target_samples", "target_members"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name.replace('_', ' ')} must be positive, got "
                                 f"{getattr(self, name)}")  # fmt: skip
        if self.q_rounds < 0:
            raise ValueError(f"q rounds must be non-negative, got {self.q_rounds}")
        if self.propagation not in METHODS:
            raise ValueError(f"unknown propagation '{self.propagation}'; choose one of: "
                             f"{', '.join(METHODS)}")  # fmt: skip
        if self.particles is not None and self.particles <= 0:
            raise ValueError(f"particles must be positive, got {self.particles}")
        check_share(self.policy_share, self.planner.population, self.planner.name)
        if self.policy_noise < 0 or self.policy_steps < 1:
            raise ValueError(f"policy noise must be >= 0 and policy steps positive, got "
                             f"{self.policy_noise} and {self.policy_steps}")  # fmt: skip
        if not self.policy_hidden or any(h <= 0 for h in self.policy_hidden):
            raise ValueError(f"policy hidden sizes must be positive and non-empty, got "
                             f"{self.policy_hidden}")  # fmt: skip
        k = self.members_used
        if self.propagation in ("ts1", "tsinf") and self.n_particles % k:
            raise ValueError(f"particles ({self.particles}) must be a multiple of the members "
                             f"used ({k})")  # fmt: skip
        if self.model == "ensemble" and self.target_members > k:
            raise ValueError(f"target members ({self.target_members}) cannot exceed the members "
                             f"used ({k})")  # fmt: skip

    @property
    def members_used(self) -> int:
        """The members the planner propagates: the elites of the ensemble, else all of them."""
        return self.ensemble.members if self.fitting.elites is None else self.fitting.elites

    n_particles = property(lambda self: self.particles or self.members_used,
                           doc="``particles``, or one per member used")  # fmt: skip


__all__ = ["DEFAULT_ENSEMBLE", "DEFAULT_FITTING", "DEFAULT_PLANNER", "MODELS", "MPQConfig"]
