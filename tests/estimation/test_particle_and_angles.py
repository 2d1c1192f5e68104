"""The particle filter against the Kalman filter as particles grow; angles near +-pi."""

import jax
import jax.numpy as jnp
import numpy as np
from linear_gaussian import LinearProblem

from mbrax import estimation as est
from mbrax.estimation import particle as pf
from mbrax.models.linear import LinearModel


def _f32(*xs):
    return [jnp.asarray(x, jnp.float32) for x in xs]


def _filter(e, prior, ys, us, params):
    b = e.correct(prior, ys[0])

    def body(b, yu):
        b = e.update(b, yu[0], yu[1], params)
        return b, e.moments(b)[0]

    b, means = jax.lax.scan(body, b, (ys[1:], us))
    return b, jnp.concatenate([e.moments(e.correct(prior, ys[0]))[0][None], means])


def _moments(e, prior, ys, us, params):
    """The filtered means [T, S] and covariances [T, S, S], and the smallest ESS (PF)."""
    b = e.correct(prior, ys[0])
    first = e.moments(b)

    def body(b, yu):
        b = e.update(b, yu[0], yu[1], params)
        ess = pf.effective_size(b.logw) if isinstance(b, pf.Particles) else jnp.inf
        return b, (e.moments(b), ess)

    _, (ms, ess) = jax.lax.scan(body, b, (ys[1:], us))
    ms = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, ms)
    return ms, jnp.min(ess)


def test_systematic_resampling_keeps_each_particle_about_n_w_times():
    w = jnp.array([0.5, 0.25, 0.125, 0.125, 0.0])
    for seed in range(5):
        idx = pf.systematic_resample(jax.random.PRNGKey(seed), jnp.log(w))
        counts = np.bincount(np.asarray(idx), minlength=5)
        assert np.all(np.abs(counts - 5 * np.asarray(w)) < 1.0 + 1e-6), counts
        assert counts[4] == 0


def test_roughening_spreads_copies_by_the_range_over_n_to_the_one_over_s():
    """Four distinct particles copied 1024 times each: the jitter's std per component is
    ``factor * range_j * N^(-1/S)`` (within the 5% a 4096-sample std allows at 3 sigma), its
    mean zero, and factor 0 is no jitter."""
    base = jnp.array([[0.0, 0.0], [1.0, 0.1], [2.0, -0.1], [3.0, 0.05]])
    x = jnp.repeat(base, 1024, axis=0)
    n = x.shape[0]
    out = jax.jit(pf.roughen, static_argnums=2)(jax.random.PRNGKey(0), x, 0.2)
    sigma = 0.2 * np.array([3.0, 0.2]) * n ** (-1.0 / 2)
    jitter = np.asarray(out - x)
    np.testing.assert_allclose(jitter.std(axis=0), sigma, rtol=0.05)
    assert np.all(np.abs(jitter.mean(axis=0)) < 3 * sigma / np.sqrt(n))
    np.testing.assert_array_equal(np.asarray(pf.roughen(jax.random.PRNGKey(0), x, 0.0)), x)


def test_particle_mean_converges_to_the_kalman_mean():
    p = LinearProblem(T=12, seed=3)
    H, Q, R = _f32(p.H, p.Q, p.R)
    system = est.linear_system(H, Q=Q, R=R)
    model = LinearModel(*_f32(p.A, p.B, p.c))
    ys, us = _f32(p.ys, p.us)
    ekf = est.make_estimator("ekf", system, state_dim=2)
    kf, _ = _moments(ekf, ekf.init(None, p.m0, p.P0), ys, us, model)
    sd = np.sqrt(np.einsum("tii->ti", np.asarray(kf[1])))  # the exact filtered stds

    def rms(n):
        e = est.make_estimator("pf", system, state_dim=2, particles=n)
        keys = jax.random.split(jax.random.PRNGKey(0), 4)
        run = lambda k: _moments(e, e.init(k, p.m0, p.P0), ys, us, model)
        (means, _), ess = jax.jit(jax.vmap(run))(keys)
        assert means.shape == (4, p.T, 2)
        z = (np.asarray(means) - np.asarray(kf[0])) / sd
        return float(np.sqrt(np.mean(z**2))), float(np.min(ess))

    small, _ = rms(64)
    large, ess = rms(4096)
    # the Monte-Carlo error of a weighted mean is about the posterior std / sqrt(ESS), the ESS
    # of the worst-explained measurement, inflated by the resampling of the steps before (a
    # factor up to 5 over 12 steps); 64x the particles: about 8x smaller
    assert large < 5.0 / np.sqrt(ess), (large, ess)
    assert large < small / 4.0, (small, large)


