"""System identification on data of the project's own simulators: Levenberg-Marquardt
converges to their parameters, its error bars cover the truth under noise, and it says when
the data cannot identify them.

These simulators share the identification model's equations: they differ from it only in the
number of RK4 substeps (and the float32 rounding of the recorded states), so the noise-free
tests check the optimiser against the small bias that this implies, not identification under
a real model mismatch. That is in ``test_sysid_mismatch.py`` (MuJoCo data, unmodelled
friction and actuator lag, residual whiteness).

Bias bound. With delta the residuals at the true parameters and J their Jacobian in the log
parameters there, the fit moves log theta_i by at most B_i = |delta| sqrt((J^T J)^-1_ii) to
first order (Cauchy-Schwarz), whatever the discrepancy; ``identify(..., max_iter=0)`` at the
truth gives it as log_std_error_i sqrt(m - n), since its sigma^2 is |delta|^2 / (m - n). The
second-order remainder is about B^2 times the curvature of the predictions in log
parameters, of the order of the largest power (2) with which a parameter enters them: the
tests allow 2 max_i B_i^2 more."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from mbrax import sysid, tasks
from mbrax.data import excitation
from mbrax.models import physics as ph

DT = 0.05
# The identified models integrate with one RK4 step per dt for the pendulum, two for the
# cart-pole and the acrobot; the data come from the tasks' own simulators (RK4 with 2 and 4
# substeps) or, for systems without a task, from a 10-substep RK4 of the same model: the only
# mismatch is the integrator's step, a bias of about 1% at most by the bound above (for the
# acrobot's weakly excited damping1; a few 1e-3 or less elsewhere). (A one-step RK4
# cart-pole model is biased by up to ~0.6% on data where the pole spins at 20 rad/s.)
STEP = ph.make_step(DT, "rk4", 1)
STEP2 = ph.make_step(DT, "rk4", 2)
PENDULUM = ph.PendulumParams()
CARTPOLE = ph.CartPoleParams()
PENDULUM_FREE = ("mass", "length", "damping")  # gear (3 N m per unit action) known
CARTPOLE_FREE = ("cart_mass", "pole_mass", "pole_length", "cart_friction")  # gear known
PENDULUM_GUESS = PENDULUM._replace(mass=1.5, length=0.7, damping=0.1)
CARTPOLE_GUESS = CARTPOLE._replace(cart_mass=0.8, pole_mass=0.3, pole_length=0.8, cart_friction=0.2)


# A false-failure probability for each statistical assertion (union bound per test).
FALSE_FAILURE = 1e-4


@functools.cache
def pendulum_task(process_noise=0.0):
    return tasks.pendulum_swingup(process_noise=process_noise)


PENDULUM_TASK = pendulum_task()


@functools.cache
def pendulum_data(process_noise=0.0, seed=0, length=200):
    actions = excitation.random_steps(jax.random.PRNGKey(seed), length, 1)
    return sysid.collect(pendulum_task(process_noise), jax.random.PRNGKey(seed), actions)


def relative_errors(result, true):
    return {n: abs(getattr(result.params, n) / getattr(true, n) - 1) for n in result.names}


def log_errors(result, true):
    return np.log(result.estimates / np.array([getattr(true, n) for n in result.names]))


def assert_within_bias_bound(step, data, result, true, **kw):
    """|log(estimate / truth)| <= B_i + 2 max_i B_i^2, B_i = |delta| sqrt((J^T J)^-1_ii)."""
    at = sysid.identify(step, data, true, result.names, max_iter=0, warn=False, **kw)
    np.testing.assert_allclose(at.estimates, [getattr(true, n) for n in result.names])
    bound = at.log_std_errors * np.sqrt(at.n_residuals - len(result.names))
    err = log_errors(result, true)
    assert np.all(np.abs(err) <= bound + 2 * bound.max() ** 2), (err, bound)
    return bound


def test_noise_free_pendulum_within_the_integrator_bias_bound():
    xs, us = pendulum_data()
    res = sysid.identify(STEP, (xs, us), PENDULUM_GUESS, PENDULUM_FREE)
    assert res.converged and res.warnings == ()
    assert_within_bias_bound(STEP, (xs, us), res, PENDULUM)
    assert res.condition_number_scaled < 100
    table = sysid.format_table(res, PENDULUM)
    for name in PENDULUM_FREE:
        assert name in table
    assert "true" in table and "%" in table and "condition number" in table
    # The fixed parameters are left alone.
    assert res.params.gear == PENDULUM.gear and res.params.gravity == PENDULUM.gravity


def test_noise_free_cartpole_within_the_integrator_bias_bound():
    """All four of cart mass, pole mass, pole length and cart friction are identifiable when
    the actuator gear (10 N per unit action) is known. (With the gear free as well, only the
    ratios pole_mass / cart_mass, cart_friction / cart_mass, gear / cart_mass and the length
    are: the same check as the pendulum's below.)"""
    task = tasks.cartpole_swingup()
    actions = excitation.random_steps(jax.random.PRNGKey(0), 300, 1)
    xs, us = sysid.collect(task, jax.random.PRNGKey(0), actions)
    xs = ph.from_task_state(CARTPOLE, xs)  # the task keeps [p, v, theta, omega]
    res = sysid.identify(STEP2, (xs, us), CARTPOLE_GUESS, CARTPOLE_FREE)
    assert res.converged and res.warnings == ()
    assert_within_bias_bound(STEP2, (xs, us), res, CARTPOLE)


def assert_covers(results, true, sigma):
    """Over K independent data sets, the squared Mahalanobis distances of the estimates from
    the truth (in log parameters, with the reported covariance) add up to chi^2(n K), and the
    residual variances to sigma^2 chi^2((m - n) K) / (m - n): each fails by chance with
    probability FALSE_FAILURE (asymptotically; the integrator's bias is negligible: its bound
    on the noise-free pendulum data is under 1% of these standard errors)."""
    n = len(results[0].names)
    maha = sum(
        log_errors(r, true) @ np.linalg.solve(r.covariance, log_errors(r, true)) for r in results
    )
    lo, hi = stats.chi2.ppf([FALSE_FAILURE / 2, 1 - FALSE_FAILURE / 2], n * len(results))
    assert lo <= maha <= hi, (maha, lo, hi)
    # m - n, the segment starts counted among the parameters under multiple shooting
    dof = [r.n_residuals - n - (0 if r.initial_states is None else r.initial_states.size)
           for r in results]  # fmt: skip
    s2 = sum(r.sigma2 * d for r, d in zip(results, dof, strict=True)) / sigma**2
    lo, hi = stats.chi2.ppf([FALSE_FAILURE / 2, 1 - FALSE_FAILURE / 2], sum(dof))
    assert lo <= s2 <= hi, (s2, lo, hi)


def test_noisy_data_standard_errors_cover_the_truth():
    k = 10
    # Process noise (the task's option, on the angle and the rate): the one-step fit is the
    # maximum-likelihood fit, and sigma the per-step noise process_noise * sqrt(dt).
    results = []
    for seed in range(k):
        xs, us = pendulum_data(process_noise=0.005, seed=seed)
        res = sysid.identify(STEP, (xs, us), PENDULUM_GUESS, PENDULUM_FREE)
        assert res.converged
        assert np.all(res.log_std_errors < 0.15) and np.all(res.log_std_errors > 1e-4)
        results.append(res)
    assert_covers(results, PENDULUM, 0.005 * np.sqrt(DT))
    # Observation noise on the measured states: multiple shooting (free segment starts).
    xs, us = pendulum_data()
    results = []
    for seed in range(k):
        noisy = xs + 0.01 * jax.random.normal(jax.random.PRNGKey(100 + seed), xs.shape)
        res = sysid.identify(
            STEP, (noisy, us), PENDULUM_GUESS, PENDULUM_FREE, horizon=10, free_initial_states=True
        )
        assert res.converged and res.initial_states.shape == (20, 2)
        results.append(res)
    assert_covers(results, PENDULUM, 0.01)


def test_multi_step_residuals():
    xs, us = pendulum_data()
    res = sysid.identify(STEP, (xs, us), PENDULUM_GUESS, PENDULUM_FREE, horizon=5)
    assert res.converged and res.n_residuals == (200 - 5 + 1) * 5 * 2
    assert_within_bias_bound(STEP, (xs, us), res, PENDULUM, horizon=5)


def test_unexciting_data_are_flagged():
    task = PENDULUM_TASK
    xs, us = sysid.collect(task, jax.random.PRNGKey(0), jnp.zeros((200, 1)), x0=jnp.zeros(2))
    with pytest.warns(sysid.SysIdWarning):
        res = sysid.identify(STEP, (xs, us), PENDULUM_GUESS, PENDULUM_FREE)
    text = " ".join(res.warnings)
    assert "not excited" in text and "input is zero" in text and "never move" in text
    for name in PENDULUM_FREE:
        assert f"'{name}' is not excited" in text
    assert np.all(np.isinf(res.std_errors)) and np.isinf(res.condition_number)
    assert "unident." in sysid.format_table(res, PENDULUM)
    # Zero input but a swinging pendulum: only the gear is not excited, and with it free the
    # mass is tied to the damping (only damping / mass, and the length, are identifiable).
    xs, us = sysid.collect(task, jax.random.PRNGKey(0), jnp.zeros((200, 1)), x0=jnp.array([1.0, 0]))
    with pytest.warns(sysid.SysIdWarning):
        res = sysid.identify(
            STEP, (xs, us), PENDULUM_GUESS._replace(gear=2.0), (*PENDULUM_FREE, "gear")
        )
    text = " ".join(res.warnings)
    assert "'gear' is not excited" in text and "'length' is not excited" not in text
    assert {c.label for c in res.identifiable} == {"damping / mass", "length"}


def test_structurally_unidentifiable_set_reports_its_combinations():
    """Mass, damping and gear together: scaling all three leaves the pendulum unchanged."""
    xs, us = pendulum_data()
    guess = PENDULUM._replace(mass=1.5, damping=0.1, gear=2.0)
    with pytest.warns(sysid.SysIdWarning):
        res = sysid.identify(STEP, (xs, us), guess, ("mass", "damping", "gear"))
    assert res.converged and any("only the combination" in m for m in res.warnings)
    combos = {c.label: c for c in res.identifiable}
    assert set(combos) == {"damping / mass", "gear / mass"}
    assert combos["gear / mass"].value == pytest.approx(3.0, rel=5e-3)
    assert combos["damping / mass"].value == pytest.approx(0.05, rel=5e-3)
    assert 0 < combos["gear / mass"].std_error < 1e-3
    assert np.all(np.isinf(res.std_errors))
    assert res.null_directions.shape == (1, 3)
    np.testing.assert_allclose(np.abs(res.null_directions[0]), 3**-0.5, atol=1e-4)
    table = sysid.format_table(res, PENDULUM)
    assert "gear / mass" in table and "identifiable combinations" in table


def _simulate(params, dt, actions, x0):
    """Reference data for systems without a task: a fine (10-substep) RK4 of the model."""

    @jax.jit
    def run(x0, actions):
        def one(x, u):
            x = ph.step(params, x, u, dt, "rk4", 10)
            return x, x

        return jnp.concatenate([x0[None], jax.lax.scan(one, x0, actions)[1]])

    return run(jnp.asarray(x0, jnp.float32), actions), actions


def test_acrobot_link_two_and_damping_identified():
    """Link 1 known; link 2's mass, centre of mass and inertia, and both joints' damping."""
    true = ph.AcrobotParams(damping1=0.05, damping2=0.05)
    actions = excitation.random_steps(
        jax.random.PRNGKey(1), 400, 1, min_hold=5, max_hold=25, amplitude=0.5
    )
    xs, us = _simulate(true, DT, actions, [0.2, 0.0, 0.0, 0.0])
    free = ("mass2", "com2", "inertia2", "damping1", "damping2")
    guess = true._replace(mass2=1.3, com2=0.4, inertia2=0.12, damping1=0.1, damping2=0.02)
    res = sysid.identify(STEP2, (xs, us), guess, free)
    assert res.converged and res.warnings == ()
    assert_within_bias_bound(STEP2, (xs, us), res, true)


def test_unidentifiable_sums_are_not_reported_as_products():
    """A physical pendulum depends on mass, length and inertia only through m l and
    I + m l^2: a local null direction, not a scaling symmetry, so no product is reported."""
    true = PENDULUM._replace(inertia=0.02)
    xs, us = _simulate(true, DT, excitation.random_steps(jax.random.PRNGKey(2), 200, 1), [0.1, 0])
    with pytest.warns(sysid.SysIdWarning):
        res = sysid.identify(STEP, (xs, us), true._replace(mass=1.2), ("mass", "length", "inertia"))
    assert any("not simple products" in msg for msg in res.warnings)
    assert res.identifiable == () and res.null_directions.shape == (1, 3)
    assert any("only 2 independent combination(s)" in msg for msg in res.warnings)
    assert np.all(np.isinf(res.std_errors))


def test_excitation_signals():
    key = jax.random.PRNGKey(0)
    steps = np.asarray(excitation.random_steps(key, 300, 2, min_hold=5, max_hold=10))
    assert steps.shape == (300, 2) and np.all(np.abs(steps) <= 1)
    changes = np.flatnonzero(np.diff(steps[:, 0]) != 0)
    holds = np.diff(changes)
    assert holds.min() >= 5 and holds.max() <= 10
    assert not np.allclose(steps[:, 0], steps[:, 1])  # independent per action dimension

    ch = np.asarray(excitation.chirp(key, 400, 1, dt=0.05, f0=0.2, f1=2.0, amplitude=0.8))
    assert ch.shape == (400, 1) and np.max(np.abs(ch)) <= 0.8 + 1e-6
    crossings = np.flatnonzero(np.diff(np.sign(ch[:, 0])) != 0)
    first, last = np.diff(crossings[:3]).mean(), np.diff(crossings[-3:]).mean()
    assert last < first / 4  # the frequency sweeps up (0.2 Hz -> 2 Hz)
    exp = np.asarray(excitation.chirp(key, 100, 1, sweep="exponential"))
    assert np.all(np.abs(exp) <= 1)

    order = 7
    bits = np.asarray(excitation.prbs(key, 2 * 127, 1, order=order))[:, 0]
    assert set(np.unique(bits)) == {-1.0, 1.0}
    assert np.array_equal(bits[:127], bits[127:])  # period 2^7 - 1 ...
    assert not any(np.array_equal(bits[:60], bits[p : p + 60]) for p in range(1, 127))  # ... only
    assert (bits[:127] > 0).sum() == 64  # a maximal-length sequence has 2^(n-1) ones
    held = np.asarray(excitation.prbs(key, 30, 2, hold=3))
    assert held.shape == (30, 2) and np.all(held[0::3] == held[1::3])


def test_datasets_and_levenberg_marquardt():
    xs = np.arange(11.0)[:, None] * np.ones((1, 2))
    us = np.arange(10.0)[:, None]
    ds = sysid.make_dataset(xs, us, horizon=3, stride=2)
    assert ds.x0.shape == (4, 2) and ds.us.shape == (4, 3, 1) and ds.targets.shape == (4, 3, 2)
    np.testing.assert_array_equal(ds.x0[:, 0], [0, 2, 4, 6])
    np.testing.assert_array_equal(ds.targets[1, :, 0], [3, 4, 5])
    np.testing.assert_array_equal(ds.us[1, :, 0], [2, 3, 4])
    batched = sysid.make_dataset(np.stack([xs, xs]), np.stack([us, us]), horizon=1)
    assert batched.x0.shape == (20, 2)  # windows never cross trajectories
    with pytest.raises(ValueError, match="positive"):
        sysid.identify(STEP, (xs, us), PENDULUM._replace(mass=0.0), ("mass",))

    # LM on a curve fit, y = a exp(-b t), from a poor start.
    with jax.enable_x64(True):
        t = jnp.linspace(0, 3, 30)
        y = 2.0 * jnp.exp(-1.3 * t)
        p, r, jac, cost, iters, converged = sysid.levenberg_marquardt(
            lambda p: p[0] * jnp.exp(-p[1] * t) - y, jnp.array([0.5, 0.1])
        )
        np.testing.assert_allclose(p, [2.0, 1.3], rtol=1e-8)
        assert bool(converged) and int(iters) < 50 and jac.shape == (30, 2)
