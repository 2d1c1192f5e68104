"""Pendulum swing-up, pure JAX, in the style of the cart-pole task.

A point mass m on a massless rod of length l with viscous damping b, theta = 0 hanging down:

    theta'' = (u - b omega - m g l sin theta) / (m l^2),   u = MAX_TORQUE * a,  a in [-1, 1].

The torque limit is below m g l, so the pendulum has to be pumped up. Observation
[sin theta, cos theta, omega]; reward exp(-|tip - (0, l)|^2 / l^2) - 0.01 a^2 with
tip = (l sin theta, -l cos theta).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mbrax.tasks.base import Measurement, Task, make_task, rk4
from mbrax.types import TaskSpec

MASS = 1.0
LENGTH = 1.0
DAMPING = 0.05
GRAVITY = 9.81
MAX_TORQUE = 3.0


def pendulum_derivative(x, a):
    th, w = x[0], x[1]
    u = MAX_TORQUE * a[0]
    w_dot = (u - DAMPING * w - MASS * GRAVITY * LENGTH * jnp.sin(th)) / (MASS * LENGTH**2)
    return jnp.stack([w, w_dot])


def pendulum_observe(x):
    return jnp.stack([jnp.sin(x[0]), jnp.cos(x[0]), x[1]])


def pendulum_state(obs):
    """The physical state [theta, omega] of an observation (theta in (-pi, pi])."""
    return jnp.stack([jnp.arctan2(obs[0], obs[1]), obs[2]])


# what an encoder reads: the angle in [-pi, pi)
PENDULUM_POSITIONS = Measurement(
    lambda x: jnp.mod(x[:1] + jnp.pi, 2.0 * jnp.pi) - jnp.pi, angles=(0,)
)


def pendulum_reward(obs, action, next_obs):
    del obs
    tip = LENGTH * jnp.stack([next_obs[0], -next_obs[1]])
    d2 = jnp.sum((tip - jnp.array([0.0, LENGTH])) ** 2)
    return jnp.exp(-d2 / LENGTH**2) - 0.01 * jnp.sum(action**2)


def pendulum_ilqr_cost(x, u, weights):
    """iLQR's quadratic cost on [theta, omega], the angle measured from upright (pi)."""
    th, w = x[0], x[1]
    return (weights["angle"] * (th - jnp.pi) ** 2 + weights["velocity"] * w**2
            + weights["action"] * u[0] ** 2)  # fmt: skip


def _velocity_noise(x):
    """Heteroskedastic process noise: on the velocities only, growing with the angular speed."""
    return jnp.array([0.0, 1.0]) * jnp.abs(x[1])


def pendulum_swingup(
    *,
    dt: float = 0.05,
    episode_len: int = 200,
    process_noise: float = 0.0,
    obs_noise: float = 0.0,
    heteroskedastic: bool = False,
    init_noise: float = 0.02,
    substeps: int = 2,
) -> Task:
    """The pendulum swing-up task: start hanging down at rest (small noise), swing up, balance."""
    spec = TaskSpec("pendulum-swingup", 3, 1, (-1.0,), (1.0,), episode_len, dt)

    def dynamics(x, a):
        return rk4(pendulum_derivative, x, a, dt, substeps)

    def sample_initial(key):
        return init_noise * jax.random.normal(key, (2,), jnp.float32)

    return make_task(
        spec=spec,
        dynamics=dynamics,
        observe=pendulum_observe,
        state_from_obs=pendulum_state,
        system="pendulum",
        free_params=("mass", "length", "damping"),
        sample_initial=sample_initial,
        reward=pendulum_reward,
        terminated=lambda next_obs: jnp.zeros((), bool),
        process_noise=process_noise,
        obs_noise=obs_noise,
        noise_scale=_velocity_noise if heteroskedastic else None,
        ilqr_cost=pendulum_ilqr_cost,
        angles=(0,),
        positions=PENDULUM_POSITIONS,
        prior=((0.0,) * 2, (init_noise,) * 2),
    )
