"""State estimation: beliefs over a task's state from its measurements, with the models mbrax
fits (see :mod:`mbrax.estimation.system`): Kalman, extended and unscented Kalman filters, the
particle filter, the RTS smoother, and the actor that carries a belief in the acting loop."""

from __future__ import annotations

from mbrax.estimation.estimator import ESTIMATORS, Estimator, make_estimator
from mbrax.estimation.gaussian import (
    Gaussian,
    Smoothed,
    ekf_correct,
    ekf_predict,
    ekf_update,
    gaussian,
    kf_correct,
    kf_predict,
    kf_update,
    rts_smooth,
)
from mbrax.estimation.particle import Particles, particles, pf_update, systematic_resample
from mbrax.estimation.system import (
    System,
    diff,
    from_function,
    from_model,
    linear_system,
    weighted_mean,
    wrap,
)
from mbrax.estimation.unscented import sigma_points, sigma_weights, ukf_update, unscented_moments

__all__ = [
    "ESTIMATORS",
    "Estimator",
    "Gaussian",
    "Particles",
    "Smoothed",
    "System",
    "diff",
    "ekf_correct",
    "ekf_predict",
    "ekf_update",
    "from_function",
    "from_model",
    "gaussian",
    "kf_correct",
    "kf_predict",
    "kf_update",
    "linear_system",
    "make_estimator",
    "particles",
    "pf_update",
    "rts_smooth",
    "sigma_points",
    "sigma_weights",
    "systematic_resample",
    "ukf_update",
    "unscented_moments",
    "weighted_mean",
    "wrap",
]
