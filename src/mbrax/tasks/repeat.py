"""Action repeat on a pure-JAX task: one step applies the action for ``k`` control steps.

``action_repeat(task, k)`` is a :class:`~mbrax.tasks.base.Task` whose ``step`` runs the inner
task's step ``k`` times with the same action (one ``lax.scan``) and returns the last
observation, the sum of the ``k`` rewards and whether the MDP ended on any of them; after a
termination the remaining inner steps are skipped (the state and the observation stay those
of the terminal step). Its ``spec`` has ``episode_len = ceil(T / k)`` and ``dt = k dt``, its
step counter counts repeated steps, so :func:`mbrax.acting.episode` truncates it where the
inner task's time limit falls (rounded up); the inner steps of repeated step ``j`` see the
control steps' counter ``k j .. k j + k - 1`` (what disturbances are timed by). ``dynamics``
applies the inner dynamics ``k`` times and ``reward(obs, action, next_obs)``, what planners
score predicted observations with, is :func:`mbrax.tasks.dmc_rewards.repeated` of the inner
reward (exact for ``k = 1``). PlaNet
repeats actions (``k = 8`` on cart-pole in its paper) so that the model's steps span more
time and planning costs fewer calls per second of control.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from mbrax.tasks.base import Task, TaskState
from mbrax.tasks.dmc_rewards import repeated
from mbrax.types import Array


def action_repeat(task: Task, k: int) -> Task:
    """``task`` with every action held for ``k`` control steps (see the module docstring);
    ``k = 1`` returns ``task`` itself. ValueError, one line, for ``k`` not a positive int."""
    if isinstance(k, bool) or int(k) != k or k < 1:
        raise ValueError(f"action repeat must be a positive integer, got {k}")
    k = int(k)
    if k == 1:
        return task
    inner_step, inner_dynamics, spec = task.step, task.dynamics, task.spec
    obs_like = jax.eval_shape(task.reset, jax.random.PRNGKey(0))[1]

    def step(state: TaskState, action: Array):
        def one(carry, _):
            st, obs, total, done = carry
            st2, obs2, r, term = inner_step(st, action)
            keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(done, b, a), new, old)
            st2, obs2 = keep(st2, st), keep(obs2, obs)
            return (st2, obs2, total + jnp.where(done, 0.0, r), done | term), None

        zero = jnp.zeros((), jnp.float32)
        inner = state._replace(t=state.t * k)  # the inner steps see the control step's time
        start = (inner, jnp.zeros(obs_like.shape, obs_like.dtype), zero, jnp.zeros((), bool))
        (st, obs, total, done), _ = jax.lax.scan(one, start, None, length=k)
        return st._replace(t=state.t + 1), obs, total, done

    def dynamics(x: Array, action: Array) -> Array:
        return jax.lax.fori_loop(0, k, lambda _, x: inner_dynamics(x, action), x)

    new_spec = spec._replace(episode_len=math.ceil(spec.episode_len / k), dt=spec.dt * k)
    return task._replace(spec=new_spec, step=step, dynamics=dynamics,
                         reward=repeated(task.reward, k), pilco_problem=None)  # fmt: skip


__all__ = ["action_repeat"]
