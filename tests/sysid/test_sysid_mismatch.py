"""System identification against data the identification model does not generate exactly.

The model is always the project's physics model (:mod:`mbrax.models.physics`) with its
Levenberg-Marquardt fit (:func:`mbrax.sysid.identify`); the data come from

* a simulator written here: the model's own RK4 step plus Gaussian process noise (correctly
  specified: the one-step fit is the maximum-likelihood fit), or the same pendulum with an
  effect the model lacks: Coulomb friction, or a first-order lag between the commanded and
  the applied torque;
* MuJoCo (the cart-pole of :mod:`mbrax.sysid.mujoco_fit`): a capsule pole instead of a thin
  rod, MuJoCo's own equations and integrators (its default: semi-implicit Euler at 10 ms with
  implicit joint damping).

What is asserted is what identification guarantees in each case: standard errors that cover
the truth (checked over many data sets, with a stated false-failure probability), white
one-step residuals for the correct model and coloured ones when an effect is missing, and a
bias bounded by the size of the unmodelled effect.

Bias bounds. Let delta be the residual vector at the true parameters (the data minus the
model's prediction: the unmodelled effect) and J the Jacobian of the residuals in the log
parameters phi there. To first order the fit moves phi by b = -(J^T J)^-1 J^T delta, so by
Cauchy-Schwarz |b_i| <= |delta| sqrt((J^T J)^-1_ii), the worst case over every effect of
that size. ``identify(..., max_iter=0)`` started at the truth gives exactly this: its
log-standard error times sqrt(m - n) (its sigma^2 is |delta|^2 / (m - n)). The second-order
remainder is about |b|^2 times the curvature of the predictions in log parameters, which is of
order the largest power (2) with which a parameter enters them (m l^2, ...): 2 |b|_inf^2.
"""

from functools import partial

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from scipy import stats

from mbrax import sysid
from mbrax.data import excitation
from mbrax.models import physics as ph
from mbrax.sysid import mujoco_fit

# A false-failure probability for each statistical assertion below (union bound per test).
FALSE_FAILURE = 1e-4


def log_errors(result, true):
    return np.log(result.estimates / np.array([getattr(true, n) for n in result.names]))


def bias_bound(step, data, true, free, **kw):
    """The first-order worst-case bias |delta| sqrt((J^T J)^-1_ii) at the truth (log units)."""
    at = sysid.identify(step, data, true, free, max_iter=0, warn=False, **kw)
    np.testing.assert_allclose(at.estimates, [getattr(true, n) for n in free], rtol=1e-12)
    return at.log_std_errors * np.sqrt(at.n_residuals - len(free))


# ---------------------------------------------------------------------------------------------
# The whiteness test itself


