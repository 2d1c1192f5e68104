"""GP dynamics model: hyperparameter fitting, prediction and exact moment matching."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbrax.models.gp import fit_gp, gp_predict, make_gp
from mbrax.models.moment_matching import moment_match, pair_weights

# Module-level jitted functions so that compilations are shared between tests.
_predict_batch = jax.jit(jax.vmap(gp_predict, in_axes=(None, 0)))
_moment_match = jax.jit(moment_match, static_argnames="include_noise")


@pytest.fixture(autouse=True)
def x64():
    with jax.enable_x64(True):
        yield


def _random_gp(seed, D=3, E=2, N=30):
    rng = np.random.default_rng(seed)
    X = jnp.asarray(rng.standard_normal((N, D)))
    Y = jnp.asarray(rng.standard_normal((N, E)))
    log_ell = jnp.asarray(rng.uniform(np.log(0.5), np.log(2.0), (E, D)))
    log_sf = jnp.asarray(rng.uniform(-0.5, 0.5, E))
    log_sn = jnp.asarray(rng.uniform(np.log(0.05), np.log(0.3), E))
    params = make_gp(log_ell, log_sf, log_sn, X, Y)
    m = jnp.asarray(0.5 * rng.standard_normal(D))
    A = 0.5 * rng.standard_normal((D, D))
    S = jnp.asarray(A @ A.T + 0.05 * np.eye(D))
    return params, m, S


def test_fit_gp_recovers_sin_and_noise():
    rng = np.random.default_rng(0)
    noise = 0.1
    X = rng.uniform(-3.0, 3.0, (80, 1))
    Y = np.sin(X) + noise * rng.standard_normal((80, 1))
    params = fit_gp(X, Y, iterations=30)  # L-BFGS converges in far fewer steps
    assert params.L.dtype == jnp.float64
    xs = jnp.linspace(-2.5, 2.5, 101)[:, None]
    mean, var = _predict_batch(params, xs)
    rmse = float(jnp.sqrt(jnp.mean((mean[:, 0] - jnp.sin(xs[:, 0])) ** 2)))
    assert rmse < 0.08, rmse
    sn = float(jnp.exp(params.log_sn[0]))
    assert 0.7 * noise < sn < 1.3 * noise, sn
    assert bool(jnp.all(var >= 0.0))
    # Latent variance excludes the noise; include_noise adds sn^2.
    _, var_n = gp_predict(params, xs[0], include_noise=True)
    np.testing.assert_allclose(var_n, var[0] + sn**2, rtol=1e-10)


@pytest.fixture(scope="module")
def adam_fit():
    """An Adam fit on 2-D inputs with two outputs; the padded-fit test compares against it."""
    rng = np.random.default_rng(1)
    X = rng.uniform(-3.0, 3.0, (30, 2))
    Y = np.stack([np.sin(X[:, 0]), np.cos(X[:, 1])], 1) + 0.05 * rng.standard_normal((30, 2))
    with jax.enable_x64(True):
        return X, Y, fit_gp(X, Y, method="adam", iterations=60, lr=0.1)


def test_fit_gp_adam_matches_bounds(adam_fit):
    X, Y, params = adam_fit
    assert params.log_ell.shape == (2, 2) and params.alpha.shape == (2, 30)
    snr = np.exp(params.log_sf - params.log_sn)
    assert np.all(snr < 1e4) and np.all(np.isfinite(params.L))
    # Fits the data well at the training inputs.
    mean, _ = _predict_batch(params, jnp.asarray(X))
    assert float(jnp.sqrt(jnp.mean((mean - Y) ** 2))) < 0.1


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_moment_match_agrees_with_monte_carlo(seed):
    params, m, S = _random_gp(seed)
    M, Sigma, C = _moment_match(params, m, S)
    n = 100_000
    xs = m + jax.random.normal(jax.random.key(seed), (n, 3)) @ jnp.linalg.cholesky(S).T
    mu, var = _predict_batch(params, xs)
    M_mc = mu.mean(0)
    Sigma_mc = jnp.cov(mu.T) + jnp.diag(var.mean(0))
    cov_xf_mc = (xs - xs.mean(0)).T @ (mu - M_mc) / n

    # Mean: within 5 Monte-Carlo standard errors.
    se = mu.std(0) / np.sqrt(n)
    assert np.all(np.abs(M - M_mc) < 5 * se + 1e-6), (M, M_mc, se)
    # Covariance (all entries, incl. off-diagonal): within 2% of sqrt(Sigma_aa Sigma_bb).
    scale = jnp.sqrt(jnp.outer(jnp.diag(Sigma), jnp.diag(Sigma)))
    assert float(jnp.max(jnp.abs(Sigma - Sigma_mc) / scale)) < 0.02, (Sigma, Sigma_mc)
    assert float(jnp.min(jnp.linalg.eigvalsh(Sigma))) > 0.0
    # Input-output covariance cov(x, f) = S C: within 6 standard errors.
    se_xf = jnp.sqrt(jnp.outer(jnp.diag(S), mu.var(0))) / np.sqrt(n)
    assert np.all(np.abs(S @ C - cov_xf_mc) < 6 * se_xf), (S @ C, cov_xf_mc)


def test_moment_match_zero_input_variance_reduces_to_predict():
    params, m, _ = _random_gp(3)
    M, Sigma, C = _moment_match(params, m, 1e-12 * jnp.eye(3))
    mean, var = _predict_batch(params, m[None])
    mean, var = mean[0], var[0]
    np.testing.assert_allclose(M, mean, atol=1e-9)
    np.testing.assert_allclose(Sigma, jnp.diag(var), atol=1e-9)
    # C = S^-1 cov(x, f) tends to the transposed Jacobian of the predictive mean.
    J = jax.jit(jax.jacfwd(lambda x: gp_predict(params, x)[0]))(m)
    np.testing.assert_allclose(C, J.T, atol=1e-8)
    # With noise, the diagonal gains sn^2.
    _, Sigma_n, _ = _moment_match(params, m, 1e-12 * jnp.eye(3), include_noise=True)
    np.testing.assert_allclose(jnp.diag(Sigma_n - Sigma), jnp.exp(2 * params.log_sn), rtol=1e-9)


def test_moment_match_jit_and_gradients():
    params, m, S = _random_gp(4)
    weights = jnp.arange(1.0, 5.0).reshape(2, 2)

    def loss(m, S):
        M, Sigma, C = moment_match(params, m, S)
        return jnp.sum(M**2) + jnp.sum(Sigma * weights) + jnp.sum(C)

    vg = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))  # one compilation for both
    _, (g_m, g_S) = vg(m, S)
    assert np.all(np.isfinite(g_m)) and np.all(np.isfinite(g_S))
    h = 1e-6
    e = jnp.zeros(3).at[1].set(h)
    fd_m = (vg(m + e, S)[0] - vg(m - e, S)[0]) / (2 * h)
    np.testing.assert_allclose(g_m[1], fd_m, rtol=1e-5, atol=1e-8)
    # A symmetric perturbation of S[0, 2] and S[2, 0]; the gradient pairs sum.
    dS = jnp.zeros((3, 3)).at[0, 2].set(h).at[2, 0].set(h)
    fd_S = (vg(m, S + dS)[0] - vg(m, S - dS)[0]) / (2 * h)
    np.testing.assert_allclose(g_S[0, 2] + g_S[2, 0], fd_S, rtol=1e-5, atol=1e-8)


def test_padded_training_set_with_mask_matches_the_unpadded_gp(adam_fit):
    # 18 points padded to 30: the padded GP has the shapes of the other tests' GPs (N = 30), so
    # it reuses their compiled prediction and moment matching
    params, m, S = _random_gp(5, N=18)
    X, Y = params.X, params.Y
    rng = np.random.default_rng(5)
    pad = 12
    Xp = jnp.concatenate([X, jnp.asarray(rng.standard_normal((pad, 3)))])  # garbage rows
    Yp = jnp.concatenate([Y, jnp.asarray(10.0 * rng.standard_normal((pad, 2)))])
    mask = jnp.arange(18 + pad) < 18
    hyp = (params.log_ell, params.log_sf, params.log_sn)
    padded = make_gp(*hyp, Xp, Yp, mask=mask)
    np.testing.assert_allclose(padded.y_mean, params.y_mean, rtol=1e-12)
    xs = jnp.asarray(rng.standard_normal((5, 3)))
    for a, b in zip(_predict_batch(padded, xs), _predict_batch(params, xs), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-10)
    W = jax.jit(pair_weights)(padded)
    for a, b in zip(_moment_match(padded, m, S), _moment_match(params, m, S), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-10)
    mm_w = jax.jit(lambda p, m, S, W: moment_match(p, m, S, weights=W))
    for a, b in zip(mm_w(padded, m, S, W), _moment_match(params, m, S), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-10)
    # fitting the padded set with its mask finds the hyperparameters of the unpadded fit (the
    # Adam fit above, 2-D inputs and two outputs: the masked loss and its gradient equal the
    # unpadded ones, so both runs take the same steps up to rounding)
    X, Y, f0 = adam_fit
    Xp = np.concatenate([X, rng.standard_normal((pad, 2))])
    Yp = np.concatenate([Y, 10.0 * rng.standard_normal((pad, 2))])
    mask = np.arange(len(X) + pad) < len(X)
    f1 = fit_gp(Xp, Yp, method="adam", iterations=60, lr=0.1, mask=mask)
    np.testing.assert_allclose(f1.log_ell, f0.log_ell, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(f1.log_sf, f0.log_sf, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(f1.log_sn, f0.log_sn, rtol=1e-6, atol=1e-6)


def test_unmasked_and_masked_fits_share_one_program_and_agree(adam_fit):
    from mbrax.models import gp as gp_mod

    # the data and settings of the Adam fit above (its unmasked fit compiled the program)
    X, Y, _ = adam_fit
    f0 = fit_gp(X, Y, method="adam", iterations=60, lr=0.1)
    compiled = gp_mod._fit._cache_size()
    f1 = fit_gp(X, Y, method="adam", iterations=60, lr=0.1, mask=np.ones(len(X), bool))
    assert gp_mod._fit._cache_size() == compiled  # the unmasked call compiled the masked one
    for a, b in zip(f0, f1, strict=True):
        np.testing.assert_array_equal(a, b)


def test_likelihood_gradient_matches_the_lapack_cholesky_autodiff(monkeypatch):
    # the fast Cholesky derivative (mbrax.linalg) against jax's own (triangular solves): the
    # gradient of the negative log marginal likelihood agrees to n eps cond(K) (K: the Gram
    # matrix, at most ~1e3 here), relative to its size
    from mbrax import linalg
    from mbrax.models import gp as gp_mod

    rng = np.random.default_rng(12)
    N = 80  # above the size that mbrax.linalg.cholesky factors in one LAPACK call
    X = jnp.asarray(rng.uniform(-2, 2, (N, 3)))
    y = jnp.asarray(np.sin(X[:, 0]) + 0.1 * rng.standard_normal(N))
    theta = {"log_ell": jnp.zeros(3), "log_sf": jnp.asarray(0.0), "log_sn": jnp.log(0.1)}
    mask = jnp.arange(N) < N - 5

    def grad(th):
        # jitted (one compilation, not one per primitive); traced anew on each call, so the
        # Cholesky monkeypatched in below is the one traced
        g = jax.jit(jax.grad(gp_mod._neg_log_marginal_likelihood), static_argnums=3)(
            th, X, y * mask, 1e-9, mask
        )
        return np.concatenate([np.ravel(g[k]) for k in sorted(g)])

    fast = grad(theta)
    K = gp_mod._masked_gram(theta["log_ell"], theta["log_sf"], theta["log_sn"], X, mask, 1e-9)
    monkeypatch.setattr(linalg, "cholesky", jnp.linalg.cholesky)
    ref = grad(theta)
    tol = 100 * N * np.finfo(np.float64).eps * np.linalg.cond(np.asarray(K))
    assert np.linalg.norm(fast - ref) <= tol * np.linalg.norm(ref)
