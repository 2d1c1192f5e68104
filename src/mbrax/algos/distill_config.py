"""Distilled MPC's configuration: the teacher, the DAgger schedule and the student's fit."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from mbrax.planners.config import PlannerConfig

TEACHERS = ("oracle", "ilqr", "pets")


@dataclass(frozen=True)
class DistillConfig:
    """Everything a distillation run needs besides the task and its iteration count."""

    teacher: Literal["oracle", "ilqr", "pets"] = "oracle"
    """the planner imitated: the sampling planner of --planner.* through the task's true
    dynamics from the true state (oracle), iLQR-MPC through the true dynamics on the task's
    iLQR cost (ilqr), or the controller of a finished `mbrax train pets` run, its planner
    through its model (pets: --teacher-run DIR)"""
    teacher_run: str | None = None
    """teacher pets: the PETS run directory whose model and planner are the teacher"""
    rollouts: int = 4
    """episodes per DAgger iteration, every state of them labelled by the teacher"""
    beta: float = 1.0
    """probability, at every step of the first iteration, that the teacher's action is the
    one executed (the student's otherwise); 1: the first iteration acts with the teacher"""
    beta_decay: float = 0.5
    """the mixture of iteration i (from 0) is beta * beta_decay ** i"""
    noise: float = 0.2
    """std of Gaussian noise added to the executed action in the rollouts, in box units (the
    labels stay the teacher's): the data then covers the states a perturbed student reaches,
    as DART (Laskey et al. 2017) injects noise into the demonstrations; 0: plain DAgger"""
    hidden: tuple[int, ...] = (64, 64)
    """the student MLP's hidden layer sizes"""
    activation: Literal["tanh", "relu", "silu", "elu"] = "tanh"
    """the student's activation between hidden layers"""
    learning_rate: float = 3e-4
    """Adam learning rate of the student"""
    batch_size: int = 256
    """examples per minibatch of the student's fit"""
    fit_steps: int = 1000
    """Adam steps on the aggregated data per iteration (warm-started)"""
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    """teacher oracle: the sampling planner"""
    ilqr_horizon: int = 40
    """teacher ilqr: the planning horizon"""
    ilqr_iterations: int = 5
    """teacher ilqr: iLQR iterations per control step"""

    def __post_init__(self):
        if self.teacher not in TEACHERS:
            raise ValueError(f"unknown teacher '{self.teacher}'; choose one of: "
                             f"{', '.join(TEACHERS)}")  # fmt: skip
        if self.teacher == "pets" and not self.teacher_run:
            raise ValueError("teacher pets needs --teacher-run DIR (a finished `mbrax train "
                             "pets` run)")  # fmt: skip
        if self.teacher != "pets" and self.teacher_run:
            raise ValueError(f"--teacher-run is for teacher pets, not '{self.teacher}'")
        if not 0.0 <= self.beta <= 1.0:
            raise ValueError(f"beta must be in [0, 1], got {self.beta}")
        if not self.noise >= 0.0:
            raise ValueError(f"noise must be >= 0, got {self.noise}")
        if not 0.0 <= self.beta_decay <= 1.0:
            raise ValueError(f"beta decay must be in [0, 1], got {self.beta_decay}")
        if not self.hidden or any(h <= 0 for h in self.hidden):
            raise ValueError(f"hidden sizes must be positive and non-empty, got {self.hidden}")
        if not self.learning_rate > 0:
            raise ValueError(f"learning rate must be positive, got {self.learning_rate}")
        for name in ("rollouts", "batch_size", "fit_steps", "ilqr_horizon", "ilqr_iterations"):
            if getattr(self, name) <= 0:
                name_ = name.replace("_", " ")
                raise ValueError(f"{name_} must be positive, got {getattr(self, name)}")

    def beta_at(self, iteration: int) -> float:
        """The mixture of iteration ``iteration`` (from 0): the probability that a step executes
        the teacher's action."""
        return float(self.beta * self.beta_decay**iteration)


__all__ = ["TEACHERS", "DistillConfig"]
