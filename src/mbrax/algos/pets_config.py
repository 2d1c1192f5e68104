"""PETS's configuration: everything a run needs besides the task."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from mbrax.exploration import ExplorationConfig
from mbrax.models.ensemble import ModelConfig
from mbrax.models.fit import FitConfig
from mbrax.planners.config import PlannerConfig
from mbrax.rollout import METHODS
from mbrax.safety.config import SafetyConfig

# Sized for 2 CPU cores (PETS-paper sizes cost seconds per step there): five members of three
# 128-unit layers, one particle per member, iCEM with 160 samples: about 0.1 s per step.
DEFAULT_ENSEMBLE = ModelConfig(kind="gaussian", members=5, hidden=(128, 128, 128))
DEFAULT_FITTING = FitConfig(max_epochs=100, patience=10)

# A preset for tasks whose reward is an alive bonus that a termination ends (InvertedPendulum,
# Hopper): random seed episodes last a few steps there, and every plan that survives the
# horizon scores the same, so the planner drifts to a rail end or a limit the model never saw.
ALIVE_BONUS = dict(seed_steps=200, support_cost=0.05)


@dataclass(frozen=True)
class PETSConfig:
    """Everything a PETS run needs besides the task."""

    episodes: int = 15
    """real episodes, the random seed episodes included"""
    seed_episodes: int = 1
    """episodes of uniformly random actions before the first fit (learned models only)"""
    seed_steps: int = 0
    """the seed episodes go on, from new resets, until they hold at least this many steps
    (random episodes of a task that terminates early can last a few steps)"""
    model: Literal["ensemble", "gp", "physics", "oracle"] = "ensemble"
    """what the planner plans through: the MLP ensemble, a GP on at most ``gp_points`` points,
    the task's physics with the parameters of ``physics_params``, or the task's true dynamics
    from the true state (oracle, pure-JAX tasks)"""
    propagation: Literal["ts1", "tsinf", "mean", "all"] = "tsinf"
    """trajectory sampling: a member drawn per particle and step (ts1) or per particle (tsinf),
    the members' mean (mean), or every member's own mean rollout (all)"""
    particles: int | None = None
    """trajectories sampled per candidate (ts1/tsinf: a multiple of the members used); None:
    one per member used (``n_particles``)"""
    assignment: Literal["random", "stratified"] = "random"
    """tsinf: members assigned to particles at random in every planning call (PETS), or
    particle p to member p mod members (stratified)"""
    deterministic_noise: bool = False
    """a deterministic ensemble's particles also draw noise of its holdout-MSE variance (off:
    they follow the members' means, PETS's DE-TS)"""
    support_cost: float | None = None
    """cost per box width that an imagined state (before a termination) lies out of the box
    of the data seen so far, summed over the dimensions and the steps, taken off the return
    the planner ranks: the model is not trusted where it saw no data (a rail end, a wall, a
    joint limit it never hit). Small, it breaks the ties between plans that earn the same, as
    every plan that survives the horizon does under an alive bonus; None: off"""
    support_margin: float = 0.0
    """the box of ``support_cost``, widened by this share of its width on both sides"""
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    ensemble: ModelConfig = field(default_factory=lambda: DEFAULT_ENSEMBLE)
    fitting: FitConfig = field(default_factory=lambda: DEFAULT_FITTING)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    exploration: ExplorationConfig = field(default_factory=ExplorationConfig)
    """the ensemble's disagreement added to the planner's objective (mbrax.exploration)"""
    gp_points: int = 256
    """model gp: the most training points the GP keeps (chosen greedily beyond)"""
    physics_params: str | None = None
    """model physics: the parameter file `mbrax sysid --out FILE` saved (None: the true
    ones)"""
    estimator: Literal["none", "ekf", "ukf", "pf"] = "none"
    """on a partially observed task (--obs positions): the filter of its state from the
    measurements, through the task's physics; the planner, the safety filter and the model's
    data take its mean (none: act on the observation)"""
    estimator_particles: int = 1000
    """estimator pf: the particles"""
    policy_share: float = 0.0
    """MPC with a policy: this share of the planner's population follows a policy that imitates
    the executed actions (algos.pets_act), closed loop through the model; 0: none"""
    policy_noise: float = 0.2
    """the std of the noise on the policy's actions, in half-widths of the action box"""
    policy_steps: int = 500
    """Adam steps of the policy's behaviour cloning after every model fit"""
    policy_hidden: tuple[int, ...] = (64, 64)
    """the policy's hidden layers"""
    estimates: Literal["smoothed", "filtered"] = "smoothed"
    """with an estimator, the states the model learns from: each episode's RTS-smoothed
    states (every measurement of the episode behind each) or the filter's means as it acted"""

    def __post_init__(self):
        if self.model == "learned":  # the name before GPs and physics models could be planned
            object.__setattr__(self, "model", "ensemble")
        if self.episodes <= 0:
            raise ValueError(f"episodes must be positive, got {self.episodes}")
        if self.seed_episodes < 0:
            raise ValueError(f"seed episodes must be non-negative, got {self.seed_episodes}")
        if self.seed_steps < 0:
            raise ValueError(f"seed steps must be non-negative, got {self.seed_steps}")
        if self.particles is not None and self.particles <= 0:
            raise ValueError(f"particles must be positive, got {self.particles}")
        if self.propagation not in METHODS:
            raise ValueError(
                f"unknown propagation '{self.propagation}'; choose one of: {', '.join(METHODS)}"
            )
        if self.assignment not in ("random", "stratified"):
            raise ValueError(f"unknown assignment '{self.assignment}'; choose random or stratified")
        if self.model not in MODELS:
            raise ValueError(f"unknown model '{self.model}'; choose one of: {', '.join(MODELS)}")
        if not self.support_margin >= 0:
            raise ValueError(f"support margin must be >= 0, got {self.support_margin}")
        if self.support_cost is not None and not self.support_cost >= 0:
            raise ValueError(f"support cost must be >= 0, got {self.support_cost}")
        if self.gp_points <= 0:
            raise ValueError(f"gp points must be positive, got {self.gp_points}")
        if self.estimator_particles < 1:
            raise ValueError(f"estimator particles must be positive, got "
                             f"{self.estimator_particles}")  # fmt: skip
        if not 0.0 <= self.policy_share < 1.0:
            raise ValueError(f"policy share must be in [0, 1), got {self.policy_share}")
        if self.policy_share and self.planner.name == "random":
            raise ValueError("a policy's candidates need a sampling planner (cem, icem, mppi)")
        if self.policy_noise < 0 or self.policy_steps < 1:
            raise ValueError(f"policy noise must be >= 0 and policy steps positive, got "
                             f"{self.policy_noise} and {self.policy_steps}")  # fmt: skip
        if self.estimates not in ("smoothed", "filtered"):
            raise ValueError(f"unknown estimates '{self.estimates}'; choose smoothed or filtered")
        if self.physics_params is not None and self.model != "physics":
            raise ValueError("physics params are for the physics model (model='physics')")
        if self.model != "ensemble" and (self.ensemble.recalibrate != "none"
                                         or self.ensemble.dropout > 0):  # fmt: skip
            raise ValueError("recalibration and MC dropout are options of the ensemble "
                             f"(model='ensemble'), not of model='{self.model}'")  # fmt: skip
        n_used = self.members_used
        if self.exploration.on and (self.model != "ensemble" or n_used < 2):
            raise ValueError("the exploration bonus is the members' disagreement: it needs the "
                             f"ensemble with 2 or more members used (model='{self.model}', "
                             f"{n_used} used)")  # fmt: skip
        if self.propagation in ("ts1", "tsinf") and self.n_particles % n_used:
            raise ValueError(
                f"particles ({self.particles}) must be a multiple of the members used ({n_used})"
            )

    n_particles = property(lambda self: self.particles or self.members_used,
                           doc="``particles``, or one per member used")  # fmt: skip

    def bonus_weight(self, episode):
        """The exploration bonus's weight in episode ``episode`` (0-based, the seed episodes
        counted; traced or not), decayed from the first planned one; None when off."""
        return self.exploration.weight_at(episode - self.seed_episodes)

    @property
    def members_used(self) -> int:
        """How many members the planner propagates: the elites of the ensemble, else 1."""
        if self.model != "ensemble":
            return 1
        return self.ensemble.members if self.fitting.elites is None else self.fitting.elites


MODELS = ("ensemble", "gp", "physics", "oracle")
