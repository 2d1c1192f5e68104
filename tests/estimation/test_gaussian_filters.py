"""The Kalman filter, the EKF, the UKF and the RTS smoother against the exact posterior of a
linear-Gaussian system; the non-finite flag."""

import jax
import jax.numpy as jnp
import numpy as np
from linear_gaussian import EPS32, LinearProblem

from mbrax import estimation as est
from mbrax.models.linear import LinearModel


def _f32(*xs):
    return [jnp.asarray(x, jnp.float32) for x in xs]


def _tolerance(p, cond):
    """float32 round-off through T steps of a filter: a few eps per operation, amplified by the
    condition number of the covariances it factorises, per step; in units of the posterior
    std."""
    return 20.0 * p.T * cond * EPS32


def _run(update, prior, p, params):
    first_correct, step = update
    b = first_correct(prior, jnp.asarray(p.ys[0], jnp.float32))

    def body(b, yu):
        return step(b, yu[0], yu[1], params), b.mean

    ys, us = _f32(p.ys[1:], p.us)
    b, _ = jax.lax.scan(body, b, (ys, us))
    return b


def _model(p):
    return LinearModel(*_f32(p.A, p.B, p.c))


def test_kalman_filter_is_the_exact_posterior():
    p = LinearProblem()
    mean, covs, cond = p.posterior()
    H, Q, R = _f32(p.H, p.Q, p.R)
    prior = est.gaussian(p.m0, p.P0)
    kf = (lambda b, y: est.kf_correct(b, y, H, R),
          lambda b, y, u, m: est.kf_update(b, y, u, m, H, Q, R))  # fmt: skip
    b = jax.jit(lambda m: _run(kf, prior, p, m))(_model(p))
    sd = np.sqrt(np.diag(covs[-1]))
    tol = _tolerance(p, cond)
    assert bool(b.ok)
    np.testing.assert_array_less(np.abs(np.asarray(b.mean) - mean[-1]) / sd, tol)
    np.testing.assert_array_less(np.abs(np.asarray(b.cov) - covs[-1]) / np.outer(sd, sd), tol)


def test_ekf_and_ukf_equal_the_kalman_filter_on_a_linear_model():
    p = LinearProblem()
    mean, covs, cond = p.posterior()
    H, Q, R = _f32(p.H, p.Q, p.R)
    system = est.linear_system(H, Q=Q, R=R)
    prior = est.gaussian(p.m0, p.P0)
    kf = (lambda b, y: est.kf_correct(b, y, H, R),
          lambda b, y, u, m: est.kf_update(b, y, u, m, H, Q, R))  # fmt: skip
    b_kf = _run(kf, prior, p, _model(p))
    sd = np.sqrt(np.diag(covs[-1]))
    tol = _tolerance(p, cond)
    for kind in ("ekf", "ukf"):
        e = est.make_estimator(kind, system, state_dim=2)
        b = jax.jit(lambda m, e=e: _run((e.correct, e.update), prior, p, m))(_model(p))
        assert bool(b.ok), kind
        np.testing.assert_array_less(np.abs(np.asarray(b.mean - b_kf.mean)) / sd, tol)
        np.testing.assert_array_less(np.abs(np.asarray(b.cov - b_kf.cov)) / np.outer(sd, sd),
                                     tol)  # fmt: skip


def test_rts_smoother_is_the_exact_batch_posterior():
    p = LinearProblem()
    mean, covs, cond = p.posterior()
    H, Q, R = _f32(p.H, p.Q, p.R)
    system = est.linear_system(H, Q=Q, R=R)
    ys, us = _f32(p.ys, p.us)
    sm = jax.jit(lambda m: est.rts_smooth(system, est.gaussian(p.m0, p.P0), ys, us, m))(_model(p))
    sd = np.sqrt(np.einsum("tii->ti", covs))
    tol = 2 * _tolerance(p, cond)  # a forward and a backward pass
    assert bool(sm.ok)
    np.testing.assert_array_less(np.abs(np.asarray(sm.mean) - mean) / sd, tol)
    np.testing.assert_array_less(np.abs(np.asarray(sm.cov) - covs)
                                 / (sd[:, :, None] * sd[:, None, :]), tol)  # fmt: skip
    # smoothing uses the later measurements too: never less certain than filtering
    assert np.all(np.einsum("tii->ti", np.asarray(sm.cov))
                  <= np.einsum("tii->ti", np.asarray(sm.filtered.cov)) * (1 + tol))  # fmt: skip


