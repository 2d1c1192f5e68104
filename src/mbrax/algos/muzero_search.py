"""The tree search of MuZero (:mod:`mbrax.algos.muzero`), and its reference on the true
dynamics, both through DeepMind's ``mctx``.

:func:`search` runs one batched search, Gumbel MuZero (``mctx.gumbel_muzero_policy``: sequential
halving with Gumbel noise at the root, its policy target the improved policy
``softmax(logits + completed Q)``) or MuZero's PUCT (``mctx.muzero_policy``: Dirichlet noise at
the root, the action drawn from the visit counts at a temperature, its target the visit
distribution). ``explore`` scales the exploration: the Gumbel noise's scale, or PUCT's Dirichlet
fraction (``0.25 explore``) and temperature (``explore``); 0 is the greedy search of an
evaluation. It returns the action, the policy target and the root's value.

The reference (:func:`oracle_actor`) searches the task's own ``dynamics`` and ``reward`` from
the true state: the tree's embedding is the physical state ``x[S]`` and a flag that an
earlier transition terminated (its rewards are 0 and its discount 0 from then on), the prior is
uniform, and a leaf's value is ``value_fn(x)`` (a perfect value in a test), or else the
discounted return of ``rollout_steps`` uniformly random actions from it (0: value 0). The
model evaluations of one step are ``simulations (1 + rollout_steps)``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import jax
import jax.numpy as jnp
import mctx

from mbrax import acting
from mbrax.tasks.base import Task
from mbrax.types import Array, PRNGKey, PyTree

SEARCHES = ("gumbel", "puct")


def search(kind: Literal["gumbel", "puct"], params: PyTree, key: PRNGKey,
           root: mctx.RootFnOutput, recurrent_fn: Callable, *, simulations: int,
           explore: Array | float = 1.0,
           max_depth: int | None = None) -> tuple[Array, Array, Array]:  # fmt: skip
    """One search from a batch of roots: ``(action[B] int32, policy target[B, N], root
    value[B])``. ``recurrent_fn(params, key, action[B], embedding) -> (mctx.RecurrentFnOutput,
    embedding)`` expands the tree."""
    num_actions = root.prior_logits.shape[-1]
    if kind == "gumbel":
        out = mctx.gumbel_muzero_policy(
            params, key, root, recurrent_fn, simulations, max_depth=max_depth,
            max_num_considered_actions=num_actions, gumbel_scale=explore,
        )  # fmt: skip
    elif kind == "puct":
        out = mctx.muzero_policy(
            params, key, root, recurrent_fn, simulations, max_depth=max_depth,
            dirichlet_fraction=0.25 * explore, temperature=explore,
        )  # fmt: skip
    else:
        raise ValueError(f"unknown search '{kind}'; choose one of: {', '.join(SEARCHES)}")
    value = out.search_tree.summary().value
    return out.action.astype(jnp.int32), out.action_weights, value


def as_action(index: Array) -> Array:
    """A discrete action index as the task's ``action[1]`` (float32)."""
    return jnp.reshape(index, (1,)).astype(jnp.float32)


def random_rollout_value(task: Task, x: Array, key: PRNGKey, steps: int,
                         discount: float) -> Array:  # fmt: skip
    """The discounted return of ``steps`` uniformly random actions from the state ``x``
    (stopped at a termination)."""
    n = task.spec.num_actions

    def one(carry, k):
        x, ret, w, alive = carry
        a = as_action(jax.random.randint(k, (), 0, n))
        x2 = task.dynamics(x, a)
        o, o2 = task.observe(x), task.observe(x2)
        ret = ret + jnp.where(alive, w * task.reward(o, a, o2), 0.0)
        alive = alive & ~task.terminated(o2)
        return (x2, ret, w * discount, alive), None

    init = (x, jnp.zeros((), jnp.float32), jnp.ones((), jnp.float32), jnp.ones((), bool))
    (_, ret, _, _), _ = jax.lax.scan(one, init, jax.random.split(key, steps))
    return ret


