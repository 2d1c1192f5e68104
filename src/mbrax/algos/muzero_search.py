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
model evaluations of one step are ``simulations (1 + rollout_steps)`` (times ``repeat``, the
steps of the true dynamics that an action is held for).
"""

from __future__ import annotations

import functools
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
           explore: Array | float = 1.0, max_depth: int | None = None,
           q_scale: float | None = None) -> tuple[Array, Array, Array]:  # fmt: skip
    """One search from a batch of roots: ``(action[B] int32, policy target[B, N], root
    value[B])``. ``recurrent_fn(params, key, action[B], embedding) -> (mctx.RecurrentFnOutput,
    embedding)`` expands the tree. ``q_scale`` (Gumbel only): None, mctx's completed Q-values
    min-max rescaled over the node's children before they are scaled into logits (``0.1 (50 +
    visits)``); a number, the Q-values as they are, in the units of the rewards, times
    ``q_scale (50 + visits)``: then Q differences that are small against the rewards' scale
    move the policy a little, where the min-max rescaling makes any difference a full one."""
    num_actions = root.prior_logits.shape[-1]
    if kind == "gumbel":
        qtransform = mctx.qtransform_completed_by_mix_value
        if q_scale is not None:
            qtransform = functools.partial(qtransform, rescale_values=False, value_scale=q_scale)
        out = mctx.gumbel_muzero_policy(
            params, key, root, recurrent_fn, simulations, max_depth=max_depth,
            max_num_considered_actions=num_actions, gumbel_scale=explore, qtransform=qtransform,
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


def true_step(task: Task, x: Array, a: Array, repeat: int = 1) -> tuple[Array, Array, Array]:
    """``(x', reward, terminated)`` of the action ``a[1]`` held for ``repeat`` steps of the
    task's dynamics from the state ``x``: the sum of the task's own rewards, none after a
    termination (the state then stays the terminal one)."""

    def one(carry, _):
        x, r, done = carry
        x2 = task.dynamics(x, a)
        o2 = task.observe(x2)
        r = r + jnp.where(done, 0.0, task.reward(task.observe(x), a, o2))
        x2 = jnp.where(done, x, x2)
        return (x2, r, done | task.terminated(o2)), None

    init = (x, jnp.zeros((), jnp.float32), jnp.zeros((), bool))
    (x2, r, done), _ = jax.lax.scan(one, init, None, length=repeat)
    return x2, r, done


def random_rollout_value(task: Task, x: Array, key: PRNGKey, steps: int, discount: float,
                         repeat: int = 1) -> Array:  # fmt: skip
    """The discounted return of ``steps`` uniformly random actions (each held ``repeat``
    steps) from the state ``x`` (stopped at a termination)."""
    n = task.spec.num_actions

    def one(carry, k):
        x, ret, w, alive = carry
        a = as_action(jax.random.randint(k, (), 0, n))
        x2, r, term = true_step(task, x, a, repeat)
        ret = ret + jnp.where(alive, w * r, 0.0)
        alive = alive & ~term
        return (x2, ret, w * discount, alive), None

    init = (x, jnp.zeros((), jnp.float32), jnp.ones((), jnp.float32), jnp.ones((), bool))
    (_, ret, _, _), _ = jax.lax.scan(one, init, jax.random.split(key, steps))
    return ret


def oracle_recurrent_fn(task: Task, discount: float, *, rollout_steps: int = 0,
                        value_fn: Callable[[Array], Array] | None = None,
                        repeat: int = 1) -> Callable:  # fmt: skip
    """``recurrent_fn`` over the true dynamics (each action held ``repeat`` steps of them):
    embedding ``(x[B, S], done[B])``, uniform prior, a leaf's value ``value_fn(x)`` or the
    random rollout's (see the module)."""
    n = task.spec.num_actions

    def leaf_value(x, key):
        if value_fn is not None:
            return value_fn(x)
        if rollout_steps == 0:
            return jnp.zeros((), jnp.float32)
        return random_rollout_value(task, x, key, rollout_steps, discount, repeat)

    def one(x, done, a, key):
        x2, r, term = true_step(task, x, as_action(a), repeat)
        r = jnp.where(done, 0.0, r)
        done2 = done | term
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
                discount: float = 1.0, value_fn: Callable[[Array], Array] | None = None,
                repeat: int = 1) -> mctx.RootFnOutput:  # fmt: skip
    """The root of a search from the true state ``x[S]`` (a batch of one)."""
    if value_fn is not None:
        v = value_fn(x)
    elif rollout_steps:
        v = random_rollout_value(task, x, key, rollout_steps, discount, repeat)
    else:
        v = jnp.zeros((), jnp.float32)
    n = task.spec.num_actions
    return mctx.RootFnOutput(prior_logits=jnp.zeros((1, n), jnp.float32),
                             value=jnp.reshape(v, (1,)).astype(jnp.float32),
                             embedding=(x[None], jnp.zeros((1,), bool)))  # fmt: skip


def oracle_actor(task: Task, kind: Literal["gumbel", "puct"], *, simulations: int,
                 discount: float, rollout_steps: int = 0, explore: float = 0.0,
                 max_depth: int | None = None, value_fn: Callable[[Array], Array] | None = None,
                 repeat: int = 1, q_scale: float | None = None) -> acting.Actor:  # fmt: skip
    """MCTS on the true dynamics from the task state's ``x`` (pure-JAX discrete tasks): an
    :class:`~mbrax.acting.Actor` whose extras are the search's policy target and root value.
    With ``repeat = k`` it acts on ``tasks.repeat.action_repeat(task, k)``, its tree's steps
    ``k`` steps of ``task``'s dynamics with their exact rewards."""
    if task.spec.num_actions is None:
        raise ValueError(f"the tree search needs a discrete task; '{task.spec.name}' is "
                         "continuous")  # fmt: skip
    rec = oracle_recurrent_fn(task, discount, rollout_steps=rollout_steps, value_fn=value_fn,
                              repeat=repeat)  # fmt: skip

    def act(state, key, obs, task_state):
        k_root, k_search = jax.random.split(key)
        root = oracle_root(task, task_state.x, k_root, rollout_steps=rollout_steps,
                           discount=discount, value_fn=value_fn, repeat=repeat)  # fmt: skip
        a, policy, value = search(kind, (), k_search, root, rec, simulations=simulations,
                                  explore=explore, max_depth=max_depth,
                                  q_scale=q_scale)  # fmt: skip
        return as_action(a[0]), state, (policy[0], value[0])

    return acting.actor(act)


__all__ = ["SEARCHES", "as_action", "oracle_actor", "oracle_recurrent_fn", "oracle_root",
           "random_rollout_value", "search", "true_step"]  # fmt: skip
