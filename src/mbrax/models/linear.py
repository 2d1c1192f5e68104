"""Linear dynamics models x' = A x + B u + c, fit by (regularised) least squares.

* :func:`fit_linear`: one global model from transitions (x, u, x').
* :func:`fit_time_varying`: a model per time step along a reference trajectory, from several
  rollouts near it (per-step least squares of the deviations, as in the helicopter work of
  Abbeel, Coates, Quigley & Ng): dx_{t+1} = A_t dx_t + B_t du_t + c_t with dx = x - x_ref.

The Jacobian linearisation of a known step function (for comparison, or as a prior to
regularise towards) is :func:`mbrax.planners.lqr.linearize`, whose result has the fields
``A, B, c`` of :class:`LinearModel` (at a point) or ``[T]``-leading ones (along a trajectory).

Ridge regularisation ``reg * |[A B] - [A0 B0]|^2`` pulls towards a prior model (zero by
default); the offset c is never regularised.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from mbrax.types import Array


class LinearModel(NamedTuple):
    """x' = A x + B u + c; with leading time axes [T] for a time-varying model."""

    A: Array  # [S, S]
    B: Array  # [S, A]
    c: Array  # [S]


class TimeVaryingLinearModel(NamedTuple):
    """x'_{t+1} = x_ref[t+1] + A_t (x - x_ref[t]) + B_t (u - u_ref[t]) + c_t, t < T."""

    A: Array  # [T, S, S]
    B: Array  # [T, S, A]
    c: Array  # [T, S]: the mean residual of the reference (zero for an exact reference)
    ref_xs: Array  # [T + 1, S]
    ref_us: Array  # [T, A]


def _ridge(z: Array, y: Array, reg: float, prior: Array | None, fit_bias: bool) -> Array:
    """W [F (+1), S] minimising |[z 1] W - y|^2 + reg |W_F - prior|^2 (bias unregularised)."""
    n, f = z.shape
    if fit_bias:
        z = jnp.concatenate([z, jnp.ones((n, 1), z.dtype)], axis=1)
    # Ridge rows sqrt(reg) (W_F - prior) = 0 (all zero, and harmless, when reg = 0).
    sq = jnp.sqrt(jnp.asarray(reg, z.dtype))
    rows = sq * jnp.eye(f, z.shape[1], dtype=z.dtype)
    target = jnp.zeros((f, y.shape[1]), y.dtype) if prior is None else sq * prior
    z = jnp.concatenate([z, rows], axis=0)
    y = jnp.concatenate([y, target], axis=0)
    w, *_ = jnp.linalg.lstsq(z, y)
    return w


def _split(w: Array, s: int, fit_bias: bool) -> LinearModel:
    wt = w.T  # [S, F (+1)]
    a, b = wt[:, :s], wt[:, s : w.shape[0] - int(fit_bias)]
    c = wt[:, -1] if fit_bias else jnp.zeros((wt.shape[0],), w.dtype)
    return LinearModel(A=a, B=b, c=c)


@partial(jax.jit, static_argnames=("fit_bias",))
def fit_linear(
    xs: Array,
    us: Array,
    xs_next: Array,
    *,
    reg: float = 0.0,
    prior: LinearModel | None = None,
    fit_bias: bool = True,
) -> LinearModel:
    """Least-squares A, B, c from transitions xs[N, S], us[N, A] -> xs_next[N, S].

    ``reg`` > 0 adds ridge regularisation of [A B] towards ``prior`` (or towards zero).
    Without regularisation the problem needs N >= S + A + 1 well-spread transitions.
    """
    xs, us, xs_next = jnp.asarray(xs), jnp.asarray(us), jnp.asarray(xs_next)
    s = xs.shape[-1]
    z = jnp.concatenate([xs, us], axis=1)
    p = None if prior is None else jnp.concatenate([prior.A, prior.B], axis=1).T
    return _split(_ridge(z, xs_next, reg, p, fit_bias), s, fit_bias)