def oracle_recurrent_fn(task: Task, discount: float, *, rollout_steps: int = 0,
                        value_fn: Callable[[Array], Array] | None = None) -> Callable:  # fmt: skip
    """``recurrent_fn`` over the true dynamics: embedding ``(x[B, S], done[B])``, uniform
    prior, a leaf's value ``value_fn(x)`` or the random rollout's (see the module)."""
    n = task.spec.num_actions

    def leaf_value(x, key):
        if value_fn is not None:
            return value_fn(x)
        if rollout_steps == 0:
            return jnp.zeros((), jnp.float32)
        return random_rollout_value(task, x, key, rollout_steps, discount)

    def one(x, done, a, key):
        act = as_action(a)
        x2 = task.dynamics(x, act)
        o, o2 = task.observe(x), task.observe(x2)
        r = jnp.where(done, 0.0, task.reward(o, act, o2))
        done2 = done | task.terminated(o2)
        v = jnp.where(done2, 0.0, leaf_value(x2, key))
        return x2, done2, r, v, jnp.where(done2, 0.0, discount)

    def recurrent(params, key, action, embedding):
        del params
        x, done = embedding
        keys = jax.random.split(key, x.shape[0])
        x2, done2, r, v, disc = jax.vmap(one)(x, done, action, keys)
        logits = jnp.zeros((x.shape[0], n), jnp.float32)
        out = mctx.RecurrentFnOutput(reward=r.astype(jnp.float32), discount=disc,
                                     prior_logits=logits, value=v.astype(jnp.float32))  # fmt: skip
        return out, (x2, done2)

    return recurrent


def oracle_root(task: Task, x: Array, key: PRNGKey, *, rollout_steps: int = 0,
                discount: float = 1.0,
                value_fn: Callable[[Array], Array] | None = None) -> mctx.RootFnOutput:  # fmt: skip
    """The root of a search from the true state ``x[S]`` (a batch of one)."""
    if value_fn is not None:
        v = value_fn(x)
    elif rollout_steps:
        v = random_rollout_value(task, x, key, rollout_steps, discount)
    else:
        v = jnp.zeros((), jnp.float32)
    n = task.spec.num_actions
    return mctx.RootFnOutput(prior_logits=jnp.zeros((1, n), jnp.float32),
                             value=jnp.reshape(v, (1,)).astype(jnp.float32),
                             embedding=(x[None], jnp.zeros((1,), bool)))  # fmt: skip


def oracle_actor(task: Task, kind: Literal["gumbel", "puct"], *, simulations: int,
                 discount: float, rollout_steps: int = 0, explore: float = 0.0,
                 max_depth: int | None = None,
                 value_fn: Callable[[Array], Array] | None = None) -> acting.Actor:  # fmt: skip
    """MCTS on the true dynamics from the task state's ``x`` (pure-JAX discrete tasks): an
    :class:`~mbrax.acting.Actor` whose extras are the search's policy target and root value."""
    if task.spec.num_actions is None:
        raise ValueError(f"the tree search needs a discrete task; '{task.spec.name}' is "
                         "continuous")  # fmt: skip
    rec = oracle_recurrent_fn(task, discount, rollout_steps=rollout_steps, value_fn=value_fn)

    def act(state, key, obs, task_state):
        k_root, k_search = jax.random.split(key)
        root = oracle_root(task, task_state.x, k_root, rollout_steps=rollout_steps,
                           discount=discount, value_fn=value_fn)  # fmt: skip
        a, policy, value = search(kind, (), k_search, root, rec, simulations=simulations,
                                  explore=explore, max_depth=max_depth)  # fmt: skip
        return as_action(a[0]), state, (policy[0], value[0])

    return acting.actor(act)


__all__ = ["SEARCHES", "as_action", "oracle_actor", "oracle_recurrent_fn", "oracle_root",
           "random_rollout_value", "search"]  # fmt: skip
