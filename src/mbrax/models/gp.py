"""Gaussian-process dynamics with exact moment matching (the PILCO model).

One independent GP per output dimension ``a = 1..E`` with the squared-exponential (SE) kernel
with automatic relevance determination,

    k_a(x, x') = sf_a^2 exp(-1/2 (x - x')^T L_a^-1 (x - x')),   L_a = diag(ell_a^2),

a constant mean (the mean of the targets, or zero) and Gaussian observation noise sn_a^2. The
targets are meant to be state differences ``x_{t+1} - x_t`` as in PILCO, the inputs the
concatenated state and action.

* :func:`make_gp`: the posterior (Cholesky factor, ``alpha``) for given hyperparameters.
* :func:`fit_gp`: type-II maximum likelihood of the hyperparameters per output dimension
  (L-BFGS or Adam, with PILCO-style soft penalties on lengthscales and signal-to-noise ratio).
* :func:`gp_predict`: predictive mean and variance at a deterministic input.
* :func:`mbrax.models.moment_matching.moment_match`: the exact moments of the prediction at a
  Gaussian input (its own module).

Precision: the Cholesky factorisation and the moment-matching exponentials need float64.
:func:`fit_gp` runs inside ``jax.enable_x64(True)`` itself and returns float64 parameters;
:func:`make_gp`, :func:`gp_predict` and moment matching are pure functions computed in the
dtype of their arguments (so they can be jitted and differentiated): call them, and trace any
jitted function or gradient using them, inside ``with jax.enable_x64(True):`` to get float64.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.scipy.linalg import cho_solve, solve_triangular

from mbrax import linalg
from mbrax.optim import minimise
from mbrax.types import Array

_LOG_2PI = float(np.log(2.0 * np.pi))


class GPParams(NamedTuple):
    """E independent SE-kernel GPs (one per output dimension) sharing the inputs X.

    Hyperparameters are stacked on a leading output axis E; ``L`` and ``alpha`` are cached from
    them by :func:`make_gp` (``alpha_a = (K_a + sn_a^2 I)^-1 (y_a - y_mean_a)``).
    """

    log_ell: Array  # [E, D] log lengthscales (ARD)
    log_sf: Array  # [E] log signal std
    log_sn: Array  # [E] log noise std
    X: Array  # [N, D] training inputs
    Y: Array  # [N, E] training targets (uncentred)
    y_mean: Array  # [E] constant prior mean (zero when fit without centring)
    L: Array  # [E, N, N] lower Cholesky factor of K_a + sn_a^2 I
    alpha: Array  # [E, N]


# --------------------------------------------------------------------------------------------
# Kernel and posterior


def _se_kernel(log_ell: Array, log_sf: Array, A: Array, B: Array) -> Array:
    """k(A_i, B_j) for one GP: [n, m]."""
    a = A / jnp.exp(log_ell)
    b = B / jnp.exp(log_ell)
    d2 = (
        jnp.sum(a * a, -1)[:, None] + jnp.sum(b * b, -1)[None, :] - 2.0 * a @ b.T
    )  # squared scaled distances
    return jnp.exp(2.0 * log_sf - 0.5 * jnp.maximum(d2, 0.0))


def _gram(log_ell: Array, log_sf: Array, log_sn: Array, X: Array, jitter: float) -> Array:
    n = X.shape[0]
    K = _se_kernel(log_ell, log_sf, X, X)
    return K + (jnp.exp(2.0 * log_sn) + jitter * jnp.exp(2.0 * log_sf)) * jnp.eye(n, dtype=X.dtype)


# Padding rows (``mask`` false) are moved this far away: their kernel values with any real
# input underflow to exactly 0 in float64, so prediction and moment matching ignore them.
_FAR = 1e6


def _masked_gram(log_ell, log_sf, log_sn, X, mask, jitter):
    """K + sn^2 I on the valid rows; the identity on the padding rows (no coupling)."""
    if mask is None:
        return _gram(log_ell, log_sf, log_sn, X, jitter)
    K = _se_kernel(log_ell, log_sf, X, X) * (mask[:, None] & mask[None, :])
    diag = jnp.where(mask, jnp.exp(2.0 * log_sn) + jitter * jnp.exp(2.0 * log_sf), 1.0)
    return K + jnp.diag(diag.astype(X.dtype))


def _masked_data(X, Y, mask, center):
    """Padding rows moved far away, their targets set to the prior mean; the masked mean."""
    if mask is None:
        y_mean = jnp.mean(Y, axis=0) if center else jnp.zeros(Y.shape[1], Y.dtype)
        return X, Y, y_mean
    w = mask.astype(Y.dtype)[:, None]
    n = jnp.maximum(jnp.sum(w), 1.0)
    y_mean = jnp.sum(w * Y, axis=0) / n if center else jnp.zeros(Y.shape[1], Y.dtype)
    X = jnp.where(mask[:, None], X, jnp.asarray(_FAR, X.dtype))
    Y = jnp.where(mask[:, None], Y, y_mean)
    return X, Y, y_mean


@partial(jax.jit, static_argnames=("center", "jitter"))  # one program, not one per primitive
def make_gp(
    log_ell: Array,
    log_sf: Array,
    log_sn: Array,
    X: Array,
    Y: Array,
    *,
    center: bool = True,
    jitter: float = 1e-9,
    mask: Array | None = None,
) -> GPParams:
    """The GP posterior for given hyperparameters ([E, D], [E], [E]) and data X[N, D], Y[N, E].

    ``center``: use the target mean as the constant prior mean (else a zero-mean GP).
    ``jitter`` (relative to sf^2) is added to the diagonal for a safe Cholesky factorisation.
    ``mask`` [N] (bool): only the true rows are data; the others are padding (a fixed-capacity
    training set compiles once). Padding rows get ``alpha = 0``, no coupling in the Gram matrix
    and inputs moved far away, so every prediction equals that of the GP on the valid rows.
    """
    X, Y, y_mean = _masked_data(X, Y, mask, center)
    Yc = Y - y_mean

    def one(le, lsf, lsn, y):
        L = linalg.cholesky(_masked_gram(le, lsf, lsn, X, mask, jitter))
        return L, cho_solve((L, True), y)

    L, alpha = jax.vmap(one)(log_ell, log_sf, log_sn, Yc.T)
    return GPParams(log_ell, log_sf, log_sn, X, Y, y_mean, L, alpha)


# --------------------------------------------------------------------------------------------
# Hyperparameter fitting


def _neg_log_marginal_likelihood(
    theta: dict, X: Array, y: Array, jitter: float, mask: Array | None = None
) -> Array:
    """-log p(y | X, theta) for one zero-mean GP (y already centred, zero on padding rows)."""
    n = X.shape[0] if mask is None else jnp.sum(mask)
    L = linalg.cholesky(
        _masked_gram(theta["log_ell"], theta["log_sf"], theta["log_sn"], X, mask, jitter)
    )
    a = solve_triangular(L, y, lower=True)
    return 0.5 * a @ a + jnp.sum(jnp.log(jnp.diag(L))) + 0.5 * n * _LOG_2PI


def _penalty(
    theta: dict,
    log_std_x: Array,
    log_std_y: Array,
    max_ls_ratio: float,
    max_snr: float,
    min_noise_ratio: float,
    power: int,
) -> Array:
    """Soft barriers (PILCO's ``hypCurb`` idea): ~0 inside the box, steep outside.

    * lengthscales within ``[std_x / max_ls_ratio, std_x * max_ls_ratio]`` per input dim;
    * signal-to-noise ratio ``sf / sn`` below ``max_snr``;
    * noise std above ``std_y * min_noise_ratio`` (keeps the Gram matrix well conditioned).
    """
    ls = jnp.sum(((theta["log_ell"] - log_std_x) / np.log(max_ls_ratio)) ** power)
    snr = ((theta["log_sf"] - theta["log_sn"]) / np.log(max_snr)) ** power
    floor = np.log(min_noise_ratio)
    noise = jax.nn.relu(floor - (theta["log_sn"] - log_std_y)) ** 2 * 1e3
    return ls + snr + noise


def fit_gp(
    X: Array,
    Y: Array,
    *,
    iterations: int = 100,
    method: str = "lbfgs",
    lr: float = 0.05,
    center: bool = True,
    max_ls_ratio: float = 100.0,
    max_snr: float = 1e4,
    min_noise_ratio: float = 1e-6,
    penalty_power: int = 30,
    jitter: float = 1e-9,
    init: tuple[Array, Array, Array] | None = None,
    mask: Array | None = None,
) -> GPParams:
    """Maximise the (penalised) log marginal likelihood of one GP per column of Y.

    Runs in float64 (inside ``jax.enable_x64(True)``) and returns float64 :class:`GPParams`.

    Args:
      X: [N, D] inputs (e.g. state-action pairs); Y: [N, E] targets (e.g. state differences).
      iterations: optimiser steps (each L-BFGS step includes a line search).
      method: ``"lbfgs"`` (``optax.lbfgs`` with a backtracking line search; ``lr`` unused) or
        ``"adam"`` (``optax.adam(lr)``).
      center: subtract the target mean (a constant-mean GP); else a zero-mean GP.
      max_ls_ratio, max_snr, min_noise_ratio, penalty_power: the soft bounds of
        :func:`_penalty` (PILCO uses a lengthscale ratio of 100, an SNR bound of 500-1000 and
        power 30; 1e4 is a looser SNR bound for nearly noise-free simulated data).
      init: optional initial ``(log_ell [E, D], log_sf [E], log_sn [E])``; by default
        lengthscales = input stds, sf = target std, sn = target std / 10.
      mask: optional [N] bool: rows that are data (the rest is padding, see :func:`make_gp`);
        the likelihood, the statistics and the posterior use the valid rows only, so a padded
        training set of fixed size fits in one compiled function.
    """
    if method not in ("lbfgs", "adam"):
        raise ValueError(f"unknown method {method!r}")
    with jax.enable_x64(True):
        X = jnp.asarray(X, jnp.float64)
        Y = jnp.asarray(Y, jnp.float64)
        if Y.ndim == 1:
            Y = Y[:, None]
        E, D = Y.shape[1], X.shape[1]
        # no mask is an all-true one: one compiled fit serves the padded and unpadded calls
        mask = jnp.ones(X.shape[0], bool) if mask is None else jnp.asarray(mask, bool)
        Xm, Ym, y_mean = _masked_data(X, Y, mask, center)
        Yc = Ym - y_mean
        w = mask.astype(jnp.float64)
        n = jnp.sum(w)

        def std(A):
            mu = jnp.sum(w[:, None] * A, 0) / n
            return jnp.sqrt(jnp.sum(w[:, None] * (A - mu) ** 2, 0) / n)

        log_std_x = jnp.log(jnp.maximum(std(X), 1e-6))
        log_std_y = jnp.log(jnp.maximum(std(Y), 1e-9))
        if init is None:
            theta0 = {
                "log_ell": jnp.broadcast_to(log_std_x, (E, D)),
                "log_sf": log_std_y,
                "log_sn": log_std_y - np.log(10.0),
            }
        else:
            theta0 = {k: jnp.asarray(v, jnp.float64) for k, v in zip(
                ("log_ell", "log_sf", "log_sn"), init, strict=True)}  # fmt: skip
        log_ell, log_sf, log_sn = _fit(
            theta0, Xm, Yc.T, log_std_x, log_std_y, mask,
            iterations=iterations, method=method, lr=lr, max_ls_ratio=max_ls_ratio,
            max_snr=max_snr, min_noise_ratio=min_noise_ratio, power=penalty_power,
            jitter=jitter,
        )  # fmt: skip
        return make_gp(log_ell, log_sf, log_sn, X, Y, center=center, jitter=jitter, mask=mask)


_PATIENCE, _TOL = 5, 1e-7  # early stop of the hyperparameter fit


@partial(
    jax.jit,
    static_argnames=(
        "iterations", "method", "lr", "max_ls_ratio", "max_snr", "min_noise_ratio", "power",
        "jitter",
    ),
)  # fmt: skip
def _fit(theta0, X, Yc_T, log_std_x, log_std_y, mask, *, iterations, method, lr, max_ls_ratio,
         max_snr, min_noise_ratio, power, jitter):  # fmt: skip
    def fit_one(theta, y, lsy):
        def loss(th):
            nlml = _neg_log_marginal_likelihood(th, X, y, jitter, mask)
            pen = _penalty(th, log_std_x, lsy, max_ls_ratio, max_snr, min_noise_ratio, power)
            return nlml + pen

        # A backtracking (Armijo) line search: compiles much faster than the default zoom. The
        # best finite iterate is kept (a step into a region where the Cholesky factorisation
        # fails gives NaN, and the optimiser state does not recover from it); the fit stops once
        # _PATIENCE steps in a row gained less than _TOL (a converged L-BFGS keeps running full
        # line searches that fail on rounding noise) or the iterate is no longer finite.
        ls = optax.scale_by_backtracking_linesearch(max_backtracking_steps=20, store_grad=True)
        theta, _ = minimise(loss, theta, iterations=iterations, method=method, lr=lr,
                            linesearch=ls, patience=_PATIENCE, tol=_TOL, relative=True,
                            on_nonfinite="stop")  # fmt: skip
        return theta["log_ell"], theta["log_sf"], theta["log_sn"]

    return jax.vmap(fit_one)(theta0, Yc_T, log_std_y)


# --------------------------------------------------------------------------------------------
# Prediction


def gp_predict(params: GPParams, x: Array, *, include_noise: bool = False) -> tuple[Array, Array]:
    """Predictive mean [E] and variance [E] at a deterministic input x [D].

    The variance is that of the latent function f(x); with ``include_noise`` the observation
    noise sn^2 is added (the variance of a new noisy target).
    """

    def one(le, lsf, lsn, L, alpha, mu):
        k = _se_kernel(le, lsf, x[None, :], params.X)[0]  # [N]
        v = solve_triangular(L, k, lower=True)
        var = jnp.exp(2.0 * lsf) - v @ v
        var = var + jnp.exp(2.0 * lsn) if include_noise else var
        return mu + k @ alpha, jnp.maximum(var, 0.0)

    p = params
    return jax.vmap(one)(p.log_ell, p.log_sf, p.log_sn, p.L, p.alpha, p.y_mean)