def test_residual_whiteness_statistic():
    rng = np.random.default_rng(0)
    # One component: T^2 sum r_k^2 / (T - k), the Ljung-Box statistic times T / (T + 2).
    e = rng.standard_normal(300)
    c = e - e.mean()
    r = np.array([c[k:] @ c[:-k] for k in range(1, 8)]) / (c @ c)
    lb = 300 * 302 * np.sum(r**2 / (300 - np.arange(1, 8)))
    w = sysid.residual_whiteness(e, lags=7, alpha=0.05)
    assert w.dof == 7 and w.rank == 1 and w.lags == 7
    assert w.statistic == pytest.approx(lb * 300 / 302, rel=1e-12)
    assert w.threshold == pytest.approx(stats.chi2.ppf(0.95, 7), rel=1e-12)
    np.testing.assert_allclose(w.autocorrelation[:, 0, 0], r, rtol=1e-12)
    # Invariant under an invertible mixing of the components; a component that is a
    # combination of the others adds nothing (the rank drops, and so do the dof).
    e2 = rng.standard_normal((300, 2))
    mix = np.array([[2.0, 0.5], [-1.0, 3.0]])
    a, b = sysid.residual_whiteness(e2, lags=5), sysid.residual_whiteness(e2 @ mix, lags=5)
    assert a.dof == 20 and b.statistic == pytest.approx(a.statistic, rel=1e-9)
    dep = sysid.residual_whiteness(np.stack([e, 2.0 * e], axis=1), lags=7)
    assert dep.rank == 1 and dep.dof == 7
    assert dep.statistic == pytest.approx(w.statistic, rel=1e-9)
    assert sysid.residual_whiteness(e2).lags == 10  # default min(10, T // 5)
    for bad in (dict(lags=0), dict(lags=299), dict(alpha=0.0), dict(fitted=20)):
        with pytest.raises(ValueError):
            sysid.residual_whiteness(e2, **({"lags": 5} | bad))
    with pytest.raises(ValueError, match="constant"):
        sysid.residual_whiteness(np.ones((50, 2)))

    # Calibration on white noise: the statistic has the chi^2(dof) mean (its standard error
    # over n draws is sqrt(2 dof / n); 5 of them, plus h / T for the finite-sample terms).
    n, t_len, h = 400, 200, 5
    draws = [sysid.residual_whiteness(rng.standard_normal((t_len, 2)), lags=h) for _ in range(n)]
    q = np.array([d.statistic for d in draws])
    dof = draws[0].dof
    assert abs(q.mean() - dof) <= 5 * np.sqrt(2 * dof / n) + dof * h / t_len
    # ... and false alarms at rate alpha: more than the binomial bound has probability
    # <= FALSE_FAILURE (with alpha = 0.01).
    assert sum(not d.white for d in draws) <= stats.binom.isf(FALSE_FAILURE, n, 0.01)

    # Power: an AR(1) component x_t = 0.5 x_{t-1} + noise has lag-k autocorrelation 0.5^k, so
    # Q is about noncentral chi^2 with lambda = T sum_k 0.25^k; it is detected unless Q falls
    # below the threshold, which has (computed) probability far below FALSE_FAILURE.
    t_len, phi = 400, 0.5
    ar = np.zeros(t_len)
    noise = rng.standard_normal((t_len, 2))
    for t in range(1, t_len):
        ar[t] = phi * ar[t - 1] + noise[t, 0]
    w = sysid.residual_whiteness(np.stack([ar, noise[:, 1]], axis=1), lags=h)
    lam = t_len * np.sum(phi ** (2 * np.arange(1, h + 1)))
    assert stats.ncx2.cdf(w.threshold, w.dof, lam) < FALSE_FAILURE
    assert not w.white and w.p_value < 0.01
    assert w.autocorrelation[0, 0, 0] == pytest.approx(phi, abs=5 / np.sqrt(t_len))


# ---------------------------------------------------------------------------------------------
# Pendulum: correct model with process noise, and two effects the model lacks

DT = 0.05
T = 400
SIGMA = 0.002  # process noise per step, on the angle and the rate (the fit's noise model)
PENDULUM = ph.PendulumParams()  # the pendulum task's values; gear (3 N m) known
FREE = ("mass", "length", "damping")
GUESS = PENDULUM._replace(mass=1.5, length=0.7, damping=0.1)
STEP = ph.make_step(DT, "rk4", 1)
COULOMB = 0.3  # N m: 10% of the actuator's largest torque
LAG = 0.1  # s: time constant of the applied torque following the command


def _lagged_step(p, z, u, lag, substeps=10):
    """RK4 of [theta, omega, tau] with tau' = (gear u - tau) / lag driving the pendulum."""

    def deriv(z):
        th, w, tau = z
        acc = (tau - p.damping * w - p.mass * p.gravity * p.length * jnp.sin(th)) / (
            p.mass * p.length**2
        )
        return jnp.stack([w, acc, (p.gear * u[0] - tau) / lag])

    h = DT / substeps

    def one(z, _):
        k1 = deriv(z)
        k2 = deriv(z + 0.5 * h * k1)
        k3 = deriv(z + 0.5 * h * k2)
        k4 = deriv(z + h * k3)
        return z + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4), None

    return jax.lax.scan(one, z, None, length=substeps)[0]


