"""Manipulator-form physical models: they match the task simulators, obey the Euler-Lagrange
equations and the energy balance, and keep their parameters positive."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbrax import tasks
from mbrax.models import physics as ph
from mbrax.tasks import cartpole as task_cartpole
from mbrax.tasks import pendulum as task_pendulum


@pytest.fixture(autouse=True)
def x64():
    with jax.enable_x64(True):
        yield


def random_states(key, n, scale):
    k1, k2 = jax.random.split(key)
    xs = jax.random.normal(k1, (n, len(scale))) * jnp.asarray(scale)
    us = jax.random.uniform(k2, (n, 1), minval=-1.0, maxval=1.0)
    return xs, us


CASES = [
    # params, task factory, task derivative, task substeps, state scales (task layout)
    (ph.CartPoleParams(), tasks.cartpole_swingup, task_cartpole.cartpole_derivative, 4,
     [1.0, 2.0, 3.0, 3.0]),
    (ph.PendulumParams(), tasks.pendulum_swingup, task_pendulum.pendulum_derivative, 2,
     [3.0, 6.0]),
]  # fmt: skip


@pytest.mark.parametrize("params, factory, task_deriv, substeps, scale", CASES)
def test_matches_task_simulator_at_true_parameters(params, factory, task_deriv, substeps, scale):
    task = factory()
    xs, us = random_states(jax.random.PRNGKey(0), 256, scale)

    def model_deriv(x, u):
        return ph.to_task_state(params, ph.derivative(params, ph.from_task_state(params, x), u))

    def model_step(x, u, n_sub):
        x_m = ph.from_task_state(params, x)
        return ph.to_task_state(params, ph.step(params, x_m, u, task.spec.dt, "rk4", n_sub))

    # The continuous dynamics agree to rounding.
    d_task = jax.jit(jax.vmap(task_deriv))(xs, us)
    d_model = jax.jit(jax.vmap(model_deriv))(xs, us)
    np.testing.assert_allclose(d_model, d_task, atol=1e-10, rtol=1e-10)
    # One step: with the task's substeps, to rounding; with one RK4 step the difference is
    # the integrator's alone (small even for these fast, wide-spread states).
    x_task = jax.jit(jax.vmap(task.dynamics))(xs, us)
    same = jax.jit(jax.vmap(lambda x, u: model_step(x, u, substeps)))(xs, us)
    np.testing.assert_allclose(same, x_task, atol=1e-10)
    one = jax.jit(jax.vmap(lambda x, u: model_step(x, u, 1)))(xs, us)
    err = np.abs(np.asarray(one - x_task))
    assert err.max() < 5e-3 and err.mean() < 1e-4
    # The task's energy function agrees with the model's (cart-pole).
    if isinstance(params, ph.CartPoleParams):
        e_model = jax.jit(jax.vmap(lambda x: ph.energy(params, ph.from_task_state(params, x))))
        e_task = jax.jit(jax.vmap(task_cartpole.cartpole_energy))
        np.testing.assert_allclose(e_model(xs), e_task(xs))


def _kinetic_potential(p, q, qd):
    """Kinetic and potential energy from the bodies' positions (independent of the model)."""
    if isinstance(p, ph.AcrobotParams):

        def bodies(q):
            d1 = jnp.stack([jnp.sin(q[0]), -jnp.cos(q[0])])
            d12 = jnp.stack([jnp.sin(q[0] + q[1]), -jnp.cos(q[0] + q[1])])
            return jnp.stack([p.com1 * d1, p.length1 * d1 + p.com2 * d12])

        angles = lambda q: jnp.stack([q[0], q[0] + q[1]])
        masses = jnp.stack([p.mass1, p.mass2])
        inertias = jnp.stack([p.inertia1, p.inertia2])
    elif isinstance(p, ph.CartPoleParams):

        def bodies(q):
            lc = 0.5 * p.pole_length
            return jnp.stack(
                [
                    jnp.stack([q[0], 0.0]),
                    jnp.stack([q[0] + lc * jnp.sin(q[1]), -lc * jnp.cos(q[1])]),
                ]
            )

        angles = lambda q: jnp.stack([0.0, q[1]])
        masses = jnp.stack([p.cart_mass, p.pole_mass])
        inertias = jnp.stack([0.0, p.pole_mass * p.pole_length**2 / 12.0])
    else:
        bodies = lambda q: (p.length * jnp.stack([jnp.sin(q[0]), -jnp.cos(q[0])]))[None]
        angles = lambda q: q
        masses = jnp.stack([p.mass])
        inertias = jnp.stack([p.inertia])
    pos, vel = jax.jvp(bodies, (q,), (qd,))
    _, ang_vel = jax.jvp(angles, (q,), (qd,))
    kinetic = 0.5 * jnp.sum(masses * jnp.sum(vel**2, -1)) + 0.5 * jnp.sum(inertias * ang_vel**2)
    potential = p.gravity * jnp.sum(masses * pos[:, 1])
    return kinetic, potential


