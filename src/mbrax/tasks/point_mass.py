"""The 1-D point mass: a double integrator to bring to rest at the origin, a linear-quadratic
problem whose clipped LQR controller is a reference for learned policies.

State x = [p, v] (m, m/s); the action a in [-1, 1] is the acceleration in m/s^2, integrated
exactly over dt (``p' = p + dt v + dt^2 a / 2``, ``v' = v + dt a``). The reward is the negated
LQR stage cost on the state before the step and the action,
``-(POS_WEIGHT p^2 + VEL_WEIGHT v^2 + ACT_WEIGHT a^2)``, i.e. ``-(x'Q x + a'R a)`` with
``Q = diag(POS_WEIGHT, VEL_WEIGHT)`` and ``R = ACT_WEIGHT``. Start uniform in
``|p| <= START_POS``, ``|v| <= START_VEL``; no termination, a fixed episode length.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mbrax.tasks.base import Task, make_task
from mbrax.types import TaskSpec

MAX_ACCEL = 1.0
POS_WEIGHT = 1.0
VEL_WEIGHT = 0.1
ACT_WEIGHT = 0.01
START_POS = 1.0
START_VEL = 0.5


def point_mass_reward(obs, action, next_obs):
    """``-(x'Q x + a'R a)`` on the state before the step (``next_obs`` unused)."""
    del next_obs
    return -(POS_WEIGHT * obs[0] ** 2 + VEL_WEIGHT * obs[1] ** 2 + ACT_WEIGHT * action[0] ** 2)


def point_mass(
    *,
    dt: float = 0.1,
    episode_len: int = 50,
    process_noise: float = 0.0,
    obs_noise: float = 0.0,
    heteroskedastic: bool = False,
) -> Task:
    """The 1-D point mass (see the module docstring); ``heteroskedastic`` scales the process
    noise on the velocity by the speed."""
    spec = TaskSpec("point-mass", 2, 1, (-1.0,), (1.0,), episode_len, dt)

    def dynamics(x, a):
        acc = MAX_ACCEL * a[0]
        return jnp.stack([x[0] + dt * x[1] + 0.5 * dt**2 * acc, x[1] + dt * acc])

    def sample_initial(key):
        bound = jnp.array([START_POS, START_VEL], jnp.float32)
        return jax.random.uniform(key, (2,), jnp.float32, -bound, bound)

    return make_task(
        spec=spec,
        dynamics=dynamics,
        observe=lambda x: x,
        sample_initial=sample_initial,
        reward=point_mass_reward,
        terminated=lambda next_obs: jnp.zeros((), bool),
        process_noise=process_noise,
        obs_noise=obs_noise,
        noise_scale=(lambda x: jnp.array([0.0, 1.0]) * jnp.abs(x[1])) if heteroskedastic else None,
        state_from_obs=lambda obs: obs,
    )
