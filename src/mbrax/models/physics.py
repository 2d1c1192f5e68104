"""Physical models with parameters: manipulator-equation dynamics in JAX.

Each system is written in the manipulator form

    H(q) q'' + C(q, q') q' + g(q) = B tau - b q' - f_c tanh(q' / eps)

with H the mass matrix, C q' the Coriolis and centrifugal terms, g the gravity torques, B the
input matrix and viscous (b) and smoothed Coulomb (f_c) friction on each joint. The physical
parameters of a system are a NamedTuple of positive scalars (masses, lengths, inertias,
friction, gravity and the actuator gear); the state is x = [q, q'] and the control is the
task's normalised action a in [-1, 1], which the gear turns into a force: tau = gear * a.

Systems (angles are zero hanging down, as in :mod:`mbrax.tasks`):

* pendulum: q = [theta]; a point mass (plus an optional inertia about the centre of mass) at
  distance ``length`` from the pivot; defaults are the pendulum task's true values.
* cart-pole: q = [p, theta]; a cart with a uniform rod of length ``pole_length`` pivoting on
  it; defaults are the cart-pole task's true values.
* acrobot: q = [theta1, theta2] (theta2 relative to link 1); the standard two-link (Spong)
  arm with the torque on the second joint. No acrobot task exists yet; the defaults are
  uniform 1 kg, 1 m links.

The generic functions :func:`continuous_dynamics`, :func:`derivative`, :func:`step` and
:func:`energy` dispatch on the type of the params NamedTuple; the per-system functions
(``pendulum_dynamics`` ...) are there too. Parameters stay positive by construction when
optimised in log space: :func:`to_log` / :func:`from_log` (theta = exp(phi)). The model state
is always [q, q']; :func:`from_task_state` / :func:`to_task_state` convert from and to the
tasks' layouts (the cart-pole task keeps [p, v, theta, omega]).

Integrators (``integrator=``): ``"rk4"`` (classical Runge-Kutta, the action held) and
``"semi_implicit_euler"`` (symplectic Euler: velocity first, then position with the new
velocity); ``substeps`` splits ``dt``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from mbrax.tasks import cartpole as _cartpole
from mbrax.tasks import pendulum as _pendulum
from mbrax.tasks.base import rk4
from mbrax.types import Array

COULOMB_EPS = 1e-2  # velocity scale (rad/s or m/s) of the tanh-smoothed Coulomb friction

INTEGRATORS = ("rk4", "semi_implicit_euler")


# ---------------------------------------------------------------------------------------------
# Parameters


class PendulumParams(NamedTuple):
    """Pendulum: point mass ``mass`` at ``length`` from the pivot, ``inertia`` about its COM."""

    mass: float = _pendulum.MASS  # kg
    length: float = _pendulum.LENGTH  # m, pivot to centre of mass
    inertia: float = 0.0  # kg m^2 about the centre of mass (0: point mass on a massless rod)
    damping: float = _pendulum.DAMPING  # N m s / rad, viscous
    coulomb: float = 0.0  # N m, Coulomb friction
    gravity: float = _pendulum.GRAVITY  # m / s^2
    gear: float = _pendulum.MAX_TORQUE  # N m per unit action


class CartPoleParams(NamedTuple):
    """Cart-pole: a cart and a uniform rod of length ``pole_length`` pivoting on it."""

    cart_mass: float = _cartpole.CART_MASS  # kg
    pole_mass: float = _cartpole.POLE_MASS  # kg
    pole_length: float = _cartpole.POLE_LENGTH  # m, full length of the uniform rod
    cart_friction: float = _cartpole.FRICTION  # N s / m, viscous, on the cart
    cart_coulomb: float = 0.0  # N, Coulomb friction on the cart
    pole_damping: float = 0.0  # N m s / rad, viscous, at the pivot
    gravity: float = _cartpole.GRAVITY  # m / s^2
    gear: float = _cartpole.MAX_FORCE  # N per unit action


class AcrobotParams(NamedTuple):
    """Acrobot (Spong two-link arm), torque on joint 2; link 2's angle is relative to link 1.

    ``com1``/``com2`` are the distances from each joint to its link's centre of mass,
    ``inertia1``/``inertia2`` the moments of inertia about the centres of mass. The length of
    link 2 does not enter the dynamics (only its centre of mass does); it is kept for the tip.
    """

    mass1: float = 1.0  # kg
    mass2: float = 1.0  # kg
    length1: float = 1.0  # m
    length2: float = 1.0  # m
    com1: float = 0.5  # m
    com2: float = 0.5  # m
    inertia1: float = 1.0 / 12.0  # kg m^2 (uniform rod: m l^2 / 12)
    inertia2: float = 1.0 / 12.0  # kg m^2
    damping1: float = 0.0  # N m s / rad
    damping2: float = 0.0  # N m s / rad
    coulomb1: float = 0.0  # N m
    coulomb2: float = 0.0  # N m
    gravity: float = 9.81  # m / s^2
    gear: float = 5.0  # N m per unit action, on joint 2


def to_log(params: NamedTuple) -> NamedTuple:
    """Log-parameters phi = log(theta) (same NamedTuple type); zero entries become -inf."""
    return jax.tree.map(lambda v: jnp.log(jnp.asarray(v)), params)


def from_log(phi: NamedTuple) -> NamedTuple:
    """Physical parameters theta = exp(phi): positive for any real phi."""
    return jax.tree.map(lambda v: jnp.exp(jnp.asarray(v)), phi)


def action_to_force(params: NamedTuple, action: Array) -> Array:
    """The actuator force/torque tau = gear * a for the normalised action a[1] in [-1, 1]."""
    return params.gear * action


def force_to_action(params: NamedTuple, tau: Array) -> Array:
    """The normalised action a = tau / gear (not clipped) that asks for force/torque tau."""
    return tau / params.gear


def _friction(viscous, coulomb, qd):
    return viscous * qd + coulomb * jnp.tanh(qd / COULOMB_EPS)


# ---------------------------------------------------------------------------------------------
# Pendulum


def pendulum_terms(p: PendulumParams, q: Array, qd: Array):
    """(H [1, 1], C q' [1], g [1], B [1, 1]) of the pendulum."""
    h = jnp.reshape(p.inertia + p.mass * p.length**2, (1, 1))
    cqd = jnp.zeros((1,), jnp.result_type(qd))
    grav = jnp.reshape(p.mass * p.gravity * p.length * jnp.sin(q[0]), (1,))
    b = jnp.ones((1, 1), jnp.result_type(qd))
    return h, cqd, grav, b


def pendulum_dynamics(p: PendulumParams, q: Array, qd: Array, tau: Array) -> Array:
    """q''[1] for the torque tau[1] (N m) at the pivot."""
    h, cqd, grav, b = pendulum_terms(p, q, qd)
    rhs = b @ tau - cqd - grav - _friction(p.damping, p.coulomb, qd)
    return rhs / h[0, 0]


def pendulum_energy(p: PendulumParams, x: Array) -> Array:
    th, w = x[0], x[1]
    return 0.5 * (p.inertia + p.mass * p.length**2) * w**2 - p.mass * p.gravity * p.length * (
        jnp.cos(th)
    )


# ---------------------------------------------------------------------------------------------
# Cart-pole


def cartpole_terms(p: CartPoleParams, q: Array, qd: Array):
    """(H [2, 2], C q' [2], g [2], B [2, 1]) of the cart-pole, q = [p, theta]."""
    th, w = q[1], qd[1]
    s, c = jnp.sin(th), jnp.cos(th)
    m, lc = p.pole_mass, 0.5 * p.pole_length
    i_pivot = m * p.pole_length**2 / 3.0  # uniform rod about its end: m l^2 / 12 + m (l/2)^2
    h = jnp.stack(
        [jnp.stack([p.cart_mass + m, m * lc * c]), jnp.stack([m * lc * c, i_pivot])], axis=0
    )
    cqd = jnp.stack([-m * lc * s * w**2, jnp.zeros_like(w)])
    grav = jnp.stack([jnp.zeros_like(th), m * p.gravity * lc * s])
    b = jnp.array([[1.0], [0.0]], jnp.result_type(qd))
    return h, cqd, grav, b


def cartpole_dynamics(p: CartPoleParams, q: Array, qd: Array, tau: Array) -> Array:
    """q''[2] for the horizontal force tau[1] (N) on the cart."""
    h, cqd, grav, b = cartpole_terms(p, q, qd)
    fric = jnp.stack(
        [
            _friction(p.cart_friction, p.cart_coulomb, qd[0]),
            _friction(p.pole_damping, 0.0, qd[1]),
        ]
    )
    rhs = b @ tau - cqd - grav - fric
    return _solve2(h, rhs)


def cartpole_energy(p: CartPoleParams, x: Array) -> Array:
    v, th, w = x[2], x[1], x[3]
    m, ln = p.pole_mass, p.pole_length
    kinetic = 0.5 * (p.cart_mass + m) * v**2 + 0.5 * m * ln * v * w * jnp.cos(th)
    kinetic = kinetic + m * ln**2 * w**2 / 6.0
    return kinetic - 0.5 * m * p.gravity * ln * jnp.cos(th)


# ---------------------------------------------------------------------------------------------
# Acrobot


def acrobot_terms(p: AcrobotParams, q: Array, qd: Array):
    """(H [2, 2], C q' [2], g [2], B [2, 1]) of the acrobot, q = [theta1, theta2]."""
    q1, q2 = q[0], q[1]
    w1, w2 = qd[0], qd[1]
    m1, m2, l1, lc1, lc2 = p.mass1, p.mass2, p.length1, p.com1, p.com2
    c2, s2 = jnp.cos(q2), jnp.sin(q2)
    h22 = p.inertia2 + m2 * lc2**2
    h12 = h22 + m2 * l1 * lc2 * c2
    h11 = p.inertia1 + m1 * lc1**2 + p.inertia2 + m2 * (l1**2 + lc2**2 + 2.0 * l1 * lc2 * c2)
    h = jnp.stack([jnp.stack([h11, h12]), jnp.stack([h12, h22])], axis=0)
    k = m2 * l1 * lc2 * s2
    cqd = jnp.stack([-k * (2.0 * w1 * w2 + w2**2), k * w1**2])
    s1, s12 = jnp.sin(q1), jnp.sin(q1 + q2)
    g1 = (m1 * lc1 + m2 * l1) * p.gravity * s1 + m2 * lc2 * p.gravity * s12
    g2 = m2 * lc2 * p.gravity * s12
    grav = jnp.stack([g1, g2])
    b = jnp.array([[0.0], [1.0]], jnp.result_type(qd))
    return h, cqd, grav, b


def acrobot_dynamics(p: AcrobotParams, q: Array, qd: Array, tau: Array) -> Array:
    """q''[2] for the torque tau[1] (N m) on the second joint."""
    h, cqd, grav, b = acrobot_terms(p, q, qd)
    fric = jnp.stack(
        [_friction(p.damping1, p.coulomb1, qd[0]), _friction(p.damping2, p.coulomb2, qd[1])]
    )
    rhs = b @ tau - cqd - grav - fric
    return _solve2(h, rhs)


def acrobot_energy(p: AcrobotParams, x: Array) -> Array:
    q1, q2, w1, w2 = x[0], x[1], x[2], x[3]
    h, _, _, _ = acrobot_terms(p, x[:2], x[2:])
    qd = jnp.stack([w1, w2])
    kinetic = 0.5 * qd @ h @ qd
    y1 = -p.com1 * jnp.cos(q1)
    y2 = -p.length1 * jnp.cos(q1) - p.com2 * jnp.cos(q1 + q2)
    return kinetic + p.gravity * (p.mass1 * y1 + p.mass2 * y2)


def _solve2(h: Array, rhs: Array) -> Array:
    """Solve the 2x2 system h z = rhs in closed form (cheap under jacfwd and vmap)."""
    det = h[0, 0] * h[1, 1] - h[0, 1] * h[1, 0]
    z0 = (h[1, 1] * rhs[0] - h[0, 1] * rhs[1]) / det
    z1 = (h[0, 0] * rhs[1] - h[1, 0] * rhs[0]) / det
    return jnp.stack([z0, z1])


# ---------------------------------------------------------------------------------------------
# Generic interface


class System(NamedTuple):
    """What the generic functions need to know about one system."""

    name: str
    nq: int
    dynamics: Callable  # (params, q, qd, tau) -> qdd
    terms: Callable  # (params, q, qd) -> (H, C qd, g, B)
    energy: Callable  # (params, x) -> mechanical energy (J)
    task_order: tuple[int, ...]  # model x = task x[task_order] (the tasks' state layouts)


SYSTEMS: dict[type, System] = {
    PendulumParams: System(
        "pendulum", 1, pendulum_dynamics, pendulum_terms, pendulum_energy, (0, 1)
    ),
    CartPoleParams: System(
        "cartpole", 2, cartpole_dynamics, cartpole_terms, cartpole_energy, (0, 2, 1, 3)
    ),
    AcrobotParams: System(
        "acrobot", 2, acrobot_dynamics, acrobot_terms, acrobot_energy, (0, 1, 2, 3)
    ),
}


def system_of(params: NamedTuple) -> System:
    try:
        return SYSTEMS[type(params)]
    except KeyError:
        raise TypeError(
            f"no physical system for parameters of type {type(params).__name__}; "
            f"known: {', '.join(t.__name__ for t in SYSTEMS)}"
        ) from None


def continuous_dynamics(params: NamedTuple, q: Array, qd: Array, tau: Array) -> Array:
    """q'' from the manipulator equation for the generalised actuator force tau[1]."""
    return system_of(params).dynamics(params, q, qd, tau)


def derivative(params: NamedTuple, x: Array, action: Array) -> Array:
    """dx/dt for the state x = [q, q'] under the normalised action a[1] (tau = gear * a)."""
    nq = system_of(params).nq
    q, qd = x[:nq], x[nq:]
    qdd = continuous_dynamics(params, q, qd, action_to_force(params, action))
    return jnp.concatenate([qd, qdd])


def step(
    params: NamedTuple,
    x: Array,
    action: Array,
    dt: float,
    integrator: str = "rk4",
    substeps: int = 1,
) -> Array:
    """The state after ``dt`` under the normalised action a[1], held over the step."""
    if integrator not in INTEGRATORS:
        raise ValueError(f"unknown integrator '{integrator}'; choose one of {INTEGRATORS}")
    nq = system_of(params).nq
    h = dt / substeps
    f = lambda x: derivative(params, x, action)

    def semi_implicit_euler(x, _):
        qd = x[nq:] + h * f(x)[nq:]
        return jnp.concatenate([x[:nq] + h * qd, qd]), None

    if integrator == "rk4":
        # the stages rolled: identification differentiates through it, and compiles faster
        return rk4(lambda x, a: derivative(params, x, a), x, action, dt, substeps,
                   unroll_stages=False)  # fmt: skip
    if substeps == 1:
        return semi_implicit_euler(x, None)[0]
    x, _ = jax.lax.scan(semi_implicit_euler, x, None, length=substeps)
    return x


def energy(params: NamedTuple, x: Array) -> Array:
    """Mechanical (kinetic + potential) energy of the state x = [q, q']."""
    return system_of(params).energy(params, x)


def from_task_state(params: NamedTuple, x_task: Array) -> Array:
    """The model state [q, q'] from a task's physical state (any leading axes).

    The cart-pole task stores [p, v, theta, omega]; the model uses [p, theta, v, omega].
    """
    return jnp.asarray(x_task)[..., jnp.asarray(system_of(params).task_order)]


def to_task_state(params: NamedTuple, x: Array) -> Array:
    """The task's physical state layout from the model state [q, q'] (inverse of the above)."""
    order = system_of(params).task_order
    inverse = [order.index(i) for i in range(len(order))]
    return jnp.asarray(x)[..., jnp.asarray(inverse)]


def make_step(
    dt: float, integrator: str = "rk4", substeps: int = 1
) -> Callable[[NamedTuple, Array, Array], Array]:
    """``step_fn(params, x, a) -> x'`` with the integrator fixed (what identification wants)."""
    return lambda params, x, action: step(params, x, action, dt, integrator, substeps)


__all__ = [
    "INTEGRATORS",
    "SYSTEMS",
    "AcrobotParams",
    "CartPoleParams",
    "PendulumParams",
    "System",
    "acrobot_dynamics",
    "acrobot_energy",
    "acrobot_terms",
    "action_to_force",
    "cartpole_dynamics",
    "cartpole_energy",
    "cartpole_terms",
    "continuous_dynamics",
    "derivative",
    "energy",
    "force_to_action",
    "from_log",
    "from_task_state",
    "make_step",
    "pendulum_dynamics",
    "pendulum_energy",
    "pendulum_terms",
    "step",
    "system_of",
    "to_log",
    "to_task_state",
]