def euler_lagrange_qdd(p, q, qd, generalised_force):
    lagrangian = lambda q, qd: (lambda t, v: t - v)(*_kinetic_potential(p, q, qd))
    h = jax.hessian(lagrangian, argnums=1)(q, qd)
    dl_dq = jax.grad(lagrangian, 0)(q, qd)
    mixed = jax.jacfwd(jax.grad(lagrangian, 1), 0)(q, qd)
    return jnp.linalg.solve(h, dl_dq - mixed @ qd + generalised_force)


PARAMS = [
    ph.AcrobotParams(mass1=1.3, mass2=0.7, length1=0.9, com1=0.4, com2=0.6, inertia1=0.1,
                     inertia2=0.05, damping1=0.1, damping2=0.2, gear=4.0),
    ph.CartPoleParams(pole_damping=0.05),
    ph.PendulumParams(inertia=0.02),
]  # fmt: skip


@pytest.mark.parametrize("params", PARAMS, ids=lambda p: type(p).__name__)
def test_manipulator_form_solves_euler_lagrange(params):
    nq = ph.system_of(params).nq
    xs, us = random_states(jax.random.PRNGKey(1), 64, [2.0] * (2 * nq))
    visc = {
        ph.AcrobotParams: lambda p: jnp.stack([p.damping1, p.damping2]),
        ph.CartPoleParams: lambda p: jnp.stack([p.cart_friction, p.pole_damping]),
        ph.PendulumParams: lambda p: jnp.stack([p.damping]),
    }[type(params)](params)

    def both(x, u):
        q, qd = x[:nq], x[nq:]
        tau = ph.action_to_force(params, u)
        _, _, _, b = ph.system_of(params).terms(params, q, qd)
        force = b @ tau - visc * qd
        return ph.continuous_dynamics(params, q, qd, tau), euler_lagrange_qdd(params, q, qd, force)

    model, reference = jax.jit(jax.vmap(both))(xs, us)
    np.testing.assert_allclose(model, reference, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("params", PARAMS, ids=lambda p: type(p).__name__)
def test_energy_balance(params):
    """dE/dt = input power - friction losses, exactly (Coulomb friction included)."""
    params = params._replace(**{f: 0.3 for f in params._fields if "coulomb" in f})
    nq = ph.system_of(params).nq
    xs, us = random_states(jax.random.PRNGKey(2), 64, [2.0] * (2 * nq))

    def balance(x, u):
        de_dt = jax.grad(lambda x: ph.energy(params, x))(x) @ ph.derivative(params, x, u)
        q, qd = x[:nq], x[nq:]
        tau = ph.action_to_force(params, u)
        _, _, _, b = ph.system_of(params).terms(params, q, qd)
        qdd_free = ph.continuous_dynamics(params, q, qd, jnp.zeros_like(tau))
        # the generalised friction force: what is left of the manipulator equation at tau = 0
        h, cqd, grav, _ = ph.system_of(params).terms(params, q, qd)
        friction = h @ qdd_free + cqd + grav
        return de_dt, qd @ (b @ tau) + qd @ friction, qd @ friction

    de_dt, power, friction_power = jax.jit(jax.vmap(balance))(xs, us)
    np.testing.assert_allclose(de_dt, power, rtol=1e-9, atol=1e-9)
    assert np.all(np.asarray(friction_power) <= 1e-12)  # friction only dissipates


def test_acrobot_conserves_energy_without_friction():
    params = ph.AcrobotParams()
    x0 = jnp.array([1.0, -0.5, 0.3, 1.2])
    e0 = ph.energy(params, x0)

    @jax.jit(static_argnums=(0, 1, 2))
    def trajectory_energy(integrator, dt, n):
        def one(x, _):
            x = ph.step(params, x, jnp.zeros(1), dt, integrator)
            return x, ph.energy(params, x)

        return jax.lax.scan(one, x0, None, length=n)[1]

    e_rk4 = trajectory_energy("rk4", 0.01, 1000)  # 10 s
    assert np.max(np.abs(np.asarray(e_rk4 - e0))) < 1e-6 * abs(float(e0)) + 1e-6
    # Semi-implicit Euler is symplectic: an O(dt) energy error that does not drift.
    e_sie = np.asarray(trajectory_energy("semi_implicit_euler", 0.002, 5000)) - float(e0)
    assert np.max(np.abs(e_sie)) < 0.02 * abs(float(e0))
    assert np.max(np.abs(e_sie[2500:])) < 2.0 * np.max(np.abs(e_sie[:2500])) + 1e-9
    # With damping the energy only decreases.
    damped = params._replace(damping1=0.05, damping2=0.05)

    @jax.jit
    def damped_energy(x0):
        def one(x, _):
            x = ph.step(damped, x, jnp.zeros(1), 0.01)
            return x, ph.energy(damped, x)

        return jax.lax.scan(one, x0, None, length=300)[1]

    e = np.asarray(damped_energy(x0))
    assert np.all(np.diff(e) <= 1e-9) and e[-1] < e[0] - 0.1


def test_integrators_agree_as_dt_shrinks():
    params = ph.AcrobotParams(damping1=0.1)
    x0, u = jnp.array([0.5, 0.2, -0.3, 0.4]), jnp.array([0.5])
    step = jax.jit(ph.step, static_argnums=(3, 4, 5))
    exact = step(params, x0, u, 0.2, "rk4", 200)
    err = [
        float(jnp.max(jnp.abs(step(params, x0, u, 0.2, "semi_implicit_euler", n) - exact)))
        for n in (20, 40)
    ]
    assert err[1] < 0.6 * err[0] and err[1] < 0.05  # first order
    assert float(jnp.max(jnp.abs(step(params, x0, u, 0.2, "rk4", 4) - exact))) < 1e-3
    with pytest.raises(ValueError, match="integrator"):
        ph.step(params, x0, u, 0.1, "euler")


def test_log_parameterisation_keeps_parameters_positive():
    rng = np.random.default_rng(3)

    @jax.jit
    def check(phi, positive):
        theta = ph.from_log(phi)
        x = jnp.zeros(2 * ph.system_of(phi).nq) + 0.1
        x_next = ph.step(theta, x, jnp.array([1.0]), 0.01)
        return theta, x_next, ph.from_log(ph.to_log(positive))

    for params in (ph.PendulumParams(), ph.CartPoleParams(), ph.AcrobotParams()):
        phi = type(params)(*(3.0 * rng.standard_normal(len(params))))  # any real phi
        positive = params._replace(**{f: 1.0 for f, v in params._asdict().items() if v == 0})
        theta, x_next, back = check(phi, positive)
        assert all(float(v) > 0 and np.isfinite(float(v)) for v in theta)
        assert np.all(np.isfinite(np.asarray(x_next)))
        np.testing.assert_allclose(np.array(back), np.array(positive), rtol=1e-12)


def test_action_force_mapping_and_state_layouts():
    p = ph.CartPoleParams()
    assert float(ph.action_to_force(p, jnp.array([0.5]))[0]) == pytest.approx(5.0)
    assert float(ph.force_to_action(ph.PendulumParams(), jnp.array([1.5]))[0]) == 0.5
    # The gear scales the input: doubling it equals doubling the action.
    x = jnp.array([0.1, 0.2, 0.3, 0.4])
    deriv = jax.jit(ph.derivative)
    np.testing.assert_allclose(
        deriv(p._replace(gear=20.0), x, jnp.array([0.3])), deriv(p, x, jnp.array([0.6]))
    )
    x_task = jnp.array([[1.0, 2.0, 3.0, 4.0]])
    np.testing.assert_array_equal(ph.from_task_state(p, x_task), [[1.0, 3.0, 2.0, 4.0]])
    np.testing.assert_array_equal(ph.to_task_state(p, ph.from_task_state(p, x_task)), x_task)
    with pytest.raises(TypeError, match="no physical system"):
        ph.step((1.0, 2.0), x, jnp.zeros(1), 0.1)
