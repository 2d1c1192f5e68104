"""One interface over the filters, so a caller (the acting loop, a benchmark) picks one by name.

``make_estimator(kind, system)`` returns an :class:`Estimator` of pure functions:
``init(key, mean, cov) -> belief`` (the prior), ``predict(belief, u, params)``,
``correct(belief, y, params)``, ``update(belief, y_t, u_prev, params) -> belief`` (one step:
predict, then correct), and ``moments(belief) -> (mean[S], cov[S, S])``; ``belief.ok`` says
whether it is still finite. The Kalman filter proper (a linear model with its matrices) is
:func:`mbrax.estimation.gaussian.kf_update`; the EKF is exact on a linear system.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import NamedTuple

from mbrax.estimation import gaussian as g
from mbrax.estimation import particle as pf
from mbrax.estimation import unscented as ut
from mbrax.estimation.system import System

ESTIMATORS = ("ekf", "ukf", "pf")


class Estimator(NamedTuple):
    init: Callable
    predict: Callable
    correct: Callable
    update: Callable
    moments: Callable


def make_estimator(kind: str, system: System, *, state_dim: int, particles: int = 1000,
                   resample_below: float = 0.5, alpha: float = 1.0, beta: float = 2.0,
                   kappa: float = 0.0, roughening: float = 0.0) -> Estimator:  # fmt: skip
    """The estimator ``kind`` (see :data:`ESTIMATORS`) of ``system``; ``roughening`` the
    particle filter's jitter of resampled copies (:func:`mbrax.estimation.particle.roughen`;
    0 for none)."""
    if kind == "ekf":
        return Estimator(
            init=lambda key, mean, cov: g.gaussian(mean, cov),
            predict=partial(g.ekf_predict, system),
            correct=lambda b, y, params=None: g.ekf_correct(system, b, y),
            update=partial(g.ekf_update, system),
            moments=lambda b: (b.mean, b.cov),
        )
    if kind == "ukf":
        w = ut.sigma_weights(state_dim, alpha, beta, kappa)
        return Estimator(
            init=lambda key, mean, cov: g.gaussian(mean, cov),
            predict=lambda b, u, params: ut.ukf_predict(system, b, u, params, w),
            correct=lambda b, y, params=None: ut.ukf_correct(system, b, y, w),
            update=lambda b, y, u, params: ut.ukf_update(system, b, y, u, params, w),
            moments=lambda b: (b.mean, b.cov),
        )
    if kind == "pf":
        if particles < 1:
            raise ValueError(f"the particle filter needs at least 1 particle; got {particles}")
        return Estimator(
            init=lambda key, mean, cov: pf.particles(key, mean, cov, particles),
            predict=lambda b, u, params: pf.pf_predict(
                system, b, u, params, resample_below, roughening
            ),  # fmt: skip
            correct=lambda b, y, params=None: pf.pf_correct(system, b, y),
            update=lambda b, y, u, params: pf.pf_update(
                system, b, y, u, params, resample_below, roughening
            ),  # fmt: skip
            moments=lambda b: pf.moments(b, system.angles),
        )
    raise ValueError(f"unknown estimator '{kind}'; choose one of: {', '.join(ESTIMATORS)}")
