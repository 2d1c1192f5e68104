"""Dense linear algebra that stays fast on a shared CPU: triangular inverses and Cholesky
derivatives written as XLA matrix products instead of LAPACK triangular solves.

Why: on CPU, jaxlib runs ``solve_triangular`` with a matrix right-hand side (and the LU of
``jnp.linalg.solve`` / ``inv``) as a LAPACK/BLAS call into scipy's OpenBLAS, which splits
anything but a small problem over its own worker threads. When the cores are busy (other jobs,
XLA's own threads), a call waits for those workers: a 64 x 64 solve with an identity
right-hand side measured 4-16 ms instead of 0.05 ms with OpenBLAS on one thread
(``benchmarks/linalg_cpu.py``). XLA's optimisation level does not change it. A vector
right-hand side, a small matrix and the Cholesky factorisation itself stay fast. Autodiff of
``jnp.linalg.cholesky`` uses two matrix triangular solves, so every gradient through a GP's
Cholesky factor paid it.

* :func:`tril_inverse`: ``L^-1`` of lower-triangular matrices by recursive 2 x 2 blocking
  (``[[A, 0], [C, D]]^-1 = [[A^-1, 0], [-D^-1 C A^-1, D^-1]]``), all blocks of one level in one
  batched product; the size is padded with the identity to a power of two.
* :func:`cho_inverse`: ``(L L^T)^-1`` from the factor.
* :func:`cholesky`: the Cholesky factor, LAPACK's for up to 64 rows and blocked above (a
  64 x 64 factorisation stays on one OpenBLAS thread, a 128 x 128 one measured 70-200 ms on the
  busy machine instead of 0.15 ms), with a derivative (forward and reverse mode) through
  :func:`tril_inverse` instead of triangular solves.
* :func:`tril_solve`: ``L^-1 B`` or ``L^-T B``: a LAPACK solve for a vector ``b`` (fast), a
  product with :func:`tril_inverse` for a matrix ``B``.

All of them are batched over leading axes and computed in the dtype of their arguments.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax
from jax.scipy.linalg import solve_triangular

from mbrax.types import Array

_HI = lax.Precision.HIGHEST


def _mm(a: Array, b: Array) -> Array:
    return jnp.matmul(a, b, precision=_HI)


def _t(a: Array) -> Array:
    return jnp.swapaxes(a, -1, -2)


def tril_inverse(L: Array) -> Array:
    """The inverse [..., n, n] of nonsingular lower-triangular matrices L [..., n, n] (only the
    lower triangle of L is read). Matrix products only: no LAPACK triangular solve."""
    n = L.shape[-1]
    batch = L.shape[:-2]
    L = jnp.tril(L)
    p = 1 << max(n - 1, 0).bit_length()  # the next power of two
    if p != n:  # [[L, 0], [0, I]]: its inverse is [[L^-1, 0], [0, I]]
        pad = [(0, 0)] * len(batch) + [(0, p - n), (0, p - n)]
        eye = jnp.eye(p, dtype=L.dtype) * (jnp.arange(p) >= n)
        L = jnp.pad(L, pad) + eye
    diag = jnp.diagonal(L, axis1=-2, axis2=-1)  # [..., p]
    inv = (1.0 / diag)[..., None, None]  # [..., k = p, 1, 1]: the 1 x 1 blocks
    s = 1
    while s < p:
        k = p // s
        blocks = L.reshape(*batch, k, s, k, s)[..., 1::2, :, 0::2, :]
        C = jnp.moveaxis(jnp.diagonal(blocks, axis1=-4, axis2=-2), -1, -3)  # [..., k/2, s, s]
        A, D = inv[..., 0::2, :, :], inv[..., 1::2, :, :]
        X = -_mm(D, _mm(C, A))
        top = jnp.concatenate([A, jnp.zeros_like(A)], axis=-1)
        bottom = jnp.concatenate([X, D], axis=-1)
        inv = jnp.concatenate([top, bottom], axis=-2)  # [..., k/2, 2s, 2s]
        s *= 2
    return inv[..., 0, :n, :n]


def cho_inverse(L: Array) -> Array:
    """``(L L^T)^-1`` [..., n, n] from lower Cholesky factors L [..., n, n] (symmetric)."""
    Li = tril_inverse(L)
    K = _mm(_t(Li), Li)
    return 0.5 * (K + _t(K))


def tril_solve(L: Array, B: Array, *, trans: bool = False) -> Array:
    """``L^-1 B`` (``L^-T B`` with ``trans``) for lower-triangular L [..., n, n] and B [..., n]
    or [..., n, m]. A vector goes to LAPACK (fast); a matrix is multiplied by L's inverse."""
    if B.ndim == L.ndim - 1:
        return solve_triangular(L, B, lower=True, trans=1 if trans else 0)
    Li = tril_inverse(L)
    return _mm(_t(Li) if trans else Li, B)


def _phi(X: Array) -> Array:
    """The lower triangle with the diagonal halved."""
    return jnp.tril(X) - 0.5 * jnp.eye(X.shape[-1], dtype=X.dtype) * X


# Factors up to this size go to LAPACK in one piece (OpenBLAS factors them on one thread);
# larger ones are split in two recursively, the off-diagonal block and the Schur complement
# formed with tril_inverse and products.
_LEAF = 64


def _blocked_cholesky(A: Array) -> Array:
    n = A.shape[-1]
    if n <= _LEAF:
        return jnp.linalg.cholesky(A, symmetrize_input=False)
    h = (n + 1) // 2
    L11 = _blocked_cholesky(A[..., :h, :h])
    L21 = _mm(A[..., h:, :h], _t(tril_inverse(L11)))
    L22 = _blocked_cholesky(A[..., h:, h:] - _mm(L21, _t(L21)))
    top = jnp.concatenate([L11, jnp.zeros((*A.shape[:-2], h, n - h), A.dtype)], axis=-1)
    return jnp.concatenate([top, jnp.concatenate([L21, L22], axis=-1)], axis=-2)


@jax.custom_jvp
def _cholesky_sym(A: Array) -> Array:
    L = _blocked_cholesky(A)
    if A.shape[-1] <= _LEAF:
        return L
    # as LAPACK's: a lower triangle of NaN when A is not positive definite (not only the failed
    # block's rows)
    ok = jnp.all(jnp.isfinite(jnp.diagonal(L, axis1=-2, axis2=-1)), axis=-1)
    return jnp.where(ok[..., None, None], L, jnp.tril(jnp.full_like(L, jnp.nan)))


@_cholesky_sym.defjvp
def _cholesky_sym_jvp(primals, tangents):
    # dL = L phi(L^-1 dA L^-T) (Murray 2016), linear in dA through products with the primal
    # L^-1 only, so JAX transposes it for reverse mode.
    (A,), (dA,) = primals, tangents
    L = _cholesky_sym(A)
    Li = tril_inverse(L)
    return L, _mm(L, _phi(_mm(Li, _mm(dA, _t(Li)))))


def cholesky(A: Array) -> Array:
    """The lower Cholesky factor of the symmetric part of A [..., n, n] (NaN in the lower
    triangle where it is not positive definite), as ``jnp.linalg.cholesky`` to rounding, with a
    derivative through :func:`tril_inverse`, fast in both modes."""
    return _cholesky_sym(0.5 * (A + _t(A)))


__all__ = ["cho_inverse", "cholesky", "tril_inverse", "tril_solve"]
