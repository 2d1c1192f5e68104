"""Post-hoc recalibration of a model's one-step predictive distribution, per state dimension.

A model whose predictive variance is fitted in-sample is rarely calibrated out of sample: on a
noise-free task an ensemble's Gaussians are far too wide (a 50% interval holds nearly every
next state). Two corrections are fitted on held-out transitions, one after the other, on the
ensemble's moment-matched predictive ``N(mu, sigma^2)`` (mean of the members' means; mean of
their variances plus the variance of their means):

1. **temperature scaling** (Guo et al. 2017, for regression a variance multiplier): ``s_d``
   maximises the held-out Gaussian likelihood, in closed form ``s_d = mean_t z_td^2`` with
   ``z = (y - mu) / sigma``;
2. **isotonic recalibration of the CDF** (Kuleshov et al. 2018): with ``p_t = Phi(z_t /
   sqrt(s))`` the probability integral transform of each held-out target, the recalibration
   map ``R_d(p)`` is the empirical frequency of ``p_t <= p`` (an isotonic regression of the
   observed on the predicted levels), stored as its values at ``KNOTS`` fixed levels and
   interpolated linearly, kept strictly increasing by a small share of the identity. The
   recalibrated CDF is ``R(Phi((y - mu) / (sqrt(s) sigma)))``.

PETS (``ModelConfig.recalibrate``) fits it after every fit, with the new model, on the last
episode; the next episode, which no model has seen, measures it. Fitting it instead with the
previous model on the episode it planned, and carrying it over, was measured worse (one-step
ECE 0.42 against 0.38 raw on the noise-free cart-pole): a model's spread and shape change from
one fit to the next more than they differ between data it was fitted on and new data.

How a model uses it (the ensemble's ``params.cal``): each member's
prediction has its variance multiplied by ``s`` and its noise drawn through ``R``'s quantile,
``mean + sqrt(s var) Phi^-1(R^-1(Phi(eps)))`` with ``eps ~ N(0, 1)`` (so trajectory sampling
propagates the recalibrated noise); without a key the member reports that distribution's mean
and variance (``shift``, ``spread``). The members' disagreement is not rescaled inside
propagation (a member sees only itself); the safety filter, which sees every member, shrinks
their deviations from the mean by ``sqrt(s)`` too (:func:`shrink_members`). The exact
recalibrated predictive, both parts on the moment-matched Gaussian, is what
:func:`recalibrated_pit` gives and ``mbrax diagnose`` measures.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.special as sps
from jax.scipy.special import ndtr, ndtri

from mbrax.models.base import Prediction
from mbrax.types import Array, PRNGKey

KNOTS = 33  # levels at which R is stored (0, 1/32, ..., 1)
_MIX = 0.01  # share of the identity in R, so that R^-1 exists everywhere
_P_EPS = 1e-6  # levels are clipped to [eps, 1 - eps] before Phi^-1
MODES = ("none", "temperature", "isotonic")


class Calibration(eqx.Module):
    """Per-dimension recalibration (leaves may carry a leading member axis [E, ...])."""

    scale: Array  # [D] variance multiplier s
    cdf: Array  # [D, KNOTS] R at the levels linspace(0, 1, KNOTS)
    shift: Array  # [D] E[g(eps)], g = Phi^-1 o R^-1 o Phi: the mean shift in units of std
    spread: Array  # [D] std[g(eps)]


def knots() -> np.ndarray:
    return np.linspace(0.0, 1.0, KNOTS)


def identity(dim: int) -> Calibration:
    """No recalibration: s = 1, R the identity."""
    return Calibration(jnp.ones((dim,), jnp.float32),
                       jnp.broadcast_to(jnp.asarray(knots(), jnp.float32), (dim, KNOTS)),
                       jnp.zeros((dim,), jnp.float32), jnp.ones((dim,), jnp.float32))  # fmt: skip


def _quantile(cdf: Array, u: Array) -> Array:
    """R^-1(u) per dimension (cdf [D, K], u [D])."""
    k = jnp.asarray(knots(), cdf.dtype)
    return jax.vmap(lambda c, x: jnp.interp(x, c, k))(cdf, u)


def _forward(cdf: Array, p: Array) -> Array:
    """R(p), p [..., D], cdf [D, K]."""
    k = jnp.asarray(knots(), cdf.dtype)
    flat = p.reshape(-1, p.shape[-1])
    out = jax.vmap(lambda c, x: jnp.interp(x, k, c), in_axes=(0, 1), out_axes=1)(cdf, flat)
    return out.reshape(p.shape)


def noise(cal: Calibration, eps: Array) -> Array:
    """``g(eps) = Phi^-1(R^-1(Phi(eps)))``: a standard normal draw made recalibrated."""
    p = _quantile(cal.cdf, ndtr(eps))
    return ndtri(jnp.clip(p, _P_EPS, 1.0 - _P_EPS))


def apply(cal: Calibration, pred: Prediction, key: PRNGKey | None) -> Prediction:
    """One member's ``pred`` recalibrated; with a key, ``mean`` is a recalibrated draw."""
    std = jnp.sqrt(cal.scale * pred.var)
    var = (std * cal.spread) ** 2
    if key is None:
        return pred._replace(mean=pred.mean + std * cal.shift, var=var)
    eps = jax.random.normal(key, pred.mean.shape, pred.mean.dtype)
    return pred._replace(mean=pred.mean + std * noise(cal, eps), var=var)


