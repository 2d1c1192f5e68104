"""A sparse GP for when the data outgrow exact inference: a subset of the data chosen greedily.

The subset of data (SoD) approximation keeps ``m`` of the ``N`` training points and does exact
inference on them, so everything built on :class:`mbrax.models.gp.GPParams` (prediction,
exact moment matching, the PILCO rollout) works unchanged at cost O(m^2) per prediction
instead of O(N^2). The points are chosen by a pivoted Cholesky factorisation of the kernel
matrix: each step takes the point whose prior variance is least explained by the points taken
so far (the largest posterior variance of a noise-free GP conditioned on them), which spreads
the subset over the input space and skips near-duplicates (Rasmussen & Williams 2006, sec.
8.3; greedy selection as in the informative vector machine of Lawrence et al. 2003).

:func:`fit_sparse_gp` selects with the kernel of a first fit on a random subset, refits the
hyperparameters on the chosen points and returns the exact GP on them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mbrax.models.gp import GPParams, _se_kernel, fit_gp
from mbrax.types import Array


def greedy_subset(X: np.ndarray, log_ell: np.ndarray, log_sf: np.ndarray, m: int) -> np.ndarray:
    """Indices of ``m`` rows of ``X`` [N, D] chosen by pivoted Cholesky of the summed kernel
    ``sum_a k_a`` (``log_ell`` [E, D], ``log_sf`` [E]); in the order they were chosen."""
    X = np.asarray(X, np.float64)
    N = X.shape[0]
    if m >= N:
        return np.arange(N)
    with jax.enable_x64(True):
        kern = jax.vmap(_se_kernel, in_axes=(0, 0, None, None))
        Xj = jnp.asarray(X)
        K = np.asarray(jax.jit(kern)(jnp.asarray(log_ell), jnp.asarray(log_sf), Xj, Xj)).sum(0)
    resid = np.diag(K).copy()
    tiny = 1e-12 * float(resid.max())
    Lrows = np.zeros((m, N))
    chosen = []
    for j in range(m):
        i = int(np.argmax(resid))
        chosen.append(i)
        # once the rest is explained to rounding error (near-duplicates), the pivot is noise:
        # take the remaining points by residual without dividing by it
        if resid[i] > tiny:
            Lrows[j] = (K[:, i] - Lrows[:j].T @ Lrows[:j, i]) / np.sqrt(resid[i])
            resid = resid - Lrows[j] ** 2
        resid[chosen] = -np.inf
    return np.asarray(chosen)


def fit_sparse_gp(
    X: Array, Y: Array, m: int, *, iterations: int = 100, seed: int = 0, **fit_kw
) -> tuple[GPParams, np.ndarray]:
    """The exact GP on ``m`` greedily chosen points of X [N, D], Y [N, E] (float64).

    Returns ``(params, indices)``. With ``N <= m`` it is the exact GP on all the data.
    """
    X, Y = np.asarray(X, np.float64), np.asarray(Y, np.float64)
    if Y.ndim == 1:
        Y = Y[:, None]
    N = X.shape[0]
    if N <= m:
        return fit_gp(X, Y, iterations=iterations, **fit_kw), np.arange(N)
    first = np.random.default_rng(seed).choice(N, m, replace=False)
    hyp = fit_gp(X[first], Y[first], iterations=iterations, **fit_kw)
    idx = greedy_subset(X, np.asarray(hyp.log_ell), np.asarray(hyp.log_sf), m)
    init = (hyp.log_ell, hyp.log_sf, hyp.log_sn)
    return fit_gp(X[idx], Y[idx], iterations=iterations, init=init, **fit_kw), idx
