"""Shared types of mbrax: the ground floor every other module builds on.

Shapes follow the convention ``N`` candidates, ``P`` particles, ``H`` horizon, ``E`` ensemble
members, ``D`` observation size, ``A`` action size.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax

Array = jax.Array
PRNGKey = jax.Array
PyTree = Any

# objective(key, actions[N, H, A]) -> (returns[N], violations[N]); larger returns are better,
# violations count constraint breaches (zero for a task without constraints).
Objective = Callable[[PRNGKey, Array], tuple[Array, Array]]
# reward(obs[D], action[A], next_obs[D]) -> scalar
RewardFn = Callable[[Array, Array, Array], Array]
# terminated(next_obs[D]) -> bool scalar
TerminationFn = Callable[[Array], Array]


class TaskSpec(NamedTuple):
    """Static facts of a task. Bounds are tuples so the spec is hashable (a static jit arg).

    ``num_actions``: None for a continuous action space; for a discrete one, the number of
    actions ``n``. A discrete action is its index carried as a float32 ``action[1]`` (``act_dim``
    1, ``act_low`` 0, ``act_high`` ``n - 1``) through ``Task.step``, ``acting.episode`` and
    ``Transition.action``: the task rounds it to the nearest index (after clipping to the
    bounds), so buffers and the acting loop stay as they are.
    """

    name: str
    obs_dim: int
    act_dim: int
    act_low: tuple[float, ...]
    act_high: tuple[float, ...]
    episode_len: int
    dt: float
    num_actions: int | None = None


_spec_asdict = TaskSpec._asdict


def _asdict_without_none(self: TaskSpec) -> dict:
    """``TaskSpec._asdict``, leaving out ``num_actions`` when it is None: a continuous task's
    dict (what run configs store, and their identity hashes) stays what it was before the field
    existed, so runs saved before it still resume."""
    out = _spec_asdict(self)
    if out["num_actions"] is None:
        del out["num_actions"]
    return out


TaskSpec._asdict = _asdict_without_none


class Transition(NamedTuple):
    """One real step (or a batch of them, with leading axes).

    obs[D], action[A], reward[], next_obs[D], terminated[] (bool: the MDP ended),
    truncated[] (bool: the episode was cut by a time limit), episode[] (int32 episode id).
    """

    obs: Array
    action: Array
    reward: Array
    next_obs: Array
    terminated: Array
    truncated: Array
    episode: Array


class PlanInfo(NamedTuple):
    """What a planner reports about one planning call (scalars)."""

    best_return: Array  # best predicted return among the evaluated candidates (the maximum of
    # noisy draws: biased upward as an estimate of any one plan's return)
    mean_return: Array  # mean predicted return of the final population
    violations: Array  # predicted constraint violations of the returned plan, in its ranking draw
    plan_return: Array  # the returned plan evaluated once more, with a key of its own (unbiased)
    plan_violations: Array  # its predicted violations in that evaluation
    policy_weight: Array  # float32 share of the returned plan owed to the caller's ``extra``
    # candidates: 1 or 0 for a plan that is one candidate (was it, or an elite kept from one,
    # an extra row?), the extra rows' share of the final elites (CEM/iCEM execute='mean'), their
    # summed final weights (MPPI); 0 without extra candidates


class Planner(NamedTuple):
    """A sampling planner: a pair of pure functions built by a factory.

    ``init() -> state`` builds the first planner state (the warm start lives in it).
    ``plan(state, key, obs, objective) -> (actions[H, A], new_state, PlanInfo)``: the returned
    state already holds the previous solution shifted by one step, ready for the next call.
    ``obs`` is passed through for planners that want it; the objective already knows it.
    The sampling planners take an optional ``extra[M, H, A]`` (keyword) of the caller's own
    candidates, e.g. a learned policy's actions along a model rollout, ranked with their
    population in every iteration; without it nothing changes. ``PlanInfo.policy_weight``
    says how much of the returned plan came from them.
    """

    init: Callable[[], PyTree]
    plan: Callable[[PyTree, PRNGKey, Array, Objective], tuple[Array, PyTree, PlanInfo]]
