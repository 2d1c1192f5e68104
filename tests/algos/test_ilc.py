"""Iterative learning control: trials on the 'real' task simulators, corrections through a
model whose parameters are 30% off; the tracking error falls to a few percent of the first
trial's, while the model's own plan, run open loop, tracks far worse."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbrax import tasks
from mbrax.algos import ilc
from mbrax.models import physics as ph

DT = 0.05
T = 70  # 3.5 s
TIMES = np.arange(T + 1) * DT
STEP = ph.make_step(DT, "rk4", 1)  # the model: one RK4 step per dt (the tasks use 4 and 2)

# Cart-pole, model state [p, theta, v, omega]: the pole hangs; the cart goes out 0.5 m and
# back along a raised cosine (starting at rest, so the reference is feasible).
CARTPOLE = ph.CartPoleParams()
CARTPOLE_BIASED = CARTPOLE._replace(
    cart_mass=1.3 * CARTPOLE.cart_mass,
    pole_mass=1.3 * CARTPOLE.pole_mass,
    pole_length=1.3 * CARTPOLE.pole_length,
    cart_friction=0.7 * CARTPOLE.cart_friction,
)
CARTPOLE_MODEL = functools.partial(STEP, CARTPOLE_BIASED)  # one object: one compilation
CART_W = np.array([1.0, 0.0, 0.1, 0.0], np.float32)  # mostly the cart position
_OMEGA = 2 * np.pi / (T * DT)
CART_REF = np.zeros((T + 1, 4), np.float32)
CART_REF[:, 0] = 0.25 * (1 - np.cos(_OMEGA * TIMES))
CART_REF[:, 2] = 0.25 * _OMEGA * np.sin(_OMEGA * TIMES)
CARTPOLE_REAL = ilc.task_rollout(
    tasks.cartpole_swingup(), jnp.zeros(4), to_model=functools.partial(ph.from_task_state, CARTPOLE)
)
U0 = jnp.zeros((T, 1))


@functools.cache
def cartpole_ilc():
    return ilc.ilc(
        CARTPOLE_REAL, CARTPOLE_MODEL, CART_REF, U0, weights=CART_W, trials=10, control_cost=1e-4
    )


@functools.cache
def cartpole_model_plan():
    return ilc.plan_on_model(
        CARTPOLE_MODEL, jnp.zeros(4), CART_REF, U0, weights=CART_W, iterations=5, control_cost=1e-4
    )


def test_pinned_rollout_has_real_values_and_model_derivatives():
    model = functools.partial(STEP, ph.PendulumParams(mass=1.3, length=0.8))
    key = jax.random.PRNGKey(0)
    u = 0.5 * jax.random.normal(key, (6, 1))
    x_real = jax.random.normal(jax.random.fold_in(key, 1), (7, 2))  # any 'measured' states
    xs = ilc.pinned_rollout(model, x_real, u)
    np.testing.assert_allclose(xs, x_real[1:], atol=1e-6)
    jac = jax.jacfwd(lambda uu: ilc.pinned_rollout(model, x_real, uu))(u)[:, :, :, 0]  # [T,S,T]
    a, b = jax.vmap(jax.jacfwd(model, argnums=(0, 1)))(x_real[:-1], u)  # at the real states
    expected = np.zeros((6, 2, 6))
    for s in range(6):  # d x_{t+1} / d u_s = A_t ... A_{s+1} B_s
        m = np.asarray(b[s, :, 0])
        for t in range(s, 6):
            if t > s:
                m = np.asarray(a[t]) @ m
            expected[t, :, s] = m
    np.testing.assert_allclose(jac, expected, rtol=1e-4, atol=1e-6)


def test_cartpole_tracking_error_falls_below_a_tenth_with_a_biased_model():
    res = cartpole_ilc()
    ratios = res.errors / res.errors[0]
    assert res.errors[0] > 0.2  # the first trial (u = 0) does not move the cart: ~0.3 m RMS
    assert ratios[-1] <= 0.1 and res.errors.min() <= 0.1 * res.errors[0]
    assert ratios[5] <= 0.1  # within 6 trials already (measured: 0.0045 at trial 6)
    assert ratios[-1] <= 0.01  # measured: 2e-4 after 10 trials
    assert res.best_trial == int(np.argmin(res.losses))
    np.testing.assert_array_equal(res.u, res.us[res.best_trial])


def test_cartpole_errors_decrease_mostly_monotonically():
    res = cartpole_ilc()
    increases = int(np.sum(np.diff(res.errors) > 1e-3 * res.errors[0]))
    assert increases <= 1
    assert np.all(np.diff(np.minimum.accumulate(res.losses)) <= 0)
    assert res.accepted.sum() >= 8


def test_model_only_plan_tracks_much_worse_on_the_real_system():
    res, plan = cartpole_ilc(), cartpole_model_plan()
    assert plan.errors.min() <= 0.05 * plan.errors[0]  # the plan is good on the model...
    real_error = float(ilc.tracking_error(CARTPOLE_REAL(plan.u), CART_REF, CART_W))
    assert real_error >= 0.15 * res.errors[0]  # ...but ~25% of the untouched error for real
    assert real_error >= 10 * res.errors.min()  # measured: ~1000x ILC's final error


def test_actions_stay_within_bounds():
    res = cartpole_ilc()
    assert float(jnp.max(jnp.abs(res.us))) <= 1.0


def test_python_stepped_pendulum_with_tight_bounds():
    """A Python-stepped 'real' pendulum (numpy in, numpy out) tracks an angle reference with
    a model 30% off (mass, length up; damping down) and the torque bounds active."""
    dynamics = jax.jit(tasks.pendulum_swingup().dynamics)

    def real(u):
        x = np.zeros(2, np.float32)
        xs = [x]
        for a in np.asarray(u):
            x = np.asarray(dynamics(x, np.clip(a, -1.0, 1.0)))
            xs.append(x)
        return np.stack(xs)

    true = ph.PendulumParams()
    model = functools.partial(STEP, true._replace(mass=1.3, length=0.7, damping=0.7 * true.damping))
    theta = 0.15 * (1 - np.cos(_OMEGA * TIMES))
    x_ref = np.stack([theta, np.gradient(theta, DT)], axis=1).astype(np.float32)
    res = ilc.ilc(real, model, x_ref, U0, weights=np.array([1.0, 0.0]), trials=8, low=-0.7,
                  high=0.7, control_cost=1e-4)  # fmt: skip
    assert float(jnp.max(jnp.abs(res.us))) <= 0.7 + 1e-6
    assert np.isclose(float(jnp.max(jnp.abs(res.u))), 0.7)  # the bound binds
    assert res.errors.min() <= 0.5 * res.errors[0]


def test_gradient_method_improves_but_slower_than_gauss_newton():
    res = ilc.ilc(CARTPOLE_REAL, CARTPOLE_MODEL, CART_REF, U0, weights=CART_W, trials=6,
                  method="gradient", step_size=1e-3, control_cost=1e-4)  # fmt: skip
    assert np.all(np.diff(res.errors) < 0)
    assert res.errors[-1] <= 0.8 * res.errors[0]
    assert res.errors[-1] > cartpole_ilc().errors[5]


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="method"):
        ilc.ilc(CARTPOLE_REAL, CARTPOLE_MODEL, CART_REF, U0, method="newton")
    with pytest.raises(ValueError, match="step_size"):
        ilc.ilc(CARTPOLE_REAL, CARTPOLE_MODEL, CART_REF, U0, method="gradient")
    with pytest.raises(ValueError, match="x_ref"):
        ilc.ilc(CARTPOLE_REAL, CARTPOLE_MODEL, CART_REF[:-1], U0)
    with pytest.raises(ValueError, match="real_rollout"):
        ilc.ilc(lambda u: CART_REF[:-1], CARTPOLE_MODEL, CART_REF, U0)
