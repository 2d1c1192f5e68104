"""Helpers shared by the sampling planners: validation, bounds, shifting and ranking.

Everything here is either plain Python run once in a factory (validation, bound parsing) or a
small pure JAX function used inside ``plan`` (shifting, scoring, picking the best candidate).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from numbers import Integral, Real
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from mbrax.types import Array, Objective, PlanInfo, PRNGKey

DEFAULT_VIOLATION_PENALTY = 1e3
"""Default cost of one predicted constraint breach, subtracted from the return when ranking.

It is large against typical per-step rewards of order one summed over a horizon of tens of
steps, so a feasible candidate beats an infeasible one unless the return gap is huge, while
staying finite: among candidates that all violate, fewer violations still ranks higher.
"""

REEVALUATE_SALT = 0x5EED  # folded into a planning call's key for the returned plan's evaluation

# Score given to candidates whose return or violation count is NaN: the worst finite float32,
# so they are never ranked first and softmax weights stay well defined.
_WORST = float(-np.finfo(np.float32).max)


def check_int(name: str, value: object, *, minimum: int = 1) -> int:
    """Return ``value`` as an int, or raise ``ValueError`` if it is not an integer >= minimum."""
    if isinstance(value, bool) or not isinstance(value, Integral):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def check_float(
    name: str,
    value: object,
    *,
    low: float = -math.inf,
    high: float = math.inf,
    low_open: bool = False,
    high_open: bool = False,
) -> float:
    """Return ``value`` as a float, or raise ``ValueError`` if it is outside the interval."""
    if isinstance(value, bool) or not isinstance(value, Real) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    value = float(value)
    too_low = value <= low if low_open else value < low
    too_high = value >= high if high_open else value > high
    if too_low or too_high:
        lb = "(" if low_open else "["
        rb = ")" if high_open else "]"
        raise ValueError(f"{name} must lie in {lb}{low}, {high}{rb}, got {value}")
    return value


def check_bounds(low: Sequence[float] | Array, high: Sequence[float] | Array):
    """Parse action bounds into float32 numpy arrays of shape [A], checking low <= high."""
    lo = np.asarray(low, dtype=np.float32)
    hi = np.asarray(high, dtype=np.float32)
    if lo.ndim != 1 or hi.ndim != 1 or lo.shape != hi.shape or lo.size == 0:
        raise ValueError(
            f"low and high must be non-empty 1-d sequences of equal length, got shapes "
            f"{lo.shape} and {hi.shape}"
        )
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ValueError("low and high must be finite")
    if np.any(lo > hi):
        raise ValueError(f"low must be <= high elementwise, got low={lo} and high={hi}")
    return lo, hi


def check_std(name: str, value: object, default: np.ndarray) -> np.ndarray:
    """Parse a per-action-dimension std (scalar or [A]) into float32 [A]; None means default."""
    if value is None:
        return default.astype(np.float32)
    std = np.asarray(value, dtype=np.float32)
    if std.ndim == 0:
        std = np.full(default.shape, std, dtype=np.float32)
    if std.shape != default.shape:
        raise ValueError(f"{name} must be a scalar or have shape {default.shape}, got {std.shape}")
    if not np.all(np.isfinite(std)) or np.any(std < 0):
        raise ValueError(f"{name} must be finite and >= 0, got {std}")
    return std


def check_plan_state(name: str, seq: Array, horizon: int, act_dim: int) -> None:
    """Raise ``ValueError`` (at trace time) if a warm-start sequence has the wrong shape."""
    if tuple(seq.shape) != (horizon, act_dim):
        raise ValueError(
            f"{name} has shape {tuple(seq.shape)} but this planner expects "
            f"(horizon, act_dim) = {(horizon, act_dim)}; was the state made by another planner?"
        )


def shift(seq: Array) -> Array:
    """Shift a plan one step forward: ``[a_0, ..., a_{H-1}] -> [a_1, ..., a_{H-1}, a_{H-1}]``.

    The freed last step repeats the last action (rather than the bounds' midpoint): for smooth
    control tasks the last planned action is a better guess for the following step than a fixed
    default. Works on [H, A] and on batches [..., H, A] (time is axis -2).
    """
    return jnp.concatenate([seq[..., 1:, :], seq[..., -1:, :]], axis=-2)


def evaluate(
    objective: Objective, key: PRNGKey, actions: Array, penalty: float
) -> tuple[Array, Array, Array]:
    """Evaluate candidates and score them for ranking.

    actions[N, H, A] -> (scores[N], returns[N], violations[N]), float32, with
    ``scores = returns - penalty * violations``; NaN scores become the worst finite float32.
    """
    returns, violations = objective(key, actions)
    returns = jnp.asarray(returns, jnp.float32)
    violations = jnp.asarray(violations, jnp.float32)
    n = actions.shape[0]
    if returns.shape != (n,) or violations.shape != (n,):
        raise ValueError(
            f"objective must return (returns[{n}], violations[{n}]) for actions of shape "
            f"{tuple(actions.shape)}, got shapes {tuple(returns.shape)} and "
            f"{tuple(violations.shape)}"
        )
    scores = returns - penalty * violations
    scores = jnp.where(jnp.isnan(scores), _WORST, scores)
    return scores, returns, violations


def with_extra(candidates: Array, extra: Array | None, lo, hi) -> Array:
    """``candidates[N, H, A]`` followed by the caller's ``extra[M, H, A]`` candidates (e.g. a
    learned policy's actions along a model rollout), clipped to the bounds; unchanged when
    ``extra`` is None."""
    if extra is None:
        return candidates
    if extra.ndim != 3 or extra.shape[1:] != candidates.shape[1:]:
        raise ValueError(
            f"extra candidates must have shape [M, {candidates.shape[1]}, "
            f"{candidates.shape[2]}], got {tuple(extra.shape)}"
        )
    extra = jnp.clip(jnp.asarray(extra, candidates.dtype), lo, hi)
    return jnp.concatenate([candidates, extra], axis=0)


def extra_origin(n: int, extra: Array | None) -> Array:
    """bool[N + M]: which rows of ``with_extra(candidates[N], extra[M])`` are the caller's
    (the last ``M``; none without ``extra``). Shapes are static, so this is a constant."""
    m = 0 if extra is None else extra.shape[0]
    return jnp.concatenate([jnp.zeros((n,), bool), jnp.ones((m,), bool)])


def reevaluate(objective: Objective, key: PRNGKey, seq: Array) -> tuple[Array, Array]:
    """``(return, violations)`` of one plan ``seq[H, A]`` under its own draw of the model's
    randomness: an unbiased estimate of the returned plan's predicted return, unlike the best
    score of the ranking, which is the maximum over many noisy draws.

    ``key`` is the planning call's key; the draw uses ``fold_in(key, REEVALUATE_SALT)``, a key
    the planner's own splits of ``key`` never produce, so the ranking is unchanged by it.
    """
    key = jax.random.fold_in(key, REEVALUATE_SALT)
    returns, violations = objective(key, seq[None])
    return jnp.asarray(returns, jnp.float32)[0], jnp.asarray(violations, jnp.float32)[0]


def elite_plan(
    objective: Objective,
    key: PRNGKey,
    best: Best,
    mean: Array,
    mean_return: Array,
    execute: str,
    lo: np.ndarray,
    hi: np.ndarray,
    elite_share: Array,
) -> tuple[Array, PlanInfo]:
    """The plan a cross-entropy planner (CEM, iCEM) returns and its ``PlanInfo``: the best
    candidate evaluated (``execute='best'``) or the final sampling mean (``'mean'``, whose
    violations are then those of its re-evaluation), re-evaluated under a key of its own.

    ``policy_weight`` is, for ``'best'``, 1 when the best candidate came from the caller's
    extra rows (``best.extra``), else 0; for ``'mean'``, ``elite_share``, the share of the last
    refit's elites that came from them."""
    seq = best.seq if execute == "best" else jnp.clip(mean, lo, hi)
    plan_ret, plan_viol = reevaluate(objective, key, seq)
    weight = best.extra if execute == "best" else elite_share
    info = PlanInfo(
        best_return=best.ret,
        mean_return=mean_return,
        violations=best.violations if execute == "best" else plan_viol,
        plan_return=plan_ret,
        plan_violations=plan_viol,
        policy_weight=jnp.asarray(weight, jnp.float32),
    )
    return seq, info


def refit_elites(
    candidates: Array,
    scores: Array,
    n_elites: int,
    mean: Array,
    std: Array,
    momentum: float,
    std_min: Array,
) -> tuple[Array, Array, Array, Array]:
    """The cross-entropy refit shared by CEM and iCEM: the top ``n_elites`` candidates[N, H, A]
    by score (best first), and the sampling Gaussian smoothed towards their mean and std,
    ``momentum * old + (1 - momentum) * new``, the std floored at ``std_min``.

    Returns ``(elites[K, H, A], mean[H, A], std[H, A], idx[K])``, ``idx`` the elites' rows in
    ``candidates`` (to carry per-candidate flags along with them).
    """
    _, idx = lax.top_k(scores, n_elites)  # sorted, best first
    elite = candidates[idx]
    mean = momentum * mean + (1 - momentum) * jnp.mean(elite, axis=0)
    std = momentum * std + (1 - momentum) * jnp.std(elite, axis=0)
    return elite, mean, jnp.maximum(std, std_min), idx


class Best(NamedTuple):
    """The best candidate seen so far in one planning call."""

    seq: Array  # [H, A]
    score: Array  # [] penalised return used for ranking
    ret: Array  # [] raw predicted return
    violations: Array  # [] predicted violations
    extra: Array  # [] bool: it came from the caller's extra candidates


def init_best(seq: Array) -> Best:
    """A tracker holding ``seq`` with score -inf, so the first evaluated candidate replaces it."""
    ninf = jnp.array(-jnp.inf, jnp.float32)
    return Best(seq, ninf, ninf, jnp.zeros((), jnp.float32), jnp.zeros((), bool))


def update_best(
    best: Best,
    candidates: Array,
    scores: Array,
    returns: Array,
    violations: Array,
    origin: Array | None = None,
) -> Best:
    """Keep the better of ``best`` and the top-scoring row of ``candidates[N, H, A]``;
    ``origin`` (bool[N], default all False) marks the rows that came from extra candidates."""
    i = jnp.argmax(scores)
    better = scores[i] > best.score
    extra = jnp.zeros((), bool) if origin is None else origin[i]
    return Best(
        seq=jnp.where(better, candidates[i], best.seq),
        score=jnp.where(better, scores[i], best.score),
        ret=jnp.where(better, returns[i], best.ret),
        violations=jnp.where(better, violations[i], best.violations),
        extra=jnp.where(better, extra, best.extra),
    )


def parse_bounds(low, high, act_dim: int):
    """Bounds as float numpy [A] arrays (±inf when absent) and whether any is finite."""
    lo = np.full(act_dim, -np.inf) if low is None else np.asarray(low, np.float64)
    hi = np.full(act_dim, np.inf) if high is None else np.asarray(high, np.float64)
    lo, hi = np.broadcast_to(lo, (act_dim,)).copy(), np.broadcast_to(hi, (act_dim,)).copy()
    if lo.shape != (act_dim,) or hi.shape != (act_dim,):
        raise ValueError(f"low and high must be scalars or have shape ({act_dim},)")
    if np.any(np.isnan(lo)) or np.any(np.isnan(hi)) or np.any(lo > hi):
        raise ValueError(f"low must be <= high elementwise, got low={lo} and high={hi}")
    return lo, hi, bool(np.any(np.isfinite(lo)) or np.any(np.isfinite(hi)))