def _rotor():
    """[theta, omega]: a free rotor, the angle measured as an encoder reads it, in [-pi, pi)."""
    dt = 0.1
    f = lambda x, u: jnp.stack([x[0] + dt * x[1], x[1]])
    h = lambda x: est.wrap(x[:1])
    return f, h


def test_angles_are_wrapped_for_a_pole_near_pi():
    f, h = _rotor()
    r = 0.02**2
    kw = dict(Q=jnp.diag(jnp.array([1e-6, 1e-4])), R=r, state_dim=2)
    with_angles = est.from_function(f, h, angles=(0,), y_angles=(0,), **kw)
    without = est.from_function(f, h, **kw)
    # the pole is up, a hair before pi: noisy readings fall either side, at +pi and at -pi
    rng = np.random.default_rng(0)
    thetas = np.pi - 0.005 + 0.0 * np.arange(12)
    ys = jnp.asarray(np.angle(np.exp(1j * (thetas + 0.02 * rng.normal(size=12))))[:, None],
                     jnp.float32)  # fmt: skip
    assert float(jnp.max(ys)) > 3.0 and float(jnp.min(ys)) < -3.0
    us = jnp.zeros((11, 1))
    for kind in ("ekf", "ukf", "pf"):
        errors = {}
        for name, system in (("with", with_angles), ("without", without)):
            e = est.make_estimator(kind, system, state_dim=2, particles=500)
            prior = e.init(jax.random.PRNGKey(1), jnp.array([np.pi - 0.03, 0.0]),
                           jnp.diag(jnp.array([0.05**2, 0.1**2])))  # fmt: skip
            mean, cov = jax.jit(lambda p, e=e: e.moments(_filter(e, p, ys, us, None)[0]))(prior)
            err = float(est.wrap(mean[0] - thetas[-1]))
            errors[name] = (abs(err), float(jnp.sqrt(cov[0, 0])))
        # wrapped: within 4 of its own std (and that std below the reading noise) of the truth
        err, sd = errors["with"]
        assert err < 4 * sd + 1e-3 and sd < 0.02, (kind, errors)
        # the same filter told nothing of the angle is off by far more: the test can fail
        assert errors["without"][0] > 10 * max(err, 0.01), (kind, errors)


def test_circular_mean_of_points_either_side_of_pi():
    xs = jnp.array([[np.pi - 0.1], [-np.pi + 0.1]], jnp.float32)
    w = jnp.array([0.5, 0.5])
    m = est.weighted_mean(xs, w, (0,))
    assert abs(float(est.wrap(m[0] - np.pi))) < 1e-5  # not the 0 of the plain mean
    assert abs(float(est.weighted_mean(xs, w, ())[0])) < 1e-6


def test_particle_filter_reports_a_measurement_no_particle_explains():
    f, h = _rotor()
    system = est.from_function(f, h, Q=1e-4, R=1e-4, state_dim=2)
    e = est.make_estimator("pf", system, state_dim=2, particles=16)
    b0 = e.init(jax.random.PRNGKey(0), jnp.zeros(2), jnp.eye(2))
    ok = jax.jit(jax.vmap(lambda y: e.update(b0, y, jnp.zeros(1), None).ok))
    assert np.array_equal(ok(jnp.array([[0.1], [jnp.inf]])), [True, False])
