"""Exact moment matching through a GP (the PILCO prediction at a Gaussian input).

:func:`moment_match` gives the exact mean, covariance and input-output covariance of the GP
prediction at a Gaussian input ``x ~ N(m, S)`` (Deisenroth & Rasmussen 2011; Deisenroth, Fox &
Rasmussen 2015, appendix), including the cross-output covariances and the expected predictive
variance ``E_x[var_f(x)]``; :func:`pair_weights` caches what depends on the GP alone, for a
rollout that moment-matches many inputs through one GP. Computed in the dtype of the arguments:
call under ``with jax.enable_x64(True):`` for float64 (see :mod:`mbrax.models.gp`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mbrax import linalg
from mbrax.models.gp import GPParams
from mbrax.types import Array


def inverse_gram(params: GPParams) -> Array:
    """(K_a + sn_a^2 I)^-1 for every output [E, N, N] (from the factors, by products)."""
    return linalg.cho_inverse(params.L)


def _pairs(E: int) -> tuple[np.ndarray, np.ndarray]:
    """The output pairs (a <= b) of the second moments, in a fixed order."""
    return np.triu_indices(E)


def pair_weights(params: GPParams, *, deterministic: bool = False) -> Array:
    """The weights [P, N, N] of the second moments for the output pairs a <= b:
    ``alpha_a alpha_b^T``, minus ``(K_a + sn_a^2 I)^-1`` on the diagonal pairs (unless
    ``deterministic``). They depend on the GP only: pass them to :func:`moment_match` as
    ``weights`` when moment matching many inputs through one GP (a rollout), so that each call
    is one fused pass over the N x N kernel products and no triangular solve."""
    ia, ib = _pairs(params.alpha.shape[0])
    W = params.alpha[ia][:, :, None] * params.alpha[ib][:, None, :]
    if deterministic:
        return W
    diag = jnp.asarray(ia == ib, W.dtype)[:, None, None]
    return W - diag * inverse_gram(params)[ia]


def moment_match(
    params: GPParams,
    m: Array,
    S: Array,
    *,
    include_noise: bool = False,
    deterministic: bool = False,
    weights: Array | None = None,
) -> tuple[Array, Array, Array]:
    """Exact moments of the GP prediction f(x) for a Gaussian input x ~ N(m, S) (SE kernel).

    Returns ``(M [E], Sigma [E, E], C [D, E])``:

    * ``M = E_x[E_f[f(x)]]``;
    * ``Sigma = cov_x(E_f[f(x)]) + diag(E_x[var_f(x)])`` (+ ``diag(sn^2)`` with
      ``include_noise``): the full output covariance including the off-diagonal terms from
      the shared input uncertainty; the GPs are independent given x, so the expected
      predictive variances only enter the diagonal;
    * ``C = S^-1 cov(x, f(x))`` -- PILCO's convention (so ``cov(x, f(x)) = S @ C``; it stays
      finite as S -> 0, where it tends to the Jacobian of the predictive mean, transposed).

    Equations (nu_i = x_i - m, L_a = diag(ell_a^2), beta_a = alpha_a):

      q_ai = sf_a^2 |S L_a^-1 + I|^-1/2 exp(-1/2 nu_i^T (S + L_a)^-1 nu_i),  M_a = beta_a^T q_a
      C_a = sum_i beta_ai q_ai (S + L_a)^-1 nu_i
      R = S (L_a^-1 + L_b^-1) + I,  z_ij = L_a^-1 nu_i + L_b^-1 nu_j
      Q_ij = k_a(x_i, m) k_b(x_j, m) |R|^-1/2 exp(1/2 z_ij^T R^-1 S z_ij)
      E[f_a f_b] = beta_a^T Q beta_b;  E_x[var_f_a] = sf_a^2 - tr((K_a + sn_a^2 I)^-1 Q_aa)

    ``deterministic``: moments of the posterior *mean* function only (no ``E_x[var_f]`` term):
    PILCO's RBF-network controller is such a deterministic GP mean. ``weights``: the cached
    :func:`pair_weights` (computed here otherwise).

    Computation: the diagonal entries only need ``beta_a^T Q beta_a - tr(iK_a Q)``, so every
    pair is one weighted sum ``sum_ij W_ij Q_ij`` with ``W`` from :func:`pair_weights`, and the
    exponent of ``Q`` splits into a row term, a column term and the rank-D product
    ``(L_a^-1 nu_i)^T R^-1 S (L_b^-1 nu_j)``: one small matrix product and one fused
    exponential-and-sum over N x N per pair.

    All of it in the dtype of the arguments: call under ``jax.enable_x64(True)``.
    """
    p = params
    nu = p.X - m  # [N, D]
    D = m.shape[0]
    eye = jnp.eye(D, dtype=m.dtype)
    iell2 = jnp.exp(-2.0 * p.log_ell)  # [E, D] diagonal of L_a^-1
    sf2 = jnp.exp(2.0 * p.log_sf)

    # Mean and input-output covariance.
    def first(ell_inv2, s2, beta):
        ell2 = 1.0 / ell_inv2
        # (S + L_a)^-1 from its D x D Cholesky factor, then a product with the N inputs (not a
        # LAPACK solve with N right-hand sides, slow on a busy CPU: mbrax.linalg)
        LB = linalg.cholesky(S + jnp.diag(ell2))  # S + L_a
        iBnu = nu @ linalg.cho_inverse(LB)  # [N, D]: (S + L_a)^-1 nu_i
        # |S L^-1 + I| = |S + L| / |L|
        logdet = 2.0 * jnp.sum(jnp.log(jnp.diagonal(LB))) - jnp.sum(jnp.log(ell2))
        q = s2 * jnp.exp(-0.5 * logdet - 0.5 * jnp.sum(nu * iBnu, -1))  # [N]
        bq = beta * q
        return jnp.sum(bq), iBnu.T @ bq  # scalar, [D]

    M0, C = jax.vmap(first)(iell2, sf2, p.alpha)  # [E], [E, D]

    # E_x[m_a(x) m_b(x)] - [a == b] tr(iK_a Q_aa) for the pairs a <= b, all at once.
    E = p.alpha.shape[0]
    ia, ib = _pairs(E)
    if weights is None:
        weights = pair_weights(p, deterministic=deterministic)
    log_k = jnp.log(sf2)[:, None] - 0.5 * jnp.sum(nu[None] ** 2 * iell2[:, None, :], -1)  # [E, N]
    zeta = nu[None] * iell2[:, None, :]  # [E, N, D]: L_a^-1 nu_i
    R = S[None] * (iell2[ia] + iell2[ib])[:, None, :] + eye  # [P, D, D]: S (L_a^-1 + L_b^-1) + I
    T = jnp.linalg.solve(R, jnp.broadcast_to(S, R.shape))  # R^-1 S (symmetric)
    logdet = jnp.linalg.slogdet(R)[1]  # [P]
    za, zb = zeta[ia], zeta[ib]  # [P, N, D]
    zaT = jnp.einsum("pnd,pde->pne", za, T)
    row = log_k[ia] - 0.5 * logdet[:, None] + 0.5 * jnp.sum(zaT * za, -1)  # [P, N]
    col = log_k[ib] + 0.5 * jnp.sum(jnp.einsum("pnd,pde->pne", zb, T) * zb, -1)  # [P, N]
    cross = jnp.einsum("pnd,pmd->pnm", zaT, zb)  # the 2 z_a^T T z_b / 2 of the exponent
    s = jnp.sum(weights * jnp.exp(row[:, :, None] + col[:, None, :] + cross), axis=(1, 2))
    second = jnp.zeros((E, E), m.dtype).at[ia, ib].set(s).at[ib, ia].set(s)
    Sigma = second - jnp.outer(M0, M0)
    if not deterministic:
        Sigma = Sigma + jnp.diag(sf2)  # E_x[var_f_a] = sf_a^2 - tr(iK_a Q_aa)
    if include_noise:
        Sigma = Sigma + jnp.diag(jnp.exp(2.0 * p.log_sn))
    Sigma = 0.5 * (Sigma + Sigma.T)
    return M0 + p.y_mean, Sigma, C.T
