"""A learned policy's proposals for a sampling planner: its actions along a rollout from the
current observation, as extra candidates ``[M, H, A]`` (LOOP, TD-MPC2).

``policy(pi_params, obs[D], noise[A']) -> action[A]`` is any function (a SAC actor with its
reparameterisation noise, a distilled student plus noise, linear feedback around a nominal):
nothing here imports :mod:`mbrax.policies`. Candidate ``m`` follows the policy under its own
noise sequence ``noise[m]`` through the model's mean prediction (or the true dynamics), and
its actions become one open-loop candidate; the planner ranks them with its own population
(``plan(state, key, obs, objective, extra=...)``).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from mbrax.models.base import Model
from mbrax.rollout import propagate
from mbrax.types import Array, PRNGKey, PyTree


def policy_candidates(
    model: Model,
    params: PyTree,
    key: PRNGKey,
    obs: Array,
    policy: Callable,
    policy_params: PyTree,
    noise: Array,
    members: Array | None = None,
) -> Array:
    """The policy's actions ``[M, H, A]`` along mean rollouts through ``model`` from ``obs``,
    one per noise sequence ``noise[M, H, A']``."""
    out = propagate(model, params, key, obs, noise, reward_fn=lambda o, a, o2: jnp.zeros(()),
                    method="mean", members=members, policy=policy, policy_params=policy_params,
                    return_obs=True)  # fmt: skip
    return out.actions[:, 0]


def oracle_policy_candidates(
    dynamics: Callable[[Array, Array], Array],
    observe: Callable[[Array], Array],
    x: Array,
    policy: Callable,
    policy_params: PyTree,
    noise: Array,
) -> Array:
    """The policy's actions ``[M, H, A]`` along the true dynamics from the true state ``x``."""

    def one(seq):
        def step(x, z):
            a = policy(policy_params, observe(x), z)
            return dynamics(x, a), a

        return jax.lax.scan(step, x, seq)[1]

    return jax.vmap(one)(noise)
