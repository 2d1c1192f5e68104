"""Linear models: the least-squares fits recover what they should."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbrax import tasks
from mbrax.data.excitation import chirp
from mbrax.models.linear import (
    LinearModel,
    fit_linear,
    fit_time_varying,
    predict_linear,
    predict_time_varying,
    rollout_linear,
    rollout_time_varying,
)
from mbrax.planners.lqr import linearize


@pytest.fixture(autouse=True)
def x64():
    with jax.enable_x64(True):
        yield


def random_system(rng, s=4, a=2):
    return LinearModel(
        A=0.5 * rng.standard_normal((s, s)), B=rng.standard_normal((s, a)), c=rng.standard_normal(s)
    )


def test_fit_linear_recovers_a_random_system_exactly():
    rng = np.random.default_rng(0)
    true = random_system(rng)
    xs, us = rng.standard_normal((50, 4)), rng.standard_normal((50, 2))
    xs_next = predict_linear(true, xs, us)
    fit = fit_linear(xs, us, xs_next)
    for got, want in zip(fit, true, strict=True):
        np.testing.assert_allclose(got, want, atol=1e-10)
    # Without a bias the offset is zero, and the fit is exact when the system has none.
    no_c = true._replace(c=np.zeros(4))
    fit0 = fit_linear(xs, us, predict_linear(no_c, xs, us), fit_bias=False)
    np.testing.assert_allclose(fit0.A, no_c.A, atol=1e-10)
    np.testing.assert_array_equal(fit0.c, 0.0)
    # A rollout of the fit reproduces the system's.
    x0, u_seq = rng.standard_normal(4), rng.standard_normal((10, 2))
    np.testing.assert_allclose(rollout_linear(fit, x0, u_seq), rollout_linear(true, x0, u_seq))


def test_fit_linear_regularisation_pulls_towards_the_prior():
    rng = np.random.default_rng(1)
    true, prior = random_system(rng), random_system(rng)
    xs, us = rng.standard_normal((6, 4)), rng.standard_normal((6, 2))  # too few: 6 < 4 + 2 + 1
    xs_next = predict_linear(true, xs, us) + 0.01 * rng.standard_normal((6, 4))
    strong = fit_linear(xs, us, xs_next, reg=1e8, prior=prior)
    np.testing.assert_allclose(strong.A, prior.A, atol=1e-5)
    np.testing.assert_allclose(strong.B, prior.B, atol=1e-5)
    # The offset is never regularised: it absorbs the mean residual of the prior.
    mean_resid = np.mean(xs_next - xs @ prior.A.T - us @ prior.B.T, axis=0)
    np.testing.assert_allclose(strong.c, mean_resid, atol=1e-4)
    towards_zero = fit_linear(xs, us, xs_next, reg=1e8)
    assert np.max(np.abs(towards_zero.A)) < 1e-5
    # Mild regularisation makes the under-determined fit well defined and predictive.
    mild = fit_linear(xs, us, xs_next, reg=1e-6)
    np.testing.assert_allclose(predict_linear(mild, xs, us), xs_next, atol=1e-4)


def test_time_varying_fit_recovers_the_linearisation_along_a_reference():
    task = tasks.pendulum_swingup()
    horizon, n_roll, eps = 40, 12, 1e-4
    ref_us = 0.8 * chirp(jax.random.PRNGKey(0), horizon, 1, dt=task.spec.dt, f0=0.2, f1=1.0)
    ref_us = ref_us.astype(jnp.float64)
    ref_x0 = jnp.array([0.3, 0.0])

    def rollout(x0, us):
        def one(x, u):
            x = task.dynamics(x, u)
            return x, x

        return jnp.concatenate([x0[None], jax.lax.scan(one, x0, us)[1]], axis=0)

    k1, k2 = jax.random.split(jax.random.PRNGKey(1))
    x0s = ref_x0 + eps * jax.random.normal(k1, (n_roll, 2), jnp.float64)
    us = ref_us + eps * jax.random.normal(k2, (n_roll, horizon, 1), jnp.float64)
    roll = jax.jit(jax.vmap(rollout))
    xs = roll(x0s, us)
    ref_xs = roll(ref_x0[None], ref_us[None])[0]

    fit = fit_time_varying(xs, us, ref_xs=ref_xs, ref_us=ref_us)
    lin = jax.jit(linearize, static_argnums=0)(task.dynamics, ref_xs[:-1], ref_us)
    # The deviations are O(eps), so the fit equals the Jacobians up to O(eps) curvature terms.
    a_err = np.max(np.abs(np.asarray(fit.A - lin.A)))
    b_err = np.max(np.abs(np.asarray(fit.B - lin.B)))
    assert a_err < 1e-4 * max(1.0, float(np.max(np.abs(np.asarray(lin.A)))))
    assert b_err < 1e-4 * max(1.0, float(np.max(np.abs(np.asarray(lin.B)))))
    np.testing.assert_allclose(fit.c, 0.0, atol=1e-6)  # the reference is a true trajectory
    # the linearisation's residual along the reference (a rollout of the dynamics) is zero
    pred = jnp.einsum("tij,tj->ti", lin.A, ref_xs[:-1]) + jnp.einsum("tij,tj->ti", lin.B, ref_us)
    np.testing.assert_allclose(pred + lin.c - ref_xs[1:], 0.0, atol=1e-12)
    # The time-varying model predicts a perturbed rollout to second order in the perturbation.
    pred = jax.jit(rollout_time_varying)(fit, xs[0, 0], us[0])
    assert np.max(np.abs(np.asarray(pred - xs[0]))) < 1e-6
    x1 = predict_time_varying(fit, 0, xs[1, 0], us[1, 0])
    np.testing.assert_allclose(x1, xs[1, 1], atol=1e-7)
    # With fewer rollouts than unknowns per step, regularising towards the linearisation
    # (a prior, e.g. from a nominal model) keeps the fit at the prior where data say nothing.
    few = fit_time_varying(xs[:2], us[:2], ref_xs=ref_xs, ref_us=ref_us, reg=1e-3, prior=lin)
    np.testing.assert_allclose(few.A, lin.A, atol=1e-3)


def test_linearize_is_exact_at_the_point_and_matches_jacfwd():
    task = tasks.cartpole_swingup()
    x, u = jnp.array([0.1, -0.2, 2.5, 0.7]), jnp.array([0.3])
    lin = jax.jit(linearize, static_argnums=0)(task.dynamics, x, u)
    x_next, jac_x = jax.jit(lambda x, u: (task.dynamics(x, u), jax.jacfwd(task.dynamics)(x, u)))(
        x, u
    )
    np.testing.assert_allclose(predict_linear(lin, x, u), x_next, atol=1e-12)
    np.testing.assert_allclose(lin.A, jac_x, atol=1e-12)
