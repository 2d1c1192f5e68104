"""Model predictive path integral control (MPPI) as a sampling MPC planner.

MPPI (Williams et al. 2017, "Information theoretic MPC for model-based reinforcement
learning"): perturb the current mean sequence with Gaussian noise, weight the perturbed
sequences by the exponentiated (penalised) return, ``w = softmax((R - max R) / temperature)``,
and move the mean to the weighted average of the sampled sequences. With ``control_cost`` the
score also pays the paper's information-theoretic control cost
``temperature * sum_t u_t^T Sigma^-1 eps_t`` (``u`` the current mean, ``eps`` the perturbation
after clipping), which pulls the plan towards zero control as a quadratic control cost
``temperature * u^T Sigma^-1 u / 2`` would (Williams et al. 2017). Fresh noise is drawn on every
call; the mean is warm-started from the previous plan shifted one step (last action repeated).

The returned plan is the final mean. It is a convex combination of clipped samples (and of the
previous mean), so it stays within the bounds; it is not evaluated again, so ``PlanInfo``
reports the weighted-average violations of the last iteration's samples as its violations.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from mbrax.planners._common import (
    DEFAULT_VIOLATION_PENALTY,
    check_bounds,
    check_float,
    check_int,
    check_plan_state,
    check_std,
    evaluate,
    reevaluate,
    shift,
    with_extra,
)
from mbrax.types import Array, Objective, PlanInfo, Planner, PRNGKey


class MPPIState(NamedTuple):
    """Warm start: the mean sequence [H, A] (the previous plan, shifted one step)."""

    mean: Array


def mppi(
    *,
    horizon: int,
    low: Sequence[float] | Array,
    high: Sequence[float] | Array,
    population: int = 500,
    iterations: int = 1,
    temperature: float = 1.0,
    noise_std: float | Sequence[float] | Array | None = None,
    momentum: float = 0.0,
    violation_penalty: float = DEFAULT_VIOLATION_PENALTY,
    control_cost: bool = False,
    sample_sharding: jax.sharding.Sharding | None = None,
) -> Planner:
    """Build an MPPI planner (Williams et al. 2017).

    Args:
      horizon: planning horizon ``H`` (>= 1).
      low, high: action bounds of shape [A]; samples are clipped to them.
      population: sampled sequences ``N`` per iteration (>= 1).
      iterations: weighted-average updates per planning call (>= 1), run with ``lax.scan``.
      temperature: softmax temperature ``lambda`` (> 0), in units of the penalised return;
        smaller is greedier.
      noise_std: std of the Gaussian perturbations, scalar or [A]; default ``(high - low) / 4``.
      momentum: ``mean = momentum * old + (1 - momentum) * weighted_mean``; in [0, 1).
      violation_penalty: weights use ``returns - violation_penalty * violations``.
      control_cost: also subtract ``temperature * sum_t mean_t . (eps_t / noise_std^2)`` from
        each sample's score (dimensions with zero noise are skipped).
      sample_sharding: optional sharding of the samples' leading axis (e.g.
        ``NamedSharding(mesh, PartitionSpec("d"))`` over several devices, or over the CPU cores
        as devices with ``--xla_force_host_platform_device_count``): the noise is constrained to
        it, so under ``jit`` sampling and the objective's rollouts are split across the devices
        and only the weighted sums are reduced across them. ``population`` must divide evenly.

    Returns:
      ``Planner(init, plan)``: ``init() -> MPPIState`` (mean at the bounds' midpoint) and
      ``plan(state, key, obs, objective) -> (actions[H, A], state, PlanInfo)`` returning the
      final mean; the new state holds it shifted one step. ``PlanInfo.best_return`` is the
      return of the top-ranked sample of any iteration, ``violations`` the weight-averaged
      violations of the last iteration's samples, and ``plan_return`` / ``plan_violations`` the
      returned mean evaluated once with a key of its own. ``plan(..., extra=E[M, H, A])``
      weights the caller's candidates with the samples in every iteration;
      ``PlanInfo.policy_weight`` is then the last iteration's summed weight on them.
    """
    horizon = check_int("horizon", horizon)
    population = check_int("population", population)
    iterations = check_int("iterations", iterations)
    temperature = check_float("temperature", temperature, low=0.0, low_open=True)
    momentum = check_float("momentum", momentum, low=0.0, high=1.0, high_open=True)
    penalty = check_float("violation_penalty", violation_penalty, low=0.0)
    lo, hi = check_bounds(low, high)
    act_dim = lo.shape[0]
    sigma = check_std("noise_std", noise_std, (hi - lo) / 4)
    mid = (lo + hi) / 2
    inv_var = np.divide(1.0, sigma**2, out=np.zeros_like(sigma), where=sigma > 0)

    def init() -> MPPIState:
        return MPPIState(mean=jnp.broadcast_to(jnp.asarray(mid), (horizon, act_dim)))

    def plan(state: MPPIState, key: PRNGKey, obs: Array, objective: Objective, extra=None):
        del obs  # the objective already knows the current observation
        check_plan_state("state.mean", state.mean, horizon, act_dim)
        sample_key, eval_key = jax.random.split(key)
        mean0 = jnp.clip(jnp.asarray(state.mean, jnp.float32), lo, hi)

        def step(mean, k):
            noise = jax.random.normal(k, (population, horizon, act_dim), jnp.float32)
            if sample_sharding is not None:
                noise = lax.with_sharding_constraint(noise, sample_sharding)
            samples = with_extra(jnp.clip(mean + sigma * noise, lo, hi), extra, lo, hi)
            scores, returns, violations = evaluate(objective, eval_key, samples, penalty)
            if control_cost:
                eps = samples - mean  # an extra candidate's eps is its distance to the mean
                scores = scores - temperature * jnp.einsum("nha,ha->n", eps, mean * inv_var)
            weights = jax.nn.softmax((scores - jnp.max(scores)) / temperature)
            weighted = jnp.einsum("n,nha->ha", weights, samples)
            mean = momentum * mean + (1 - momentum) * weighted
            top = jnp.argmax(scores)
            on_extra = jnp.sum(weights[population:])  # the caller's rows come last (0 if none)
            out = (scores[top], returns[top], jnp.mean(returns), jnp.dot(weights, violations))
            out = (*out, on_extra)
            return mean, out

        keys = jax.random.split(sample_key, iterations)
        mean, (top_scores, top_returns, mean_returns, violations, on_extra) = lax.scan(
            step, mean0, keys
        )
        actions = jnp.clip(mean, lo, hi)  # already in bounds; guards against rounding
        plan_ret, plan_viol = reevaluate(objective, key, actions)
        info = PlanInfo(
            best_return=top_returns[jnp.argmax(top_scores)],
            mean_return=mean_returns[-1],
            violations=violations[-1],
            plan_return=plan_ret,
            plan_violations=plan_viol,
            policy_weight=jnp.asarray(on_extra[-1], jnp.float32),
        )
        return actions, MPPIState(mean=shift(actions)), info

    return Planner(init=init, plan=plan)
