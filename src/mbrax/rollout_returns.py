"""The return of a rollout, shared by the model objectives of :mod:`mbrax.rollout` and the
oracle objective here: rewards counted until a predicted termination, discounted, and closed by
a terminal value (see :mod:`mbrax.rollout` for the definitions).

``oracle_objective`` plans through the true, noise-free dynamics from the true state: the
objective every learned model is measured against (``mbrax.rollout`` re-exports it).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import jax
import jax.numpy as jnp

from mbrax.types import Array, Objective, PyTree, RewardFn, TerminationFn


def alive_reward(reward, done, alive):
    """Reward counted only while no termination has been predicted before this step."""
    return reward * alive, alive * (1.0 - done.astype(reward.dtype))


def check_value(value_kind: str, discount: float) -> None:
    if value_kind not in ("v", "q"):
        raise ValueError(f"unknown terminal value kind '{value_kind}'; choose v or q")
    if not 0.0 < discount <= 1.0:
        raise ValueError(f"discount must be in (0, 1], got {discount}")


def close_return(value_fn, value_params, value_kind, end, last) -> Array:
    """What the terminal value adds to each row's return: ``disc_H alive_H V(s_H)`` (``'v'``),
    or ``disc_(H-1) alive_(H-1) Q(s_(H-1), a_(H-1))`` less the last step's reward (``'q'``).
    ``end = (obs, alive, ret, disc)`` after the horizon, ``last`` the same before its last step
    with its action: ``(obs, action, alive, ret, disc)``."""
    o_h, alive_h, ret_h, disc_h = end
    if value_kind == "v":
        v = jax.vmap(value_fn, (None, 0))(value_params, o_h)
        return disc_h * jnp.where(alive_h > 0, v, 0.0)
    o, a, alive, ret, disc = last
    q = jax.vmap(value_fn, (None, 0, 0))(value_params, o, a)
    return ret - ret_h + disc * jnp.where(alive > 0, q, 0.0)


def oracle_objective(
    dynamics: Callable[[Array, Array], Array],
    observe: Callable[[Array], Array],
    x: Array,
    *,
    reward_fn: RewardFn,
    terminated_fn: TerminationFn | None = None,
    constraints_fn: Callable[[Array], Array] | None = None,
    terminal_value: Callable | None = None,
    value_params: PyTree = None,
    value_kind: Literal["v", "q"] = "v",
    discount: float = 1.0,
    policy: Callable | None = None,
    policy_params: PyTree = None,
) -> Objective:
    """The objective with the true, noise-free dynamics from the true state ``x[S]``: the
    oracle every learned model is measured against. The terminal value and the closed-loop
    ``policy`` are those of :func:`propagate`, on observations."""
    check_value(value_kind, discount)

    def objective(key, actions):
        del key

        def one(seq):
            def step(carry, a):
                x, alive, ret, viol, disc, _ = carry
                o = observe(x)
                if policy is not None:
                    a = policy(policy_params, o, a)
                x2 = dynamics(x, a)
                o2 = observe(x2)
                r = reward_fn(o, a, o2)
                done = terminated_fn(o2) if terminated_fn is not None else jnp.zeros((), bool)
                v = (
                    jnp.any(constraints_fn(o2) < 0.0).astype(jnp.float32)
                    if constraints_fn is not None
                    else 0.0
                )
                r, alive2 = alive_reward(r, done, alive)
                last = (o[None], a[None], alive[None], ret[None], disc[None])
                return (x2, alive2, ret + disc * r, viol + v * alive, disc * discount, last), None

            a0 = jnp.zeros_like(seq[0])
            if policy is not None:
                a0 = policy(policy_params, observe(x), a0)
            one_ = jnp.ones(())
            zero = jnp.zeros(())
            last0 = (observe(x)[None], a0[None], one_[None], zero[None], one_[None])
            init = (x, one_, zero, zero, one_, last0)
            (x_h, alive, ret, viol, disc, last), _ = jax.lax.scan(step, init, seq)
            if terminal_value is not None:
                end = (observe(x_h)[None], alive[None], ret[None], disc[None])
                ret = ret + close_return(terminal_value, value_params, value_kind, end, last)[0]
            return ret, viol

        return jax.vmap(one)(actions)

    return objective
