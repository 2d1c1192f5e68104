"""The safety filter after a planner, as a configuration, and the safe-control-gym metrics of an
episode under it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np


@dataclass(frozen=True)
class SafetyConfig:
    """The safety filter after the planner: ``none`` or a discrete-time ``cbf`` filter,
    ``h(x_{t+1}) - kappa std - D |dh/dx|_1 >= (1 - gamma) h(x_t)``."""

    filter: Literal["none", "cbf"] = "none"
    """none, or cbf: filter every action through a discrete-time CBF (tasks with constraints)"""
    gamma: float = 0.3
    """the filter's decay, in (0, 1]: h(x_t+1) >= (1 - gamma) h(x_t) + margin"""
    kappa: float = 1.0
    """the margin in standard deviations of the next h over the ensemble members"""
    offset: float = 1e-3
    """back-off from the boundary, in units of h"""
    disturbance: float = 0.0
    """D, a bound on the disturbance w added to the next state at every step, |w_i| <= D on
    every dimension the filter sees (an infinity norm, in the units of the state): the
    condition is tightened by D |dh_k/dx|_1 at the predicted next state (a robust CBF)"""
    confidence: float = 0.999
    """with an estimator: the filter acts on the belief's mean with the barrier tightened by
    k sqrt(grad_h^T P grad_h), k = Phi^-1(confidence), now and at the predicted belief (the
    belief's covariance P; mbrax.safety.belief); its k replaces kappa there"""

    def __post_init__(self):
        if self.filter not in ("none", "cbf"):
            raise ValueError(f"unknown safety filter '{self.filter}'; choose none or cbf")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"safety gamma must lie in (0, 1], got {self.gamma}")
        if not self.kappa >= 0.0:
            raise ValueError(f"safety margin must be >= 0, got {self.kappa}")
        if not self.disturbance >= 0.0:
            raise ValueError(f"safety disturbance bound must be >= 0, got {self.disturbance}")
        if not 0.5 <= self.confidence < 1.0:
            raise ValueError(f"safety confidence must lie in [0.5, 1), got {self.confidence}")


def safety_metrics(h_min, active, infeasible) -> dict:
    """The safe-control-gym metrics of one episode from per-step ``min_k h_k`` of the true
    next state, whether the filter changed the action, and whether its QP was infeasible."""
    h_min = np.asarray(h_min)
    violations = int(np.sum(h_min < 0))
    return {
        "violations": violations,
        "failed": int(violations > 0),
        "min_h": float(np.min(h_min)),
        "filter_active": int(np.sum(active)),
        "infeasible": int(np.sum(infeasible)),
    }