def _moments(cdf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std of g(eps) per dimension, by quadrature on a fine grid of eps."""
    eps = np.linspace(-8.0, 8.0, 4001)
    w = np.exp(-0.5 * eps**2)
    w /= w.sum()
    u = sps.ndtr(eps)
    p = np.stack([np.interp(u, c, knots()) for c in np.asarray(cdf, np.float64)])  # [D, N]
    g = sps.ndtri(np.clip(p, _P_EPS, 1.0 - _P_EPS))
    mean = g @ w
    return mean, np.sqrt(np.maximum(((g - mean[:, None]) ** 2) @ w, 1e-12))


def fit_calibration(mean, std, y, mode: str = "isotonic") -> Calibration:
    """Fit the recalibration of the predictive ``N(mean, std^2)`` ([T, D] each) on held-out
    targets ``y[T, D]``; ``mode`` is ``temperature`` or ``isotonic`` (temperature, then R)."""
    if mode not in ("temperature", "isotonic"):
        raise ValueError(f"unknown recalibration '{mode}'; choose temperature or isotonic")
    mean, std, y = (np.asarray(a, np.float64) for a in (mean, std, y))
    if y.ndim != 2 or y.shape[0] < 2:
        raise ValueError(f"recalibration needs held-out targets [T >= 2, D], got {y.shape}")
    ok = np.all(np.isfinite(mean) & np.isfinite(std) & np.isfinite(y), axis=1)
    mean, std, y = mean[ok], std[ok], y[ok]
    if mean.shape[0] < 2:
        raise ValueError("recalibration needs at least 2 finite held-out transitions")
    z = (y - mean) / np.maximum(std, 1e-12)
    scale = np.clip(np.mean(z**2, axis=0), 1e-6, 1e6)
    d = y.shape[1]
    lv = knots()
    if mode == "temperature":
        cdf = np.broadcast_to(lv, (d, KNOTS)).copy()
    else:
        p = sps.ndtr(z / np.sqrt(scale))  # [T, D]
        ecdf = (p[None, :, :] <= lv[:, None, None]).mean(1).T  # [D, K]
        ecdf[:, 0], ecdf[:, -1] = 0.0, 1.0
        cdf = (1.0 - _MIX) * ecdf + _MIX * lv
    shift, spread = _moments(cdf)
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    return Calibration(f32(scale), f32(cdf), f32(shift), f32(spread))


def recalibrated_pit(cal: Calibration | None, mean, std, y) -> np.ndarray:
    """The probability integral transform of ``y`` under the (recalibrated) predictive
    ``N(mean, std^2)`` ([T, D] each): ``Phi(z)``, or ``R(Phi(z / sqrt(s)))`` with ``cal``."""
    z = (np.asarray(y) - np.asarray(mean)) / np.maximum(np.asarray(std), 1e-12)
    if cal is None:
        return sps.ndtr(z)
    p = ndtr(jnp.asarray(z / np.sqrt(np.asarray(cal.scale)), jnp.float32))
    return np.asarray(_forward(jnp.asarray(cal.cdf), p))


def member_axis(cal: Calibration, members: int) -> Calibration:
    """``cal`` with a leading member axis, as the ensemble's params carry it."""
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (members, *x.shape)), cal)


def shrink_members(cal: Calibration | None, means: Array) -> Array:
    """The members' means ``[E, D]`` with their deviations from the average scaled by
    ``sqrt(s)``, the temperature applied to the ensemble's disagreement."""
    if cal is None:
        return means
    avg = means.mean(0, keepdims=True)
    return avg + jnp.sqrt(cal.scale) * (means - avg)