@partial(jax.jit, static_argnums=0)
def _simulate(kind, key):
    k_u, k_noise = jax.random.split(key)
    us = excitation.random_steps(k_u, T, 1).astype(jnp.float64)
    noise = SIGMA * jax.random.normal(k_noise, (T, 2), jnp.float64)
    p = jax.tree.map(jnp.float64, PENDULUM)

    def one(z, inputs):
        u, e = inputs
        x = z[:2]
        if kind == "matched":  # the identification model itself
            x = STEP(p, x, u)
        elif kind == "coulomb":  # plus Coulomb friction (tanh-smoothed), a finer RK4
            x = ph.step(p._replace(coulomb=COULOMB), x, u, DT, "rk4", 10)
        else:  # "lag": the torque lags the command
            z = _lagged_step(p, z, u, LAG)
            x = z[:2]
        z = jnp.concatenate([x + e, z[2:]])
        return z, z[:2]

    z0 = jnp.array([0.5, 0.0, 0.0])
    _, xs = jax.lax.scan(one, z0, (us, noise))
    return jnp.concatenate([z0[None, :2], xs]), us


def simulate(kind, seed):
    """(xs[T + 1, 2], us[T, 1]) in float64; the seed picks the excitation and the noise."""
    with jax.enable_x64(True):
        xs, us = _simulate(kind, jax.random.PRNGKey(seed))
        return np.asarray(xs), np.asarray(us)


@jax.jit
def _one_step_residuals(params, xs, us):
    return xs[1:] - jax.vmap(STEP, (None, 0, 0))(params, xs[:-1], us)


def one_step_residuals(params, xs, us):
    with jax.enable_x64(True):
        p = jax.tree.map(jnp.float64, params)
        return np.asarray(_one_step_residuals(p, jnp.asarray(xs), jnp.asarray(us)))


def test_standard_errors_cover_the_truth_and_residuals_are_white():
    """Correct model, process noise: over K data sets the estimates scatter about the truth as
    the standard errors say, sigma is recovered, and the residuals pass the whiteness test at
    its nominal false-alarm rate. Each assertion fails by chance with probability at most
    FALSE_FAILURE (asymptotic normality of the least-squares estimate: accurate when the
    relative standard errors are small, asserted below 10%; here they are 2% or less)."""
    k = 20
    true = np.array([getattr(PENDULUM, n) for n in FREE])
    z, maha, s2, white = [], [], [], []
    for seed in range(k):
        xs, us = simulate("matched", seed)
        res = sysid.identify(STEP, (xs, us), GUESS, FREE, warn=False)
        assert res.converged and np.all(res.log_std_errors < 0.1)
        z.append((res.estimates - true) / res.std_errors)
        d = log_errors(res, PENDULUM)
        maha.append(d @ np.linalg.solve(res.covariance, d))
        s2.append(res.sigma2 * (res.n_residuals - len(FREE)))
        white.append(sysid.residual_whiteness(one_step_residuals(res.params, xs, us), alpha=0.05))
    z = np.array(z)
    # |z| <= 2 with probability p = 0.9545: each parameter's count is Binomial(k, p).
    p = stats.chi2.cdf(4.0, 1)
    least = stats.binom.ppf(FALSE_FAILURE, k, p)  # P(count < least) <= FALSE_FAILURE
    assert np.all(np.sum(np.abs(z) <= 2, axis=0) >= least), z
    # The squared Mahalanobis distances (full covariance) add up to chi^2(3 k): neither too
    # large (error bars too small) nor too small (error bars too large).
    lo, hi = stats.chi2.ppf([FALSE_FAILURE / 2, 1 - FALSE_FAILURE / 2], len(FREE) * k)
    assert lo <= sum(maha) <= hi
    # sigma^2 (m - n) / SIGMA^2 ~ chi^2(m - n), independently over the data sets.
    dof = (2 * T - len(FREE)) * k
    lo, hi = stats.chi2.ppf([FALSE_FAILURE / 2, 1 - FALSE_FAILURE / 2], dof)
    assert lo <= sum(s2) / SIGMA**2 <= hi
    # Whiteness rejected at alpha = 0.05 in at most the binomial bound of the k data sets.
    rejected = sum(not w.white for w in white)
    assert rejected <= stats.binom.isf(FALSE_FAILURE, k, 0.05), [w.statistic for w in white]


