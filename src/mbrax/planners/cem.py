"""The cross-entropy method (CEM) as a sampling MPC planner.

CEM (Rubinstein 1999, "The cross-entropy method for combinatorial and continuous
optimization"), as used for planning in PETS (Chua et al. 2018, "Deep reinforcement learning in
a handful of trials using probabilistic dynamics models"): keep an independent Gaussian per time
step and action dimension, sample candidates from it, and refit it to the top-ranked (elite)
candidates, smoothing the refit with momentum.

Design choices:

* By default the planner returns the best candidate evaluated over all iterations, not the final
  mean (PETS executes the mean: ``execute='mean'``). The best-ever sequence has actually been
  evaluated, and it is robust when the elites are multi-modal (their mean may lie between two
  good modes). Its ranking score is the maximum over many noisy draws, so ``PlanInfo`` also
  reports the returned plan evaluated once more under a key of its own (``plan_return``).
* The current mean is always one of the candidates (it replaces one sample), so the warm start
  is evaluated and a good previous plan cannot be lost.
* All iterations of one call evaluate the objective with the same key. With the model objectives
  of ``mbrax.rollout`` the aleatoric noise is then common to all candidates of all iterations
  (drawn per particle and step); the member assignment of ``ts1`` and random ``tsinf`` is drawn
  over the whole batch, so it is not.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from mbrax.planners._common import (
    DEFAULT_VIOLATION_PENALTY,
    check_bounds,
    check_float,
    check_int,
    check_plan_state,
    check_std,
    elite_plan,
    evaluate,
    extra_origin,
    init_best,
    refit_elites,
    shift,
    update_best,
    with_extra,
)
from mbrax.types import Array, Objective, Planner, PRNGKey


class CEMState(NamedTuple):
    """Warm start: mean of the first sampling distribution, [H, A] (the previous plan, shifted)."""

    mean: Array


def cem(
    *,
    horizon: int,
    low: Sequence[float] | Array,
    high: Sequence[float] | Array,
    population: int = 500,
    elites: int = 50,
    iterations: int = 5,
    momentum: float = 0.1,
    init_std: float | Sequence[float] | Array | None = None,
    min_std: float | Sequence[float] | Array | None = None,
    violation_penalty: float = DEFAULT_VIOLATION_PENALTY,
    execute: Literal["best", "mean"] = "best",
) -> Planner:
    """Build a CEM planner (Rubinstein 1999; Chua et al. 2018, PETS).

    Args:
      horizon: planning horizon ``H`` (>= 1).
      low, high: action bounds of shape [A]; samples are clipped to them.
      population: candidates ``N`` per iteration (>= 1), including the current mean.
      elites: number ``K`` of top-ranked candidates the Gaussian is refit to (1 <= K <= N).
      iterations: refits per planning call (>= 1), run with ``lax.scan``.
      momentum: ``mean = momentum * old + (1 - momentum) * elite_mean``, same for the std;
        in [0, 1).
      init_std: sampling std at the start of every call, scalar or [A];
        default ``(high - low) / 4``.
      min_std: floor on the refit std, scalar or [A]; default ``1e-3 * (high - low)``.
      violation_penalty: candidates are ranked by ``returns - violation_penalty * violations``.
      execute: the plan returned: ``'best'``, the best candidate evaluated in any iteration, or
        ``'mean'``, the sampling distribution's mean after the last refit (as PETS does).

    Returns:
      ``Planner(init, plan)``: ``init() -> CEMState`` (mean at the bounds' midpoint) and
      ``plan(state, key, obs, objective) -> (actions[H, A], state, PlanInfo)``. ``actions`` is
      the best candidate seen in any iteration (or the final mean); the new state's mean is it
      shifted one step (last action repeated). The std is reset to ``init_std`` on every call.
      ``plan(..., extra=E[M, H, A])`` adds the caller's candidates to every iteration;
      ``PlanInfo.policy_weight`` is then 1 when the returned best candidate is one of them (0
      otherwise), or with ``execute='mean'`` their share of the last refit's elites.
    """
    horizon = check_int("horizon", horizon)
    population = check_int("population", population)
    elites = check_int("elites", elites)
    if elites > population:
        raise ValueError(f"elites must be <= population, got elites={elites} > {population}")
    iterations = check_int("iterations", iterations)
    momentum = check_float("momentum", momentum, low=0.0, high=1.0, high_open=True)
    penalty = check_float("violation_penalty", violation_penalty, low=0.0)
    if execute not in ("best", "mean"):
        raise ValueError(f"execute must be 'best' or 'mean', got {execute!r}")
    lo, hi = check_bounds(low, high)
    act_dim = lo.shape[0]
    std0 = check_std("init_std", init_std, (hi - lo) / 4)
    std_min = check_std("min_std", min_std, 1e-3 * (hi - lo))
    mid = (lo + hi) / 2

    def init() -> CEMState:
        return CEMState(mean=jnp.broadcast_to(jnp.asarray(mid), (horizon, act_dim)))

    def plan(state: CEMState, key: PRNGKey, obs: Array, objective: Objective, extra=None):
        del obs  # the objective already knows the current observation
        check_plan_state("state.mean", state.mean, horizon, act_dim)
        sample_key, eval_key = jax.random.split(key)
        mean0 = jnp.clip(jnp.asarray(state.mean, jnp.float32), lo, hi)
        std = jnp.broadcast_to(jnp.asarray(std0), (horizon, act_dim))
        origin = extra_origin(population, extra)  # which candidates are the caller's

        def step(carry, k):
            mean, std, best = carry
            noise = jax.random.normal(k, (population - 1, horizon, act_dim), jnp.float32)
            samples = jnp.clip(mean + std * noise, lo, hi)
            candidates = jnp.concatenate([jnp.clip(mean, lo, hi)[None], samples], axis=0)
            candidates = with_extra(candidates, extra, lo, hi)
            scores, returns, violations = evaluate(objective, eval_key, candidates, penalty)
            best = update_best(best, candidates, scores, returns, violations, origin)
            _, mean, std, idx = refit_elites(
                candidates, scores, elites, mean, std, momentum, std_min
            )
            return (mean, std, best), (jnp.mean(returns), jnp.mean(origin[idx]))

        keys = jax.random.split(sample_key, iterations)
        (mean, _, best), (mean_returns, shares) = lax.scan(
            step, (mean0, std, init_best(mean0)), keys
        )
        seq, info = elite_plan(
            objective, key, best, mean, mean_returns[-1], execute, lo, hi, shares[-1]
        )
        return seq, CEMState(mean=shift(seq)), info

    return Planner(init=init, plan=plan)
