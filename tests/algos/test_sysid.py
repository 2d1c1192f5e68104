"""System identification: Levenberg-Marquardt recovers physical parameters from the task
simulators' data, its error bars are honest, and it says when the data cannot identify them."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbrax import tasks
from mbrax.algos import sysid
from mbrax.data import excitation
from mbrax.models import physics as ph

DT = 0.05
# The identified models integrate with one RK4 step per dt for the pendulum, two for the
# cart-pole and the acrobot; the data come from the tasks' own simulators (RK4 with 2 and 4
# substeps) or, for systems without a task, from a 10-substep RK4: the identification always
# faces integrator mismatch. (A one-step RK4 cart-pole model is biased by up to ~0.6% on data
# where the pole spins at 20 rad/s.)
STEP = ph.make_step(DT, "rk4", 1)
STEP2 = ph.make_step(DT, "rk4", 2)
PENDULUM = ph.PendulumParams()
CARTPOLE = ph.CartPoleParams()
PENDULUM_FREE = ("mass", "length", "damping")  # gear (3 N m per unit action) known
CARTPOLE_FREE = ("cart_mass", "pole_mass", "pole_length", "cart_friction")  # gear known
PENDULUM_GUESS = PENDULUM._replace(mass=1.5, length=0.7, damping=0.1)
CARTPOLE_GUESS = CARTPOLE._replace(cart_mass=0.8, pole_mass=0.3, pole_length=0.8, cart_friction=0.2)


PENDULUM_TASK = tasks.pendulum_swingup()


@functools.cache
def pendulum_data(process_noise=0.0, seed=0, length=200):
    task = tasks.pendulum_swingup(process_noise=process_noise) if process_noise else PENDULUM_TASK
    actions = excitation.random_steps(jax.random.PRNGKey(seed), length, 1)
    return sysid.collect(task, jax.random.PRNGKey(seed), actions)


def relative_errors(result, true):
    return {n: abs(getattr(result.params, n) / getattr(true, n) - 1) for n in result.names}


def within_sigmas(result, true, k=3.0):
    return {
        n: abs(getattr(result.params, n) - getattr(true, n)) / se
        for n, se in zip(result.names, result.std_errors, strict=True)
        if abs(getattr(result.params, n) - getattr(true, n)) > k * se
    }


def test_noise_free_pendulum_identified_to_half_a_percent():
    xs, us = pendulum_data()
    res = sysid.identify(STEP, (xs, us), PENDULUM_GUESS, PENDULUM_FREE)
    assert res.converged and res.warnings == ()
    assert max(relative_errors(res, PENDULUM).values()) < 5e-3
    assert res.condition_number_scaled < 100
    table = sysid.format_table(res, PENDULUM)
    for name in PENDULUM_FREE:
        assert name in table
    assert "true" in table and "%" in table and "condition number" in table
    # The fixed parameters are left alone.
    assert res.params.gear == PENDULUM.gear and res.params.gravity == PENDULUM.gravity


def test_noise_free_cartpole_identified_to_half_a_percent():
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
    assert max(relative_errors(res, CARTPOLE).values()) < 5e-3


def test_noisy_data_truth_within_three_standard_errors():
    true = PENDULUM
    # Process noise (the task's option): the one-step fit is the maximum-likelihood fit.
    xs, us = pendulum_data(process_noise=0.02)
    res = sysid.identify(STEP, (xs, us), PENDULUM_GUESS, PENDULUM_FREE)
    assert res.converged
    assert within_sigmas(res, true) == {}
    assert np.all(res.log_std_errors < 0.3) and np.all(res.log_std_errors > 1e-4)
    # sigma is the per-step process noise, process_noise * sqrt(dt)
    assert np.sqrt(res.sigma2) == pytest.approx(0.02 * np.sqrt(DT), rel=0.15)
    # Observation noise on the measured states: multiple shooting (free segment starts).
    xs, us = pendulum_data()
    noisy = xs + 0.01 * jax.random.normal(jax.random.PRNGKey(5), xs.shape)
    res = sysid.identify(
        STEP, (noisy, us), PENDULUM_GUESS, PENDULUM_FREE, horizon=10, free_initial_states=True
    )
    assert res.converged and res.initial_states.shape == (20, 2)
    assert within_sigmas(res, true) == {}
    assert np.sqrt(res.sigma2) == pytest.approx(0.01, rel=0.2)


def test_multi_step_residuals():
    xs, us = pendulum_data()
    res = sysid.identify(STEP, (xs, us), PENDULUM_GUESS, PENDULUM_FREE, horizon=5)
    assert res.converged and res.n_residuals == (200 - 5 + 1) * 5 * 2
    assert max(relative_errors(res, PENDULUM).values()) < 5e-3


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
    assert max(relative_errors(res, true).values()) < 5e-3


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