# With the lag, the best positive damping is zero (the fit pushes it through its log-space
# bound); its standard error is then inf times zero, which numpy warns about.
ZERO_DAMPING = pytest.mark.filterwarnings("ignore:invalid value encountered in multiply")


@pytest.mark.parametrize("kind", ["coulomb", pytest.param("lag", marks=ZERO_DAMPING)])
def test_whiteness_detects_an_unmodelled_effect(kind):
    """The same excitation and noise as three of the correctly specified data sets, plus
    Coulomb friction (0.3 N m) or a 0.1 s actuator lag that the model lacks: the fit still
    converges, but its residuals fail the whiteness test that those of the correct model pass
    (each at level FALSE_FAILURE). What the model misses depends on the state and the input,
    which change slowly, so it carries over from one step to the next. And the standard
    errors, which assume white residuals, no longer cover the truth."""
    for seed in range(3):
        xs0, us0 = simulate("matched", seed)
        res0 = sysid.identify(STEP, (xs0, us0), GUESS, FREE, warn=False)
        w0 = sysid.residual_whiteness(
            one_step_residuals(res0.params, xs0, us0), alpha=FALSE_FAILURE
        )
        assert w0.white, (w0.statistic, w0.threshold)
        xs, us = simulate(kind, seed)
        res = sysid.identify(STEP, (xs, us), GUESS, FREE, warn=False)
        assert res.converged
        w = sysid.residual_whiteness(one_step_residuals(res.params, xs, us), alpha=FALSE_FAILURE)
        assert not w.white, (w.statistic, w.threshold)
        if kind == "coulomb":
            # Friction opposing the motion looks like extra viscous damping to the model:
            # the damping absorbs it, far beyond its standard error.
            assert res.params.damping > PENDULUM.damping + 4 * res.std_errors[2]
        else:  # the mass takes up much of the lag
            assert abs(res.params.mass - PENDULUM.mass) > 4 * res.std_errors[0]


# ---------------------------------------------------------------------------------------------
# MuJoCo cart-pole

SUBSTEPS = 5  # MuJoCo steps (10 ms) per sample (50 ms), the control held
CARTPOLE_FREE = ("cart_mass", "pole_mass", "pole_length", "cart_friction", "pole_damping")
CARTPOLE_STEP = ph.make_step(DT, "rk4", 2)


def equivalent_cartpole(model):
    """The physics model's parameters for a MuJoCo cart-pole: the pole's mass m' and length l'
    of the uniform rod with the same first and second moments about the hinge (m' l' / 2 =
    m c, m' l'^2 / 3 = I_hinge; the capsule's caps make it no thin rod), the cart the rest of
    the sliding mass, the joint damping as viscous friction."""
    body = lambda name: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    dof = lambda name: model.jnt_dofadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)]
    pole = body("pole")
    m, c = model.body_mass[pole], model.body_ipos[pole][2]
    i_hinge = model.body_inertia[pole][1] + m * c**2
    length = 3.0 * i_hinge / (2.0 * m * c)
    mass = 2.0 * m * c / length
    return ph.CartPoleParams(
        cart_mass=float(model.body_mass[body("cart")] + m - mass),
        pole_mass=float(mass),
        pole_length=float(length),
        cart_friction=float(model.dof_damping[dof("slider")]),
        pole_damping=float(model.dof_damping[dof("hinge")]),
        gravity=float(-model.opt.gravity[2]),
        gear=float(model.actuator_gear[0, 0]),
    )


