"""The improved cross-entropy method (iCEM) as a sampling MPC planner.

iCEM (Pinneri et al. 2020, "Sample-efficient cross-entropy method for real-time planning")
extends CEM with:

* colored noise: action sequences are sampled with a power spectrum ``~ 1/f^beta`` along the
  time axis, giving smoother, more exploratory sequences than white noise (``beta = 0``);
* a population that shrinks by ``decay`` per iteration (never below ``2 * elites``);
* keeping a fraction of the elites: they are added to the next iteration's candidates and, shifted
  by one step, to the first iteration of the next planning call;
* adding the distribution mean as a candidate in the last iteration;
* returning the best candidate seen over all iterations (``execute='best'``, default) or the
  mean after the last refit (``execute='mean'``).

As in ``cem``, all iterations of one call evaluate the objective with the same key (see there for
what that makes common), ``PlanInfo.plan_return`` is the returned plan evaluated once more under
a key of its own, and the warm start (state) is the returned plan shifted one step with the last
action repeated.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal, NamedTuple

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


class ICEMState(NamedTuple):
    """Warm start of iCEM.

    mean[H, A]: mean of the first sampling distribution (the previous plan, shifted).
    elites[M, H, A]: the kept elites of the previous call, shifted (``M = round(keep_elites *
    elites)``; copies of the midpoint before the first call).
    elites_extra[M]: bool, which of them came from the caller's ``extra`` candidates (in that
    call or, kept again, in an earlier one); all False before the first call.
    """

    mean: Array
    elites: Array
    elites_extra: Array


def colored_noise(key: PRNGKey, beta: float, shape: tuple[int, ...], axis: int = -2) -> Array:
    """Sample Gaussian noise with power spectrum ``~ 1/f^beta`` along ``axis``, unit variance.

    Draws independent complex Gaussians in the frequency domain, scales them by ``f^(-beta/2)``
    and transforms back with an inverse real FFT. The zero frequency uses the lowest nonzero
    frequency ``1/T`` (so the DC term stays finite); the DC term (and, for even lengths, the
    Nyquist term) is real with doubled variance so that ``beta = 0`` gives exactly white noise.
    The result is divided by its exact standard deviation, so every element is N(0, 1) and the
    process is stationary along ``axis``; ``beta = 1`` is pink noise, ``beta = 2`` red/brown noise.

    Args:
      key: PRNG key.
      beta: spectral exponent (>= 0 for colored noise; 0 is white).
      shape: output shape; ``shape[axis]`` is the time length ``T``.
      axis: the time axis (default -2, i.e. ``[..., T, A]``).

    Returns:
      float32 array of ``shape``.
    """
    shape = tuple(shape)
    axis = axis % len(shape)
    t = shape[axis]
    n_freq = t // 2 + 1
    freqs = np.fft.rfftfreq(t)
    freqs[0] = 1.0 / t
    scale = freqs ** (-beta / 2.0)
    # Real DC (and Nyquist for even T) components carry variance 2 so white noise is exact.
    real_only = np.zeros(n_freq, dtype=bool)
    real_only[0] = True
    if t % 2 == 0 and t > 1:
        real_only[-1] = True
    re_scale = np.where(real_only, np.sqrt(2.0), 1.0) * scale
    im_scale = np.where(real_only, 0.0, 1.0) * scale
    # Var(x_t) = (1/T^2) * sum_k c_k * (re_k^2 + im_k^2) with c_k = 1 for real-only, else 2.
    weight = np.where(real_only, 1.0, 2.0)
    std = np.sqrt(np.sum(weight * (re_scale**2 + im_scale**2))) / t

    freq_shape = shape[:axis] + (n_freq,) + shape[axis + 1 :]
    bshape = [1] * len(shape)
    bshape[axis] = n_freq
    z = jax.random.normal(key, (2, *freq_shape), jnp.float32)  # one draw: real, imaginary
    re = z[0] * re_scale.reshape(bshape).astype(np.float32)
    im = z[1] * im_scale.reshape(bshape).astype(np.float32)
    x = jnp.fft.irfft(lax.complex(re, im), n=t, axis=axis)
    return (x / std).astype(jnp.float32)


def icem(
    *,
    horizon: int,
    low: Sequence[float] | Array,
    high: Sequence[float] | Array,
    population: int = 300,
    elites: int = 30,
    iterations: int = 4,
    beta: float = 2.0,
    decay: float = 1.25,
    keep_elites: float = 0.3,
    momentum: float = 0.1,
    init_std: float | Sequence[float] | Array | None = None,
    min_std: float | Sequence[float] | Array | None = None,
    violation_penalty: float = DEFAULT_VIOLATION_PENALTY,
    execute: Literal["best", "mean"] = "best",
) -> Planner:
    """Build an iCEM planner (Pinneri et al. 2020).

    Args:
      horizon: planning horizon ``H`` (>= 1).
      low, high: action bounds of shape [A]; samples are clipped to them.
      population: fresh samples ``N`` in the first iteration (>= 1); iteration ``i`` draws
        ``min(N, max(int(N / decay**i), 2 * elites))``.
      elites: number ``K`` of top-ranked candidates the Gaussian is refit to (1 <= K <= N).
      iterations: refits per planning call (>= 1).
      beta: colored-noise exponent (power spectrum ``~ 1/f^beta`` over time; 0 = white).
      decay: population shrink factor per iteration (>= 1).
      keep_elites: fraction in [0, 1] of the elites carried to the next iteration and, shifted,
        to the next planning call (``round(keep_elites * K)`` sequences).
      momentum: ``mean = momentum * old + (1 - momentum) * elite_mean``, same for the std;
        in [0, 1).
      init_std: sampling std at the start of every call, scalar or [A];
        default ``(high - low) / 4``.
      min_std: floor on the refit std, scalar or [A]; default ``1e-3 * (high - low)``.
      violation_penalty: candidates are ranked by ``returns - violation_penalty * violations``.
      execute: the plan returned: ``'best'``, the best candidate evaluated in any iteration, or
        ``'mean'``, the sampling distribution's mean after the last refit (as PETS does).

    Returns:
      ``Planner(init, plan)``: ``init() -> ICEMState`` and
      ``plan(state, key, obs, objective) -> (actions[H, A], state, PlanInfo)``. ``actions`` is
      the best candidate seen in any iteration (or the final mean); the new state holds it and
      the kept elites, shifted one step (last action repeated). The std is reset to ``init_std``
      on every call. ``plan(..., extra=E[M, H, A])`` adds the caller's candidates (clipped) to
      every iteration's population; ``PlanInfo.policy_weight`` is then 1 when the returned best
      candidate came from them (directly, or as an elite kept from one in an earlier iteration
      or call: the state tracks the kept elites' origin), 0 otherwise, or with
      ``execute='mean'`` the share of the last refit's elites that came from them.
    """
    horizon = check_int("horizon", horizon)
    population = check_int("population", population)
    elites = check_int("elites", elites)
    if elites > population:
        raise ValueError(f"elites must be <= population, got elites={elites} > {population}")
    iterations = check_int("iterations", iterations)
    beta = check_float("beta", beta)
    decay = check_float("decay", decay, low=1.0)
    keep_elites = check_float("keep_elites", keep_elites, low=0.0, high=1.0)
    momentum = check_float("momentum", momentum, low=0.0, high=1.0, high_open=True)
    penalty = check_float("violation_penalty", violation_penalty, low=0.0)
    if execute not in ("best", "mean"):
        raise ValueError(f"execute must be 'best' or 'mean', got {execute!r}")
    lo, hi = check_bounds(low, high)
    act_dim = lo.shape[0]
    std0 = check_std("init_std", init_std, (hi - lo) / 4)
    std_min = check_std("min_std", min_std, 1e-3 * (hi - lo))
    mid = (lo + hi) / 2
    n_keep = int(round(keep_elites * elites))
    sizes = tuple(
        min(population, max(int(population / decay**i), 2 * elites)) for i in range(iterations)
    )

    def init() -> ICEMState:
        return ICEMState(
            mean=jnp.broadcast_to(jnp.asarray(mid), (horizon, act_dim)),
            elites=jnp.broadcast_to(jnp.asarray(mid), (n_keep, horizon, act_dim)),
            elites_extra=jnp.zeros((n_keep,), bool),
        )

    def plan(state: ICEMState, key: PRNGKey, obs: Array, objective: Objective, extra=None):
        del obs  # the objective already knows the current observation
        check_plan_state("state.mean", state.mean, horizon, act_dim)
        if tuple(state.elites.shape) != (n_keep, horizon, act_dim):
            raise ValueError(
                f"state.elites has shape {tuple(state.elites.shape)}, expected "
                f"{(n_keep, horizon, act_dim)}; was the state made by another planner?"
            )
        if tuple(state.elites_extra.shape) != (n_keep,):
            raise ValueError(
                f"state.elites_extra has shape {tuple(state.elites_extra.shape)}, expected "
                f"{(n_keep,)}; was the state made by another planner?"
            )
        sample_key, eval_key = jax.random.split(key)
        # Noise for all iterations in one draw: each random-number call costs compile time.
        noise_all = colored_noise(sample_key, beta, (sum(sizes), horizon, act_dim))
        offsets = np.cumsum((0, *sizes))
        mean = jnp.clip(jnp.asarray(state.mean, jnp.float32), lo, hi)
        std = jnp.broadcast_to(jnp.asarray(std0), (horizon, act_dim))
        kept = jnp.clip(jnp.asarray(state.elites, jnp.float32), lo, hi)
        kept_extra = jnp.asarray(state.elites_extra, bool)  # the kept elites' origin
        elite_share = jnp.zeros((), jnp.float32)
        best = init_best(mean)
        mean_return = jnp.zeros((), jnp.float32)
        # A Python loop, unrolled under jit: the number of candidates changes per iteration
        # (decaying population, mean added in the last one), and lax.scan needs a fixed carry/
        # input shape. Padding to the largest size would waste the samples iCEM saves;
        # iterations are few (default 4), so the unrolled graph stays small.
        for i, n in enumerate(sizes):
            noise = noise_all[offsets[i] : offsets[i] + n]
            parts = [kept, jnp.clip(mean + std * noise, lo, hi)]
            if i == iterations - 1:
                parts.append(jnp.clip(mean, lo, hi)[None])
            own = jnp.concatenate(parts, axis=0)
            candidates = with_extra(own, extra, lo, hi)
            # the kept elites carry their origin; fresh samples and the mean are the planner's
            origin = extra_origin(own.shape[0], extra).at[:n_keep].set(kept_extra)
            scores, returns, violations = evaluate(objective, eval_key, candidates, penalty)
            best = update_best(best, candidates, scores, returns, violations, origin)
            elite, mean, std, idx = refit_elites(
                candidates, scores, elites, mean, std, momentum, std_min
            )
            kept, kept_extra = elite[:n_keep], origin[idx][:n_keep]
            elite_share = jnp.mean(origin[idx])
            mean_return = jnp.mean(returns)
        seq, info = elite_plan(
            objective, key, best, mean, mean_return, execute, lo, hi, elite_share
        )
        new_state = ICEMState(mean=shift(seq), elites=shift(kept), elites_extra=kept_extra)
        return seq, new_state, info

    return Planner(init=init, plan=plan)
