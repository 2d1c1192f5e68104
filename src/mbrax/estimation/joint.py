"""Joint state and parameter estimation: a filter on the state augmented with the free physical
parameters, online.

The augmented state is ``z = [x, phi]`` with ``x`` the task's physical state and ``phi = log
theta`` the log of its free parameters (``task.free_params``, positive by construction), the
other parameters fixed at ``base``. The process steps ``x`` through ``models.physics`` at
``theta = exp(phi)`` and keeps ``phi`` as it is, up to a random walk of std ``param_noise`` per
step (the filter's forgetting: 0 makes the parameters constants whose covariance only
shrinks); the measurement reads ``x`` alone. Any Gaussian filter of
:func:`mbrax.estimation.make_estimator` then estimates both, the EKF linearising through the
parameters too (``d x' / d phi`` by autodiff), the UKF spreading sigma points over them.
Batch identification of the same data is ``mbrax.sysid.identify`` (see
``benchmarks/estimation_joint.py``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from mbrax.estimation.acting import Q_FLOOR, task_prior
from mbrax.estimation.system import System
from mbrax.models import physics
from mbrax.models.physics_model import task_params
from mbrax.tasks.base import Task
from mbrax.types import Array


class JointSystem(NamedTuple):
    system: System  # over z = [x, log theta_free]
    free: tuple[str, ...]
    base: NamedTuple  # the parameters' values; the free ones are replaced by exp(phi)
    state_dim: int


def joint_system(task: Task, *, base: NamedTuple | None = None,
                 free: tuple[str, ...] | None = None, param_noise: float = 0.0,
                 substeps: int = 2) -> JointSystem:  # fmt: skip
    """The augmented system of a measured task (``tasks.make(..., obs='positions')``) with a
    physical model: process noise ``process_noise^2 dt + Q_FLOOR`` on ``x``, ``param_noise^2``
    on ``phi``, the measurement noise ``obs_noise^2``."""
    if task.measurement is None or not task.obs_noise > 0:
        raise ValueError("joint estimation needs a measured task with noise (obs='positions', "
                         "obs_noise > 0)")  # fmt: skip
    base = task_params(task) if base is None else base
    free = tuple(task.free_params if free is None else free)
    unknown = [f for f in free if f not in base._fields]
    if not free or unknown:
        raise ValueError(f"free parameters {unknown or '()'} not among {base._fields}")
    s = len(task.prior[0])
    step_fn = physics.make_step(task.spec.dt, "rk4", substeps)
    g = task.measurement.g

    def params_of(phi):
        return base._replace(**{f: jnp.exp(phi[i]) for i, f in enumerate(free)})

    def step(_, z, u):
        x, phi = z[:s], z[s:]
        theta = params_of(phi)
        x_next = physics.to_task_state(theta, step_fn(theta, physics.from_task_state(theta, x),
                                                      u))  # fmt: skip
        q = jnp.concatenate([jnp.full((s,), task.process_noise**2 * task.spec.dt + Q_FLOOR),
                             jnp.full((len(free),), param_noise**2 + Q_FLOOR)])  # fmt: skip
        return jnp.concatenate([x_next, phi]), jnp.diag(q).astype(z.dtype)

    R = task.obs_noise**2 * jnp.eye(len(task.measurement.g(jnp.zeros(s))), dtype=jnp.float32)
    system = System(step, lambda z: g(z[:s]), R, tuple(task.angles), task.measurement.angles)
    return JointSystem(system, free, base, s)


def joint_prior(task: Task, joint: JointSystem, guess: NamedTuple,
                log_std: float = 0.5) -> tuple[Array, Array]:  # fmt: skip
    """The prior of ``z``: the reset's over ``x``, ``N(log guess, log_std^2)`` over ``phi``."""
    mean, cov = task_prior(task)
    phi = jnp.log(jnp.asarray([getattr(guess, f) for f in joint.free], jnp.float32))
    p = len(joint.free)
    full = jnp.zeros((joint.state_dim + p,) * 2, jnp.float32)
    full = full.at[: joint.state_dim, : joint.state_dim].set(cov)
    full = full.at[joint.state_dim :, joint.state_dim :].set(log_std**2 * jnp.eye(p))
    return jnp.concatenate([mean, phi]), full


def parameters(joint: JointSystem, z: Array) -> Array:
    """The free parameters' values ``exp(phi)`` of augmented states ``z[..., S + P]``."""
    return jnp.exp(z[..., joint.state_dim :])


__all__ = ["JointSystem", "joint_prior", "joint_system", "parameters"]
