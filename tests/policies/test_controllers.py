"""PILCO controllers: exact moments of sin/cos augmentation, sine squashing, linear and RBF
controllers against 100k-sample Monte Carlo."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbrax.policies.controllers import (
    LinearController,
    controller_apply,
    linear_moments,
    rbf_init,
    rbf_moments,
    sin_squash_moments,
    trig_moments,
)

N_MC = 100_000
_rbf_moments = jax.jit(rbf_moments)  # one compilation for the tests below


@pytest.fixture(autouse=True)
def x64():
    with jax.enable_x64(True):
        yield


def _gaussian(seed, D, scale=0.6):
    rng = np.random.default_rng(seed)
    m = jnp.asarray(rng.standard_normal(D))
    A = scale * rng.standard_normal((D, D))
    S = jnp.asarray(A @ A.T + 0.05 * np.eye(D))
    xs = m + jax.random.normal(jax.random.key(seed), (N_MC, D)) @ jnp.linalg.cholesky(S).T
    return m, S, xs


def _check(M, V, C, S, xs, ys, cov_tol=0.02):
    """Mean within 5 standard errors; covariance within cov_tol of sqrt(V_aa V_bb);
    cov(x, y) = S C within 6 standard errors."""
    n = xs.shape[0]
    M_mc = ys.mean(0)
    se = ys.std(0) / np.sqrt(n)
    assert np.all(np.abs(M - M_mc) < 5 * se + 1e-9), (M, M_mc, se)
    V_mc = jnp.cov(ys.T).reshape(V.shape)
    scale = jnp.sqrt(jnp.outer(jnp.diag(V), jnp.diag(V)))
    assert float(jnp.max(jnp.abs(V - V_mc) / scale)) < cov_tol, (V, V_mc)
    cov_xy = (xs - xs.mean(0)).T @ (ys - M_mc) / n
    se_xy = jnp.sqrt(jnp.outer(xs.var(0), ys.var(0))) / np.sqrt(n)
    assert np.all(np.abs(S @ C - cov_xy) < 6 * se_xy + 1e-9), (S @ C, cov_xy)


@pytest.mark.parametrize("seed", [0, 1])
def test_trig_moments_two_angles_with_cross_covariances(seed):
    m, S, xs = _gaussian(seed, 4, scale=0.8)
    idx = (1, 3)
    M, V, C = jax.jit(trig_moments, static_argnums=2)(m, S, idx)
    ys = jnp.concatenate([jnp.sin(xs[:, idx]), jnp.cos(xs[:, idx])], axis=1)
    _check(M, V, C, S, xs, ys)
    # the sin-cos blocks are coupled: a test with only diagonal blocks would miss this
    assert float(jnp.max(jnp.abs(V[:2, 2:]))) > 0.01


@pytest.mark.parametrize("seed", [0, 1])
def test_sin_squash_moments(seed):
    m, S, xs = _gaussian(seed + 10, 2, scale=0.9)
    u_max = jnp.array([2.0, 0.5])
    M, V, C = jax.jit(sin_squash_moments)(m, S, u_max)
    ys = u_max * jnp.sin(xs)
    _check(M, V, C, S, xs, ys)
    assert np.all(np.abs(np.asarray(ys)) <= np.asarray(u_max) + 1e-12)


def test_linear_moments():
    m, S, xs = _gaussian(3, 3)
    rng = np.random.default_rng(3)
    ctrl = LinearController(jnp.asarray(rng.standard_normal((2, 3))), jnp.array([0.3, -1.0]))
    M, V, C = linear_moments(ctrl, m, S)
    ys = jax.vmap(lambda x: controller_apply(ctrl, x))(xs)
    _check(M, V, C, S, xs, ys)


@pytest.mark.parametrize("seed", [0, 1])
def test_rbf_moments(seed):
    m, S, xs = _gaussian(seed + 20, 3, scale=0.5)
    ctrl = rbf_init(jax.random.key(seed), m, S, 2, n=20, target_std=1.0,
                    log_ell=jnp.log(jnp.array([0.8, 1.2, 1.0])))  # fmt: skip
    M, V, C = _rbf_moments(ctrl, m, S)
    ys = jax.jit(jax.vmap(lambda x: controller_apply(ctrl, x)))(xs)
    assert float(ys.std(0).min()) > 0.05  # a non-trivial function of x
    _check(M, V, C, S, xs, ys)
    # deterministic: no predictive variance added, so a point input gives zero variance
    _, V0, _ = _rbf_moments(ctrl, m, 1e-12 * jnp.eye(3))
    assert float(jnp.max(jnp.abs(V0))) < 1e-8