def predict_linear(model: LinearModel, x: Array, u: Array) -> Array:
    """x' = A x + B u + c (x[..., S], u[..., A])."""
    return x @ model.A.T + u @ model.B.T + model.c


def rollout_linear(model: LinearModel, x0: Array, us: Array) -> Array:
    """States [T + 1, S] of the linear model from x0 under us[T, A]."""

    def one(x, u):
        x = predict_linear(model, x, u)
        return x, x

    _, xs = jax.lax.scan(one, x0, us)
    return jnp.concatenate([x0[None], xs], axis=0)


@jax.jit
def fit_time_varying(
    xs: Array,
    us: Array,
    *,
    ref_xs: Array | None = None,
    ref_us: Array | None = None,
    reg: float = 0.0,
    prior: LinearModel | None = None,
) -> TimeVaryingLinearModel:
    """Per-step least squares of the deviations of rollouts xs[N, T+1, S], us[N, T, A] from a
    reference (by default their mean): dx_{t+1} = A_t dx_t + B_t du_t + c_t.

    Needs N >= S + A + 1 rollouts whose deviations span the state and action space at every
    step (e.g. small random perturbations of the reference actions and initial state), or
    ``reg`` > 0 with a ``prior`` (a LinearModel with [T]-leading or shared A, B), e.g. the
    global fit or the linearisation of a nominal model along the reference
    (``mbrax.planners.lqr.linearize(f, ref_xs[:-1], ref_us)``).
    """
    xs, us = jnp.asarray(xs), jnp.asarray(us)
    ref_xs = jnp.mean(xs, axis=0) if ref_xs is None else jnp.asarray(ref_xs)
    ref_us = jnp.mean(us, axis=0) if ref_us is None else jnp.asarray(ref_us)
    dx = xs - ref_xs[None]  # [N, T+1, S]
    du = us - ref_us[None]  # [N, T, A]
    t_len, s = us.shape[1], xs.shape[-1]
    if prior is None:
        p = None
    else:
        p = jnp.concatenate([prior.A, prior.B], axis=-1)
        p = jnp.broadcast_to(p, (t_len, *p.shape[-2:])).transpose(0, 2, 1)

    def per_step(t, prior_t):
        z = jnp.concatenate([dx[:, t], du[:, t]], axis=1)
        return _ridge(z, dx[:, t + 1], reg, prior_t, True)

    ts = jnp.arange(t_len)
    w = jax.vmap(per_step)(ts, p) if p is not None else jax.vmap(lambda t: per_step(t, None))(ts)
    m = jax.vmap(lambda wt: _split(wt, s, True))(w)
    return TimeVaryingLinearModel(A=m.A, B=m.B, c=m.c, ref_xs=ref_xs, ref_us=ref_us)


def predict_time_varying(model: TimeVaryingLinearModel, t: Array, x: Array, u: Array) -> Array:
    """The state after step t from x, u: x_ref[t+1] + A_t dx + B_t du + c_t."""
    dx = x - model.ref_xs[t]
    du = u - model.ref_us[t]
    return model.ref_xs[t + 1] + model.A[t] @ dx + model.B[t] @ du + model.c[t]


def rollout_time_varying(model: TimeVaryingLinearModel, x0: Array, us: Array) -> Array:
    """States [T + 1, S] of the time-varying model from x0 under us[T, A] (T <= its horizon)."""

    def one(x, tu):
        t, u = tu
        x = predict_time_varying(model, t, x, u)
        return x, x

    _, xs = jax.lax.scan(one, x0, (jnp.arange(us.shape[0]), us))
    return jnp.concatenate([x0[None], xs], axis=0)


__all__ = [
    "LinearModel",
    "TimeVaryingLinearModel",
    "fit_linear",
    "fit_time_varying",
    "predict_linear",
    "predict_time_varying",
    "rollout_linear",
    "rollout_time_varying",
]
