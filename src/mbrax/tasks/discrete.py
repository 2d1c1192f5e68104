"""Discrete-action tasks: a continuous pure-JAX task whose actions are a few fixed levels.

A discrete task's action is an index ``i`` in ``{0, ..., n - 1}``, carried as a float32
``action[1]`` (see :class:`~mbrax.types.TaskSpec`: ``num_actions = n``, ``act_dim`` 1, bounds
``[0, n - 1]``) through ``step``, the acting loop and the transitions. :func:`discretised`
builds one from a continuous task: index ``i`` applies the continuous action ``levels[i]``
(``step``, ``dynamics`` and ``reward`` map it; the reward's action cost is the level's).
Everything else (reset, observation, termination, constraints, noise, measurements) is the
continuous task's. The fields that read a continuous action (``ilqr_cost``, ``pilco_problem``,
the physical ``system`` and its ``free_params``, a ``barrier``) are left out.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np

from mbrax.tasks.base import Task, TaskState
from mbrax.tasks.cartpole import cartpole_swingup
from mbrax.types import Array


def action_index(action: Array, num_actions: int) -> Array:
    """The int32 index of a discrete action ``action[1]`` (rounded, clipped to the range)."""
    a = jnp.reshape(jnp.asarray(action, jnp.float32), (-1,))[0]
    return jnp.clip(jnp.round(a), 0, num_actions - 1).astype(jnp.int32)


def discretised(task: Task, levels: Sequence[Sequence[float]], name: str) -> Task:
    """``task`` with ``len(levels)`` discrete actions: index ``i`` applies ``levels[i]`` (each
    of the continuous task's ``act_dim``, within its bounds), under the spec name ``name``."""
    spec = task.spec
    table = np.asarray(levels, np.float32)
    if table.ndim != 2 or table.shape[1] != spec.act_dim or table.shape[0] < 2:
        raise ValueError(f"levels must be at least 2 rows of {spec.act_dim} action components, "
                         f"got shape {table.shape}")  # fmt: skip
    lo, hi = np.asarray(spec.act_low), np.asarray(spec.act_high)
    if np.any(table < lo) or np.any(table > hi):
        raise ValueError(f"levels must lie within the action bounds [{lo}, {hi}]")
    n = table.shape[0]
    levels_j = jnp.asarray(table)

    def level(action):
        return levels_j[action_index(action, n)]

    def step(state: TaskState, action: Array):
        return task.step(state, level(action))

    def reward(obs, action, next_obs):
        return task.reward(obs, level(action), next_obs)

    def dynamics(x, action):
        return task.dynamics(x, level(action))

    new_spec = spec._replace(name=name, act_dim=1, act_low=(0.0,), act_high=(float(n - 1),),
                             num_actions=n)  # fmt: skip
    return task._replace(spec=new_spec, step=step, reward=reward, dynamics=dynamics,
                         ilqr_cost=None, pilco_problem=None, system=None, free_params=(),
                         barrier=None)  # fmt: skip


def uniform_levels(n: int, low: float = -1.0, high: float = 1.0) -> list[list[float]]:
    """``n`` levels of a 1-D action evenly spaced over ``[low, high]`` (both ends included)."""
    if n < 2:
        raise ValueError(f"a discretised action needs at least 2 levels, got {n}")
    return [[float(v)] for v in np.linspace(low, high, n)]


def cartpole_swingup_discrete(*, levels: int = 5, **options) -> Task:
    """The cart-pole swing-up with ``levels`` force levels evenly spaced over the continuous
    task's bounds (5: -10, -5, 0, 5, 10 N); ``options`` go to :func:`cartpole_swingup`."""
    return discretised(cartpole_swingup(**options), uniform_levels(levels),
                       "cartpole-swingup-discrete")  # fmt: skip


__all__ = ["action_index", "cartpole_swingup_discrete", "discretised", "uniform_levels"]
