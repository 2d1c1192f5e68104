"""mbrax.linalg against LAPACK's forms and jax's own derivatives.

Tolerances come from the conditioning of each test matrix: a triangular inverse or solve is
accurate to about n eps cond(L) relative to its size, an SPD inverse and two Cholesky
algorithms agree to about n eps cond(K), and the derivative of a Cholesky factor (two
applications of L^-1) to about n eps cond(K) as well; the factors 10-100 are slack for the
constants of those bounds, so they hold for any x86-64 code generation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.scipy.linalg import solve_triangular

from mbrax import linalg


def spd(n: int, seed: int = 0, noise: float = 1e-2) -> np.ndarray:
    """An SE-kernel Gram matrix of random points plus noise, as a GP's."""
    x = np.random.default_rng(seed).normal(size=(n, 3))
    d2 = ((x[:, None] - x[None]) ** 2).sum(-1)
    return np.exp(-0.5 * d2) + noise * np.eye(n)


def rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


EPS64 = float(np.finfo(np.float64).eps)

# The functions under test and the references, jitted: one compilation per function and shape
# instead of one per primitive of an eager call (the functions run inside jitted code in mbrax)
tril_inverse = jax.jit(linalg.tril_inverse)
tril_solve = jax.jit(linalg.tril_solve, static_argnames="trans")
cho_inverse = jax.jit(linalg.cho_inverse)
cholesky = jax.jit(linalg.cholesky)
ref_solve = jax.jit(solve_triangular, static_argnames=("lower", "trans"))


@pytest.mark.parametrize("n", [1, 5, 17, 100])
def test_tril_inverse_and_solves_match_lapack(n):
    with jax.enable_x64(True):
        K = spd(n, seed=n)
        L = np.linalg.cholesky(K)
        cond_l = np.linalg.cond(L)
        tol = 10 * n * EPS64 * cond_l
        Lj = jnp.asarray(L)
        eye = jnp.eye(n)
        assert rel(tril_inverse(Lj), ref_solve(Lj, eye, lower=True)) < tol
        B = jnp.asarray(np.random.default_rng(1).normal(size=(n, 3)))
        for trans in (False, True):
            ref = ref_solve(Lj, B, lower=True, trans=int(trans))
            assert rel(tril_solve(Lj, B, trans=trans), ref) < tol
            ref_v = ref_solve(Lj, B[:, 0], lower=True, trans=int(trans))
            assert rel(tril_solve(Lj, B[:, 0], trans=trans), ref_v) < tol
        # only the lower triangle is read
        junk = Lj + jnp.triu(jnp.ones((n, n)), 1)
        assert rel(tril_inverse(junk), tril_inverse(Lj)) == 0.0
        # the SPD inverse
        assert rel(cho_inverse(Lj), np.linalg.inv(K)) < 10 * n * EPS64 * np.linalg.cond(K)


def test_batched_forms_equal_the_unbatched_ones():
    with jax.enable_x64(True):
        Ls = jnp.stack([jnp.linalg.cholesky(jnp.asarray(spd(20, seed=s))) for s in range(3)])
        # batched and unbatched products may round differently (another vectorisation): equal
        # within the forward error of the inverse, 10 n eps cond(L)
        tol = max(10 * 20 * EPS64 * np.linalg.cond(np.asarray(L)) for L in Ls)
        batched = tril_inverse(Ls.reshape(3, 1, 20, 20)).reshape(3, 20, 20)
        for i in range(3):
            assert rel(batched[i], tril_inverse(Ls[i])) < tol
        vm = jax.jit(jax.vmap(linalg.cho_inverse))(Ls)
        tol_k = max(10 * 20 * EPS64 * np.linalg.cond(np.asarray(L) @ np.asarray(L).T) for L in Ls)
        for i in range(3):
            assert rel(vm[i], cho_inverse(Ls)[i]) < tol_k


@pytest.mark.parametrize("n", [10, 65])
def test_cholesky_and_its_derivatives_match_jax(n):
    with jax.enable_x64(True):
        K = spd(n, seed=n)
        cond_k = np.linalg.cond(K)
        Kj = jnp.asarray(K)
        L_ref = jnp.linalg.cholesky(Kj)
        assert rel(cholesky(Kj), L_ref) < 10 * n * EPS64 * cond_k
        # the symmetric part is factored, as jnp.linalg.cholesky does
        skew = jnp.asarray(np.triu(np.ones((n, n)), 1) * 1e-3)
        assert rel(cholesky(Kj + skew - skew.T), L_ref) < 10 * n * EPS64 * cond_k

        W = jnp.asarray(np.random.default_rng(2).normal(size=(n, n)))

        def f(chol):
            return lambda A: jnp.sum(W * jnp.tanh(chol(A)))

        tol = 100 * n * EPS64 * cond_k
        # jitted: one compilation per derivative, not one per primitive of an eager trace
        grad_ref = jax.jit(jax.grad(f(jnp.linalg.cholesky)))
        g_ref = grad_ref(Kj)
        assert rel(jax.jit(jax.grad(f(linalg.cholesky)))(Kj), g_ref) < tol
        dA = jnp.asarray(spd(n, seed=99))
        t_ref = jax.jit(lambda a, da: jax.jvp(jnp.linalg.cholesky, (a,), (da,))[1])(Kj, dA)
        t = jax.jit(lambda a, da: jax.jvp(linalg.cholesky, (a,), (da,))[1])(Kj, dA)
        assert rel(t, t_ref) < tol
        # under vmap too
        Ks = jnp.stack([Kj, 2.0 * Kj])
        gs = jax.jit(jax.vmap(jax.grad(f(linalg.cholesky))))(Ks)
        assert rel(gs[1], grad_ref(2.0 * Kj)) < tol


@pytest.mark.parametrize("n", [10, 130])
def test_cholesky_of_an_indefinite_matrix_is_nan(n):
    with jax.enable_x64(True):
        A = jnp.eye(n).at[n - 1, n - 1].set(-1.0)
        L = cholesky(A)  # as LAPACK's: NaN in the lower triangle, zero above it
        assert bool(jnp.all(jnp.isnan(L[np.tril_indices(n)])))
        assert bool(jnp.all(L[np.triu_indices(n, 1)] == 0.0))
        np.testing.assert_array_equal(jnp.isnan(L), jnp.isnan(jnp.linalg.cholesky(A)))
        assert bool(jnp.all(jnp.isfinite(cholesky(jnp.eye(n)))))


def test_float32():
    n = 100
    K = spd(n, seed=3, noise=0.1)
    eps = float(np.finfo(np.float32).eps)
    L = np.linalg.cholesky(K)
    Kj, Lj = jnp.asarray(K, jnp.float32), jnp.asarray(L, jnp.float32)
    Li = tril_inverse(Lj)
    assert Li.dtype == jnp.float32
    assert rel(Li, np.linalg.inv(L)) < 10 * n * eps * np.linalg.cond(L)
    assert rel(cholesky(Kj), L) < 10 * n * eps * np.linalg.cond(K)
