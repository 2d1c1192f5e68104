"""Planning for many start states in one call: any planner vmapped over ``B`` observations, each
with its own warm-start state and key, in one compiled program::

    plan = batched(planner, lambda obs: model_objective(model, params, obs, reward_fn=r))
    seqs, states, infos = jax.jit(plan)(init_batch(planner, B), keys[B], obs[B, D])

The objective is built per start from its observation (``objective_of(obs)``), so a model's
params, the reward and the rest are shared by the whole batch. Independent episodes, the starts
of an evaluation, or a fleet of systems each plan as they would alone; on a CPU the batch turns
``B`` small programs into one with ``B`` times larger matmuls (BENCHMARKS.md
``batched_planning``). The batch's aleatoric noise counts against
``rollout.NOISE_UP_FRONT_MAX_BYTES`` as a whole (:func:`mbrax.rollout.noise_batch`): past it
every start's rollout draws its noise step by step, its results unchanged.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from mbrax.rollout import noise_batch
from mbrax.types import Array, Objective, Planner, PRNGKey, PyTree


def init_batch(planner: Planner, batch: int) -> PyTree:
    """``B`` copies of the planner's initial state (fields with a leading ``[B]`` axis)."""
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (batch, *jnp.shape(x))), planner.init())


def batched(planner: Planner, objective_of: Callable[[Array], Objective]) -> Callable:
    """``plan(states[B], keys[B], obs[B, D]) -> (seqs[B, H, A], states[B], infos[B])``: the
    planner's ``plan`` from every observation with the objective ``objective_of(obs)``."""

    def plan(states: PyTree, keys: PRNGKey, obs: Array):
        with noise_batch(obs.shape[0]):  # B rollouts' noise: the memory of the whole batch
            return jax.vmap(lambda s, k, o: planner.plan(s, k, o, objective_of(o)))(
                states, keys, obs
            )

    return plan


__all__ = ["batched", "init_batch"]
