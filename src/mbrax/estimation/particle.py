"""The bootstrap particle filter with systematic resampling, one step a pure function.

A belief is :class:`Particles` ``(x[N, S], logw[N], key, ok)``: weighted particles (the estimate
is their weighted mean, before any resampling) and the key of the next step's draws. A step
resamples (systematic: one uniform draw, ``N`` evenly spaced positions in the weights' CDF) when
the effective sample size is below ``resample_below * N``, propagates every particle through the
step with its own process noise ``N(0, Q(x))``, and weights it by the Gaussian likelihood of its
(wrapped) innovation. Multi-modal beliefs stay multi-modal. ``ok`` turns false, and stays false,
when the weights or particles are not finite (every likelihood zero included).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from mbrax.estimation.system import System, diff, finite, weighted_cov, weighted_mean
from mbrax.types import Array, PRNGKey, PyTree


class Particles(NamedTuple):
    x: Array  # [N, S]
    logw: Array  # [N] normalised log weights
    key: PRNGKey
    ok: Array  # bool []


def particles(key: PRNGKey, mean, cov, n: int) -> Particles:
    """``n`` equally weighted draws of the prior ``N(mean, cov)``."""
    mean = jnp.asarray(mean, jnp.float32)
    k_draw, k_next = jax.random.split(key)
    x = jax.random.multivariate_normal(k_draw, mean, jnp.asarray(cov, mean.dtype), (n,))
    logw = jnp.full((n,), -jnp.log(n), mean.dtype)
    return Particles(x, logw, k_next, finite(x))


def systematic_resample(key: PRNGKey, logw: Array) -> Array:
    """``[N]`` indices: particle ``i`` is taken about ``N w_i`` times (never off by more than 1)."""
    n = logw.shape[0]
    cdf = jnp.cumsum(jnp.exp(logw))
    pos = (jax.random.uniform(key, (), logw.dtype) + jnp.arange(n, dtype=logw.dtype)) / n
    return jnp.clip(jnp.searchsorted(cdf / cdf[-1], pos), 0, n - 1)


def effective_size(logw: Array) -> Array:
    return 1.0 / jnp.sum(jnp.exp(2.0 * logw))


def moments(b: Particles, angles: tuple[int, ...] = ()) -> tuple[Array, Array]:
    """The weighted mean (circular in ``angles``, about the heaviest particle) and covariance."""
    w = jnp.exp(b.logw)
    mean = weighted_mean(b.x, w, angles, b.x[jnp.argmax(b.logw)])
    return mean, weighted_cov(b.x, mean, w, angles)


def roughen(key: PRNGKey, x: Array, factor: float) -> Array:
    """Resampled particles ``x[N, S]`` jittered by ``N(0, σ_j²)`` per component, ``σ_j = factor
    · E_j · N^(-1/S)`` with ``E_j`` the particles' range in component ``j`` (roughening, Gordon,
    Salmond & Smith 1993, sec. 4): copies of one particle spread again, so a filter whose
    process noise is small (a near-deterministic model) does not collapse onto a few wrong
    states. The jitter shrinks as the cloud narrows and as ``N`` grows."""
    n, s = x.shape
    sigma = factor * (jnp.max(x, axis=0) - jnp.min(x, axis=0)) * n ** (-1.0 / s)
    return x + sigma * jax.random.normal(key, x.shape, x.dtype)


def pf_predict(system: System, b: Particles, u: Array, params: PyTree,
               resample_below: float = 0.5, roughening: float = 0.0) -> Particles:  # fmt: skip
    n, s = b.x.shape
    k_res, k_noise, k_next = jax.random.split(b.key, 3)
    idx = systematic_resample(k_res, b.logw)
    again = effective_size(b.logw) < resample_below * n
    x = b.x[idx]
    if roughening > 0.0:
        x = roughen(jax.random.fold_in(k_res, 1), x, roughening)
    x = jnp.where(again, x, b.x)
    logw = jnp.where(again, jnp.full_like(b.logw, -jnp.log(n)), b.logw)
    mean, Q = jax.vmap(lambda z: system.step(params, z, u))(x)
    L = jnp.linalg.cholesky(Q + 1e-12 * jnp.eye(s, dtype=Q.dtype))
    z = jax.random.normal(k_noise, (n, s), x.dtype)
    x = mean + jnp.einsum("nij,nj->ni", L, z)
    return Particles(x, logw, k_next, b.ok & finite(x))


def pf_correct(system: System, b: Particles, y: Array) -> Particles:
    R = system.R.astype(b.x.dtype)
    v = diff(y, jax.vmap(system.h)(b.x), system.y_angles)  # [N, M]
    L = jnp.linalg.cholesky(R)
    z = jax.scipy.linalg.solve_triangular(L, v.T, lower=True)  # [M, N]
    logw = b.logw - 0.5 * jnp.sum(z**2, axis=0)
    logw = logw - jax.nn.logsumexp(logw)
    return Particles(b.x, logw, b.key, b.ok & finite(logw))


def pf_update(system: System, b: Particles, y: Array, u_prev: Array, params: PyTree,
              resample_below: float = 0.5, roughening: float = 0.0) -> Particles:  # fmt: skip
    """One particle filter step: resample if degenerate (and roughen the copies), propagate
    with noise, weight."""
    pred = pf_predict(system, b, u_prev, params, resample_below, roughening)
    return pf_correct(system, pred, y)


__all__ = ["Particles", "effective_size", "moments", "particles", "pf_correct", "pf_predict",
           "pf_update", "roughen", "systematic_resample"]  # fmt: skip
