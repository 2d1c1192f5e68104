"""The barriers safety filters enforce: a task's own (``Task.barrier``, the braking-distance
barriers of :mod:`mbrax.tasks.barriers`, re-exported here) or its constraints."""

from __future__ import annotations

from collections.abc import Callable

import jax.numpy as jnp

from mbrax.tasks.barriers import (
    CARTPOLE_A_BRAKE,
    CARTPOLE_COM_OFFSET,
    braking_barrier,
    cartpole_track_barrier,
)
from mbrax.tasks.wall import WALL_A_BRAKE, wall_barrier
from mbrax.types import Array


def position_barrier(obs: Array, track: float) -> Array:
    """The plain position barrier of the cart-pole track, ``[track - p, track + p]`` (the task's
    constraints): it ignores the velocity and the force bound."""
    return jnp.stack([track - obs[0], track + obs[0]])


def task_barrier(task) -> Callable[[Array], Array] | None:
    """The barrier a filter should enforce on ``task``, as ``h(obs) -> [K]``: the task's own
    ``barrier`` field (the braking-distance barriers of ``wall`` and the cart-pole tracks), else
    its constraints (fine where the constraint has relative degree one, like the car's clearance
    under speed control), else None."""
    barrier = getattr(task, "barrier", None)
    return barrier if barrier is not None else getattr(task, "constraints", None)


__all__ = [
    "CARTPOLE_A_BRAKE",
    "CARTPOLE_COM_OFFSET",
    "WALL_A_BRAKE",
    "braking_barrier",
    "cartpole_track_barrier",
    "position_barrier",
    "task_barrier",
    "wall_barrier",
]
