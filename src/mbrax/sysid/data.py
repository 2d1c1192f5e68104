"""Identification data: a task's simulator run under an excitation, cut into windows."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mbrax import acting
from mbrax.tasks.base import Task
from mbrax.types import Array, PRNGKey


class Dataset(NamedTuple):
    """Windows of measured data: start states, the actions of each window and the states
    measured after each of its steps."""

    x0: Array  # [W, S]
    us: Array  # [W, K, A]
    targets: Array  # [W, K, S]


def collect(
    task: Task, key: PRNGKey, actions: Array, x0: Array | None = None
) -> tuple[Array, Array]:
    """Run a task's own simulator under ``actions[T, A]`` and record its physical state.

    Returns (xs[T + 1, S], us[T, A]) with xs the task's state ``state.x`` (in the task's
    layout, process noise included if the task has it) and us the actions as applied
    (clipped to the task's bounds). ``x0`` overrides the reset state.
    """
    return _collect(task, key, jnp.asarray(actions, jnp.float32), x0)


@jax.jit(static_argnums=0)
def _collect(task, key, actions, x0):
    low = jnp.asarray(task.spec.act_low, jnp.float32)
    high = jnp.asarray(task.spec.act_high, jnp.float32)
    actions = jnp.clip(actions, low, high)
    ep = acting.episode(task, acting.sequence_actor(actions), key, length=actions.shape[0], x0=x0)
    return ep.x, actions


def make_dataset(xs: Array, us: Array, horizon: int = 1, stride: int | None = None) -> Dataset:
    """Windows of ``horizon`` steps from trajectories xs[(N,) T + 1, S], us[(N,) T, A].

    Windows start every ``stride`` steps (default 1: every step); a window never crosses from
    one trajectory into the next.
    """
    xs, us = np.asarray(xs), np.asarray(us)
    if xs.ndim == 2:
        xs, us = xs[None], us[None]
    if xs.shape[1] != us.shape[1] + 1:
        raise ValueError(f"need xs[T + 1] for us[T], got {xs.shape} and {us.shape}")
    t_len = us.shape[1]
    if horizon < 1 or horizon > t_len:
        raise ValueError(f"horizon must be in 1..{t_len}, got {horizon}")
    starts = np.arange(0, t_len - horizon + 1, stride or 1)
    j = starts[:, None] + np.arange(horizon)[None]  # [W, K]
    x0 = xs[:, starts].reshape(-1, xs.shape[-1])
    u = us[:, j].reshape(-1, horizon, us.shape[-1])
    tgt = xs[:, j + 1].reshape(-1, horizon, xs.shape[-1])
    return Dataset(x0=x0, us=u, targets=tgt)


def transitions_dataset(x: Array, u: Array, x_next: Array) -> Dataset:
    """A one-step dataset from transitions x[N, S], u[N, A] -> x_next[N, S]."""
    x, u, x_next = np.asarray(x), np.asarray(u), np.asarray(x_next)
    return Dataset(x0=x, us=u[:, None], targets=x_next[:, None])
