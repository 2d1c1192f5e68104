"""The MPC planner as a configuration: a frozen dataclass with the main hyperparameters of every
sampling planner, and the planner it builds for a task."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from mbrax.planners import make_planner
from mbrax.planners._common import DEFAULT_VIOLATION_PENALTY
from mbrax.types import Planner, TaskSpec


@dataclass(frozen=True)
class PlannerConfig:
    """The MPC planner and its main hyperparameters (unused ones are ignored by a planner)."""

    name: Literal["cem", "icem", "mppi", "random"] = "icem"
    """the sampling planner: CEM, iCEM (colored noise, decaying population), MPPI or random
    shooting"""
    horizon: int = 25
    """steps of every planned action sequence"""
    population: int = 160
    """candidate sequences per iteration (iCEM: in its first iteration)"""
    iterations: int = 3
    """refits of the sampling distribution (mppi: weighted updates) per planning call"""
    elites: int = 16
    """cem/icem: the best candidates the distribution is refitted to"""
    momentum: float = 0.1
    """cem/icem: share of the previous mean and std kept at every refit"""
    beta: float = 2.0
    """icem: exponent of the colored noise (0: white, 2: brown)"""
    decay: float = 1.25
    """icem: the population shrinks by this factor (>= 1) per iteration, to no fewer than
    2 * elites"""
    keep_elites: float = 0.3
    """icem: share of the elites, in [0, 1], carried into the next iteration and, shifted, the
    next planning call"""
    temperature: float = 1.0
    """mppi: temperature of the exponential weights"""
    noise_std: float = 0.5
    """mppi: sampling std, in action units"""
    violation_penalty: float = DEFAULT_VIOLATION_PENALTY
    """cost of one predicted constraint violation when ranking plans (0: blind to constraints)"""
    execute: Literal["best", "mean"] = "best"
    """cem/icem: execute the best candidate evaluated, or the final refitted mean (as PETS)"""

    def __post_init__(self):
        if self.execute not in ("best", "mean"):
            raise ValueError(f"unknown plan to execute '{self.execute}'; choose best or mean")
        if not self.violation_penalty >= 0:
            raise ValueError(f"violation penalty must be >= 0, got {self.violation_penalty}")
        for name in ("horizon", "population", "iterations", "elites"):
            if getattr(self, name) <= 0:
                raise ValueError(f"planner {name} must be positive, got {getattr(self, name)}")
        if self.name not in ("cem", "icem", "mppi", "random"):
            raise ValueError(
                f"unknown planner '{self.name}'; choose one of: cem, icem, mppi, random"
            )
        if self.name in ("cem", "icem") and self.elites > self.population:
            raise ValueError(
                f"planner elites ({self.elites}) cannot exceed the population ({self.population})"
            )


def build_planner(cfg: PlannerConfig, spec: TaskSpec) -> Planner:
    common = dict(horizon=cfg.horizon, low=spec.act_low, high=spec.act_high,
                  violation_penalty=cfg.violation_penalty)  # fmt: skip
    if cfg.name == "cem":
        kw = dict(population=cfg.population, elites=cfg.elites, iterations=cfg.iterations,
                  momentum=cfg.momentum, execute=cfg.execute)  # fmt: skip
    elif cfg.name == "icem":
        kw = dict(population=cfg.population, elites=cfg.elites, iterations=cfg.iterations,
                  momentum=cfg.momentum, beta=cfg.beta, decay=cfg.decay,
                  keep_elites=cfg.keep_elites, execute=cfg.execute)  # fmt: skip
    elif cfg.name == "mppi":
        kw = dict(population=cfg.population, iterations=cfg.iterations,
                  temperature=cfg.temperature, noise_std=cfg.noise_std)  # fmt: skip
    else:
        kw = dict(population=cfg.population)
    return make_planner(cfg.name, **common, **kw)