def mujoco_data(model, steps=300):
    """(xs[T + 1, 4], us[T, 1]) sampled every 50 ms in the physics model's state [p, theta,
    v, omega]: MuJoCo's hinge angle alpha is zero upright and turns the other way, so
    theta = pi - alpha."""
    us = np.asarray(excitation.random_steps(jax.random.PRNGKey(0), steps, 1), np.float64)
    states = mujoco_fit.simulate(
        model, None, np.array([0.0, np.pi - 0.3]), np.zeros(2), np.repeat(us, SUBSTEPS, axis=0)
    )[::SUBSTEPS]
    xs = np.stack([states[:, 0], np.pi - states[:, 1], states[:, 2], -states[:, 3]], axis=1)
    return xs, us


def cartpole_guess(true):
    """The free parameters off by 20-100%; gravity and gear (fixed) at MuJoCo's values."""
    return true._replace(
        cart_mass=0.8, pole_mass=0.4, pole_length=0.8, cart_friction=0.3, pole_damping=0.1
    )


def test_mujoco_cartpole_recovers_the_equivalent_rod():
    """MuJoCo with its RK4 integrator: the model can represent the capsule pole exactly (as
    its equivalent rod), so what remains is integration error (RK4 at 10 ms against RK4 at
    25 ms) and the estimates must lie within the first-order bias bound it implies. That bound
    is far tighter than the difference between the equivalent rod and the MJCF's nominal
    0.3 kg, 0.6 m pole, so the data tell the two apart."""
    model = mujoco_fit.cartpole_model()
    model.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    true = equivalent_cartpole(model)
    xs, us = mujoco_data(model)
    res = sysid.identify(CARTPOLE_STEP, (xs, us), cartpole_guess(true), CARTPOLE_FREE)
    assert res.converged and res.warnings == ()
    bound = bias_bound(CARTPOLE_STEP, (xs, us), true, CARTPOLE_FREE)
    err = log_errors(res, true)
    assert np.all(np.abs(err) <= bound + 2 * bound.max() ** 2), (err, bound)
    nominal = true._replace(cart_mass=1.0, pole_mass=0.3, pole_length=0.6)
    off = np.abs(log_errors(res, nominal))[:3]
    assert np.all(off > 10 * bound[:3]), (off, bound)


def test_mujoco_cartpole_euler_bias_is_the_projected_integrator_error():
    """MuJoCo's default semi-implicit Euler at 10 ms: an integrator the model does not have.
    The estimates are biased, within the worst-case bound for an effect of that size, and the
    bias is the least-squares projection b of the one-step discrepancy at the truth onto the
    parameters, up to the second-order remainder 2 |b|^2 (see the module docstring)."""
    model = mujoco_fit.cartpole_model()
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    true = equivalent_cartpole(model)
    xs, us = mujoco_data(model)
    res = sysid.identify(CARTPOLE_STEP, (xs, us), cartpole_guess(true), CARTPOLE_FREE)
    assert res.converged and res.warnings == ()
    bound = bias_bound(CARTPOLE_STEP, (xs, us), true, CARTPOLE_FREE)
    with jax.enable_x64(True):
        theta = jnp.asarray([getattr(true, n) for n in CARTPOLE_FREE])
        x, u, target = jnp.asarray(xs[:-1]), jnp.asarray(us), jnp.asarray(xs[1:])

        def residual(phi):
            p = true._replace(**dict(zip(CARTPOLE_FREE, jnp.exp(phi), strict=True)))
            return (target - jax.vmap(CARTPOLE_STEP, (None, 0, 0))(p, x, u)).reshape(-1)

        delta = np.asarray(residual(jnp.log(theta)))
        jac = np.asarray(jax.jacfwd(residual)(jnp.log(theta)))
    b = -np.linalg.solve(jac.T @ jac, jac.T @ delta)
    remainder = 2 * np.max(np.abs(b)) ** 2
    err = log_errors(res, true)
    assert np.all(np.abs(err) <= bound + remainder), (err, bound)
    assert np.all(np.abs(err - b) <= remainder), (err, b)
    # Not vacuous: the bias is larger than what the remainder allows.
    assert np.max(np.abs(err)) > 2 * remainder
