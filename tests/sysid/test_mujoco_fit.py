"""MuJoCo parameters by CEM: on a cart-pole whose truth we set, the derivative-free fit of
``mbrax.sysid.mujoco_fit`` recovers the body masses and joint dampings (and the gear, when a
mass is known instead) to well within 5% from a guess 40-60% off."""

import mujoco
import numpy as np
import pytest

from mbrax.sysid import mujoco_fit as mf

TRUTH = {
    ("body_mass", "pole"): 0.3,  # kg
    ("body_mass", "cart"): 1.0,  # kg
    ("dof_damping", "hinge"): 0.05,  # N m s / rad
    ("dof_damping", "slider"): 0.2,  # N s / m
}
GEAR = ("actuator_gear", "slide")  # 10 N per unit control: known in the main fit
# 40-60% off: +50%, -50%, +60%, -45%
GUESS = dict(zip(TRUTH, (0.45, 0.5, 0.08, 0.11), strict=True))
ITERATIONS = 30  # the default 20 leaves the weakly excited slider damping at up to ~4%


def experiments(model, n=3, steps=100, seed=0):
    """``n`` recordings of ``steps`` x 0.01 s under random steps (a level in [-1, 1] held
    for 0.1 s), each from a random state with the pole hanging (theta near pi). Starting it
    near upright identifies as well without noise, but then the open-loop re-simulation
    amplifies any error in the recorded initial state (about e^5 in 1 s)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        controls = np.repeat(rng.uniform(-1.0, 1.0, steps // 10 + 1), 10)[:steps, None]
        qpos0 = [rng.uniform(-0.2, 0.2), np.pi + rng.uniform(-0.5, 0.5)]
        out.append(mf.record(model, qpos0, rng.normal(0.0, 0.3, 2), controls))
    return out


@pytest.fixture(scope="module")
def data():
    return experiments(mf.cartpole_model(TRUTH))


@pytest.fixture(scope="module")
def fit(data):
    guess = mf.cartpole_model(GUESS)
    return mf.fit_mujoco_params(guess, list(TRUTH), data, iterations=ITERATIONS, seed=0)


def rel_errors(values, truth):
    return np.asarray(list(values)) / np.asarray(list(truth.values())) - 1.0


def test_masses_and_dampings_within_5_percent(fit):
    assert np.all(np.abs(rel_errors(GUESS.values(), TRUTH)) >= 0.4)  # the start is far off
    err = rel_errors(fit.values, TRUTH)
    assert np.all(np.abs(err) < 0.05), dict(zip(TRUTH, err, strict=True))
    assert fit.params == dict(zip(TRUTH, fit.values, strict=True))
    assert fit.spec == tuple(mf.Param(*k) for k in TRUTH)


def test_loss_history_decreases(fit):
    assert fit.loss_history.shape == fit.elite_loss_history.shape == (ITERATIONS,)
    assert fit.loss <= fit.loss_history.min()
    assert fit.loss_history[-1] < 1e-4 * fit.loss_history[0]
    assert np.all(np.diff(fit.elite_loss_history[::5]) < 0)  # falls steadily, not just once
    assert fit.std.shape == (4,) and np.all(fit.std < 0.05)  # the elites have contracted
    assert np.all(fit.std_history[-1] < fit.std_history[0])
    np.testing.assert_allclose(fit.mean_history[0], list(GUESS.values()))


def test_gear_with_cart_mass_known(data):
    """Scaling all masses, dampings and the gear together changes nothing (next test): with
    the cart mass known instead, the gear is identified with the rest."""
    spec = [("body_mass", "pole"), ("dof_damping", "hinge"), ("dof_damping", "slider"), GEAR]
    truth = {k: TRUTH[k] for k in spec[:3]} | {GEAR: 10.0}
    guess = mf.cartpole_model(dict(zip(spec, (0.45, 0.08, 0.11, 6.0), strict=True)))
    result = mf.fit_mujoco_params(guess, spec, data, iterations=ITERATIONS, seed=1)
    err = rel_errors(result.values, truth)
    assert np.all(np.abs(err) < 0.05), dict(zip(spec, err, strict=True))


def test_gear_and_masses_are_not_jointly_identifiable(data):
    """Every mass, damping and the gear twice as large: the very same motion."""
    doubled = {k: 2.0 * v for k, v in TRUTH.items()} | {GEAR: 20.0}
    for traj in data:
        qpos0, qvel0 = traj.states[0, :2], traj.states[0, 2:]
        states = mf.simulate(mf.cartpole_model(), doubled, qpos0, qvel0, traj.controls)
        np.testing.assert_allclose(states, traj.states, rtol=1e-9, atol=1e-9)


def test_simulate_is_mj_step_and_leaves_the_model_alone(data):
    model = mf.cartpole_model()
    before = (model.body_mass.copy(), model.body_inertia.copy(), model.dof_damping.copy())
    traj = data[0]
    states = mf.simulate(model, TRUTH, traj.states[0, :2], traj.states[0, 2:], traj.controls)
    assert states.shape == (101, 4)
    np.testing.assert_array_equal(states, traj.states)
    for a, b in zip(before, (model.body_mass, model.body_inertia, model.dof_damping), strict=True):
        np.testing.assert_array_equal(a, b)

    truth = mf.cartpole_model(TRUTH)  # the same by hand
    d = mujoco.MjData(truth)
    d.qpos[:], d.qvel[:] = traj.states[0, :2], traj.states[0, 2:]
    for t, u in enumerate(traj.controls):
        d.ctrl[:] = u
        mujoco.mj_step(truth, d)
        np.testing.assert_allclose(np.r_[d.qpos, d.qvel], traj.states[t + 1], rtol=0, atol=1e-12)
    # a mass change rescales the body's inertia with it (a uniform change of density)
    np.testing.assert_allclose(truth.body_inertia[2], model.body_inertia[2], rtol=1e-12)
    heavier = mf.with_values(model, {("body_mass", "pole"): 0.6})
    np.testing.assert_allclose(heavier.body_inertia[2], 2.0 * model.body_inertia[2], rtol=1e-12)


def test_bad_inputs_raise(data):
    model = mf.cartpole_model()
    states, controls = data[0]
    with pytest.raises(ValueError, match=r"101 states need 100 controls.*got 99"):
        mf.fit_mujoco_params(model, list(TRUTH), [(states, controls[:-1])], iterations=1)
    with pytest.raises(ValueError, match=r"controls must have shape \[T, nu\]"):
        mf.simulate(model, None, [0.0, 0.0], [0.0, 0.0], np.zeros((10, 2)))
    with pytest.raises(ValueError, match="nq = 2, nv = 2"):
        mf.simulate(model, None, [0.0], [0.0, 0.0], np.zeros((10, 1)))
    with pytest.raises(ValueError, match="no body named 'wheel'"):
        mf.fit_mujoco_params(model, [("body_mass", "wheel")], data, iterations=1)
    with pytest.raises(ValueError, match="unsupported field"):
        mf.resolve_spec(model, [("geom_rgba", "pole")])
    with pytest.raises(ValueError, match="bounds"):
        mf.fit_mujoco_params(model, list(TRUTH)[:1], data, iterations=1, bounds=[(1.0, 0.5)])


def test_deterministic_given_the_seed(data):
    kw = dict(population=16, elites=4, iterations=3, seed=3)
    a = mf.fit_mujoco_params(mf.cartpole_model(GUESS), list(TRUTH), data, **kw)
    b = mf.fit_mujoco_params(mf.cartpole_model(GUESS), list(TRUTH), data, **kw)
    np.testing.assert_array_equal(a.values, b.values)
    np.testing.assert_array_equal(a.loss_history, b.loss_history)
