"""The unscented Kalman filter (van der Merwe's scaled sigma points), one step a pure function.

``2 S + 1`` sigma points ``m``, ``m +- sqrt((S + lam) P)`` columns (Cholesky), with
``lam = alpha^2 (S + kappa) - S``. The defaults ``alpha = 1, kappa = 0`` give ``lam = 0``: the
centre carries no weight in the mean and every other point ``1 / (2 S)``, all positive (no
negative weight to lose positive definiteness in float32); ``beta = 2`` adds the Gaussian's
fourth-moment correction to the centre's covariance weight. Through a linear map the points
reproduce the mean and covariance exactly. Means of angle components are circular, about the
centre point, and deviations wrapped (``System.angles``, ``System.y_angles``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

from mbrax.estimation.gaussian import Gaussian, _checked
from mbrax.estimation.system import System, diff, symmetric, weighted_cov, weighted_mean
from mbrax.types import Array, PyTree


class SigmaWeights(NamedTuple):
    scale: float  # S + lam: the points are m +- sqrt(scale) L e_i
    wm: Array  # [2 S + 1] mean weights
    wc: Array  # [2 S + 1] covariance weights


def sigma_weights(n: int, alpha: float = 1.0, beta: float = 2.0, kappa: float = 0.0,
                  dtype=jnp.float32) -> SigmaWeights:  # fmt: skip
    lam = alpha**2 * (n + kappa) - n
    scale = n + lam
    if scale <= 0:
        raise ValueError(f"sigma points need S + lambda > 0; got {scale} (alpha {alpha}, "
                         f"kappa {kappa}, S {n})")  # fmt: skip
    rest = jnp.full((2 * n,), 0.5 / scale, dtype)
    wm = jnp.concatenate([jnp.array([lam / scale], dtype), rest])
    wc = jnp.concatenate([jnp.array([lam / scale + 1.0 - alpha**2 + beta], dtype), rest])
    return SigmaWeights(scale, wm, wc)


def sigma_points(mean: Array, cov: Array, w: SigmaWeights) -> Array:
    """``[2 S + 1, S]``: the centre, then ``mean + sqrt(scale) L e_i``, then the minus side."""
    L = jnp.linalg.cholesky(symmetric(cov)) * jnp.sqrt(jnp.asarray(w.scale, cov.dtype))
    return jnp.concatenate([mean[None], mean + L.T, mean - L.T])


def unscented_moments(points: Array, w: SigmaWeights, angles: tuple[int, ...] = ()):
    """The mean and covariance the weighted points stand for (circular in ``angles``)."""
    mean = weighted_mean(points, w.wm, angles, points[0])
    return mean, weighted_cov(points, mean, w.wc, angles)


def ukf_predict(system: System, b: Gaussian, u: Array, params: PyTree,
                w: SigmaWeights) -> Gaussian:  # fmt: skip
    X = sigma_points(b.mean, b.cov, w)
    Xn, Qs = jax.vmap(lambda x: system.step(params, x, u))(X)
    mean, cov = unscented_moments(Xn, w, system.angles)
    return _checked(b, mean, cov + Qs[0])  # the noise of the centre point


def ukf_correct(system: System, b: Gaussian, y: Array, w: SigmaWeights) -> Gaussian:
    X = sigma_points(b.mean, b.cov, w)
    Y = jax.vmap(system.h)(X)
    y_mean, Pyy = unscented_moments(Y, w, system.y_angles)
    Pyy = symmetric(Pyy + system.R.astype(Pyy.dtype))
    dx = diff(X, b.mean, system.angles)
    dy = diff(Y, y_mean, system.y_angles)
    Pxy = (w.wc[:, None] * dx).T @ dy
    K = jsl.solve(Pyy, Pxy.T, assume_a="pos").T
    mean = b.mean + K @ diff(y, y_mean, system.y_angles)
    return _checked(b, mean, b.cov - K @ Pyy @ K.T)


def ukf_update(system: System, b: Gaussian, y: Array, u_prev: Array, params: PyTree,
               w: SigmaWeights) -> Gaussian:  # fmt: skip
    """One UKF step: the sigma points through the step, then through the measurement."""
    return ukf_correct(system, ukf_predict(system, b, u_prev, params, w), y, w)


__all__ = ["SigmaWeights", "sigma_points", "sigma_weights", "ukf_correct", "ukf_predict",
           "ukf_update", "unscented_moments"]  # fmt: skip