def test_sigma_points_reproduce_a_gaussian_through_a_linear_map():
    rng = np.random.default_rng(1)
    L = rng.normal(size=(3, 3))
    mean, cov = _f32(rng.normal(size=3), L @ L.T + 0.5 * np.eye(3))
    M, off = _f32(rng.normal(size=(2, 3)), rng.normal(size=2))
    for alpha, beta, kappa in ((1.0, 2.0, 0.0), (0.5, 2.0, 1.0)):
        w = est.sigma_weights(3, alpha, beta, kappa)
        X = est.sigma_points(mean, cov, w)
        assert X.shape == (7, 3)
        m_y, P_y = est.unscented_moments(X @ M.T + off, w)
        want_m, want_P = M @ mean + off, M @ cov @ M.T
        # round-off of sums of 7 points of size |M| |x|: a few eps of the entries' scale
        scale = float(jnp.max(jnp.abs(M))) * (float(jnp.max(jnp.abs(mean)))
                                              + float(jnp.sqrt(jnp.max(cov))) * 3)  # fmt: skip
        tol = 50 * EPS32 * scale
        np.testing.assert_allclose(np.asarray(m_y), np.asarray(want_m), atol=tol)
        np.testing.assert_allclose(np.asarray(P_y), np.asarray(want_P), atol=tol * scale)


class _TwoMembers:
    """A model of the contract: two linear members that disagree, each with a variance."""

    obs_dim, act_dim = 2, 1
    probabilistic, has_reward, has_termination = True, False, False

    def predict(self, p, obs, action, *, key=None):
        from mbrax.models.base import prediction

        return prediction(p["A"] @ obs + p["b"], p["var"])


def test_a_model_of_the_contract_gives_its_members_moments():
    params = {"A": jnp.stack([jnp.eye(2), 0.5 * jnp.eye(2)]), "b": jnp.zeros((2, 2)),
              "var": jnp.array([[0.1, 0.2], [0.3, 0.4]])}  # fmt: skip
    system = est.from_model(_TwoMembers(), lambda x: x[:1], R=0.01)
    x = jnp.array([2.0, -4.0])
    mean, Q = system.step(params, x, jnp.zeros(1))
    np.testing.assert_allclose(mean, [1.5, -3.0], rtol=1e-6)
    # mean variance (0.2, 0.3) + the members' spread ((2 - 1)^2 / 4, (4 - 2)^2 / 4)
    np.testing.assert_allclose(Q, np.diag([0.2 + 0.25, 0.3 + 1.0]), rtol=1e-5, atol=1e-7)
    b = est.ekf_update(system, est.gaussian(x, jnp.eye(2)), jnp.array([1.4]), jnp.zeros(1),
                       params)  # fmt: skip
    assert bool(b.ok) and b.mean.shape == (2,)


def test_a_non_finite_covariance_is_reported_and_stays_reported():
    h = lambda x: x[:1]
    f = lambda x, u: x
    good = est.from_function(f, h, Q=1e-2, R=1e-2, state_dim=2)
    bad = est.from_function(f, h, Q=jnp.array([jnp.inf, 1.0]), R=1e-2, state_dim=2)
    y, u = jnp.array([0.1]), jnp.zeros(1)
    for kind in ("ekf", "ukf"):
        ok_est = est.make_estimator(kind, good, state_dim=2)
        bad_est = est.make_estimator(kind, bad, state_dim=2)
        b0 = ok_est.init(None, jnp.zeros(2), jnp.eye(2))
        assert bool(ok_est.update(b0, y, u, None).ok), kind
        b1 = bad_est.update(b0, y, u, None)
        assert not bool(b1.ok), kind
        assert not bool(ok_est.update(b1, y, u, None).ok), kind  # sticky
    nan_prior = est.gaussian(jnp.zeros(2), jnp.full((2, 2), jnp.nan))
    assert not bool(nan_prior.ok)


def test_filters_vmap_over_beliefs():
    p = LinearProblem()
    H, Q, R = _f32(p.H, p.Q, p.R)
    system = est.linear_system(H, Q=Q, R=R)
    means = jnp.stack([jnp.zeros(2), jnp.ones(2)])
    prior = jax.vmap(lambda m: est.gaussian(m, jnp.eye(2)))(means)
    ys = jnp.array([[0.0], [1.0]])
    b = jax.jit(jax.vmap(lambda b, y: est.ekf_update(system, b, y, jnp.zeros(1), _model(p))))(
        prior, ys
    )
    one = est.ekf_update(system, est.gaussian(jnp.ones(2), jnp.eye(2)), ys[1], jnp.zeros(1),
                         _model(p))  # fmt: skip
    np.testing.assert_allclose(b.mean[1], one.mean, rtol=1e-6)
