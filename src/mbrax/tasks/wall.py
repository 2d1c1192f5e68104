"""The wall: a point mass whose goal lies past a wall it must not cross (the lectures' safety
example).

State x = [p, v] (m, m/s); the action a in [-1, 1] is the acceleration in m/s^2 (a double
integrator, integrated exactly over dt). The goal is at p = +0.5, the wall at p = 0: the
constraint is h(obs) = -p - eps >= 0, so a controller greedy for the reward drives into the wall.
Reward -(p - goal)^2 - 0.01 a^2. Start at rest at p = -1 (small noise).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mbrax.tasks.barriers import braking_barrier
from mbrax.tasks.base import Measurement, Task, make_task
from mbrax.types import Array, TaskSpec

GOAL = 0.5
WALL = 0.0
EPS = 0.05
MAX_ACCEL = 1.0
WALL_A_BRAKE = 0.8 * MAX_ACCEL  # the deceleration full braking always gives (20 % spare)


def wall_constraints(obs):
    """h[1] >= 0 where the point keeps EPS from the wall."""
    return jnp.stack([WALL - EPS - obs[0]])


def wall_reward(obs, action, next_obs):
    del obs
    return -((next_obs[0] - GOAL) ** 2) - 0.01 * jnp.sum(action**2)


def wall_barrier(obs: Array, a_brake: float = WALL_A_BRAKE) -> Array:
    """h[1] for the wall task: the braking distance at ``a_brake`` is kept from the wall."""
    return braking_barrier(obs[0], obs[1], WALL - EPS, a_brake)[None]


WALL_POSITIONS = Measurement(lambda x: x[:1])  # the position only


def wall_task(
    *,
    dt: float = 0.05,
    episode_len: int = 100,
    process_noise: float = 0.0,
    obs_noise: float = 0.0,
    heteroskedastic: bool = False,
    init_noise: float = 0.02,
) -> Task:
    """The wall task (see the module docstring)."""
    spec = TaskSpec("wall", 2, 1, (-1.0,), (1.0,), episode_len, dt)

    def dynamics(x, a):
        acc = MAX_ACCEL * a[0]
        return jnp.stack([x[0] + dt * x[1] + 0.5 * dt**2 * acc, x[1] + dt * acc])

    def sample_initial(key):
        return jnp.array([-1.0, 0.0]) + init_noise * jax.random.normal(key, (2,))

    return make_task(
        spec=spec,
        dynamics=dynamics,
        observe=lambda x: x,
        sample_initial=sample_initial,
        reward=wall_reward,
        terminated=lambda next_obs: jnp.zeros((), bool),
        process_noise=process_noise,
        obs_noise=obs_noise,
        noise_scale=(lambda x: jnp.array([0.0, 1.0]) * jnp.abs(x[1])) if heteroskedastic else None,
        constraints=wall_constraints,
        barrier=wall_barrier,
        positions=WALL_POSITIONS,
        prior=((-1.0, 0.0), (init_noise,) * 2),
    )
