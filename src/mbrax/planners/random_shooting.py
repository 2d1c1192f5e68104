"""Random shooting: evaluate uniformly sampled action sequences and keep the best.

The simplest sampling MPC planner (e.g. Nagabandi et al. 2018, "Neural network dynamics for
model-based deep reinforcement learning with model-free fine-tuning"). The warm-start sequence
(the previous plan shifted by one step) is always one of the candidates, so under a fixed
objective the planner never does worse than continuing its previous plan.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp

from mbrax.planners._common import (
    DEFAULT_VIOLATION_PENALTY,
    check_bounds,
    check_float,
    check_int,
    check_plan_state,
    evaluate,
    reevaluate,
    shift,
    with_extra,
)
from mbrax.types import Array, Objective, PlanInfo, Planner, PRNGKey


class RandomShootingState(NamedTuple):
    """Warm start: the previous plan shifted one step forward in time, [H, A]."""

    plan: Array


def random_shooting(
    *,
    horizon: int,
    low: Sequence[float] | Array,
    high: Sequence[float] | Array,
    population: int = 1000,
    violation_penalty: float = DEFAULT_VIOLATION_PENALTY,
) -> Planner:
    """Build a random-shooting planner.

    Args:
      horizon: planning horizon ``H`` (>= 1).
      low, high: action bounds of shape [A].
      population: number of candidates ``N`` per call (>= 1); ``N - 1`` are drawn uniformly in
        the bounds and one is the warm-start sequence.
      violation_penalty: candidates are ranked by ``returns - violation_penalty * violations``.

    Returns:
      ``Planner(init, plan)``: ``init() -> RandomShootingState`` (warm start at the bounds'
      midpoint) and ``plan(state, key, obs, objective) -> (actions[H, A], state, PlanInfo)``
      returning the best-ranked candidate; the new state holds it shifted by one step.
      ``plan(..., extra=E[M, H, A])`` ranks the caller's candidates (clipped) with the others;
      ``PlanInfo.policy_weight`` is 1 when the returned plan is one of them, else 0.
    """
    horizon = check_int("horizon", horizon)
    population = check_int("population", population)
    penalty = check_float("violation_penalty", violation_penalty, low=0.0)
    lo, hi = check_bounds(low, high)
    act_dim = lo.shape[0]
    mid = (lo + hi) / 2

    def init() -> RandomShootingState:
        return RandomShootingState(plan=jnp.broadcast_to(jnp.asarray(mid), (horizon, act_dim)))

    def plan(
        state: RandomShootingState, key: PRNGKey, obs: Array, objective: Objective, extra=None
    ):
        del obs  # the objective already knows the current observation
        check_plan_state("state.plan", state.plan, horizon, act_dim)
        sample_key, eval_key = jax.random.split(key)
        warm = jnp.clip(jnp.asarray(state.plan, jnp.float32), lo, hi)
        samples = jax.random.uniform(
            sample_key, (population - 1, horizon, act_dim), jnp.float32, lo, hi
        )
        candidates = with_extra(jnp.concatenate([warm[None], samples], axis=0), extra, lo, hi)
        scores, returns, violations = evaluate(objective, eval_key, candidates, penalty)
        i = jnp.argmax(scores)
        actions = candidates[i]
        plan_ret, plan_viol = reevaluate(objective, key, actions)
        info = PlanInfo(
            best_return=returns[i],
            mean_return=jnp.mean(returns),
            violations=violations[i],
            plan_return=plan_ret,
            plan_violations=plan_viol,
            policy_weight=(i >= population).astype(jnp.float32),  # extra rows come last
        )
        return actions, RandomShootingState(plan=shift(actions)), info

    return Planner(init=init, plan=plan)
