"""The state-space system an estimator filters: ``x' = step(x, u) + w``, ``y = h(x) + v``.

A :class:`System` holds

- ``step(params, x[S], u[A]) -> (mean[S], Q[S, S])``: the next state's mean and the process
  noise covariance (given, or the model's predicted variance), with ``params`` an argument so a
  new model never recompiles a filter;
- ``h(x[S]) -> y[M]``: the noise-free measurement, and ``R[M, M]`` its noise covariance;
- ``angles`` / ``y_angles``: the components of the state / of the measurement that are angles.
  Their differences (innovations, deviations from a mean) are wrapped into ``[-pi, pi)`` and
  their means are circular, so a pole near ``+-pi`` does not break a filter.

Built from a plain ``f(x, u)`` (:func:`from_function`), a linear model (:func:`linear_system`,
params a :class:`mbrax.models.linear.LinearModel`) or any model of the model contract
(:func:`from_model`: the ensemble, the GP, the physics model; its members moment-matched).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mbrax.models.base import Model
from mbrax.types import Array, PyTree


class System(NamedTuple):
    """What an estimator filters (see the module docstring)."""

    step: Callable[[PyTree, Array, Array], tuple[Array, Array]]
    h: Callable[[Array], Array]
    R: Array  # [M, M]
    angles: tuple[int, ...] = ()
    y_angles: tuple[int, ...] = ()


def wrap(a: Array) -> Array:
    """An angle in ``[-pi, pi)``."""
    return jnp.mod(a + jnp.pi, 2.0 * jnp.pi) - jnp.pi


def _mask(n: int, idx: tuple[int, ...]) -> np.ndarray:
    m = np.zeros(n, bool)
    m[list(idx)] = True
    return m


def diff(a: Array, b: Array, idx: tuple[int, ...]) -> Array:
    """``a - b`` (along the last axis) with the components ``idx`` wrapped (angles)."""
    d = a - b
    if not idx:
        return d
    return jnp.where(_mask(d.shape[-1], idx), wrap(d), d)


def weighted_mean(xs: Array, w: Array, idx: tuple[int, ...], ref: Array | None = None) -> Array:
    """``sum_i w_i xs_i`` over ``xs[N, S]``, circular in the components ``idx``: there the mean
    of ``xs - ref`` wrapped, added to ``ref`` (default ``xs[0]``), so it stays within pi of it
    (a mean that follows a turning pole instead of jumping at +-pi)."""
    lin = w @ xs
    if not idx:
        return lin
    ref = xs[0] if ref is None else ref
    d = xs - ref
    circ = ref + jnp.arctan2(w @ jnp.sin(d), w @ jnp.cos(d))
    return jnp.where(_mask(xs.shape[-1], idx), circ, lin)


def weighted_cov(xs: Array, mean: Array, w: Array, idx: tuple[int, ...]) -> Array:
    """``sum_i w_i d_i d_i^T`` with ``d_i = xs_i - mean`` (angles wrapped)."""
    d = diff(xs, mean, idx)
    return (w[:, None] * d).T @ d


def symmetric(p: Array) -> Array:
    return 0.5 * (p + p.T)


def finite(*xs: Array) -> Array:
    """Whether every entry of every array is finite (a bool scalar)."""
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in xs]))


def _as_cov(q, n: int) -> Array:
    """A covariance from a scalar (times I), a diagonal [n] or a matrix [n, n]."""
    q = jnp.asarray(q, jnp.float32)
    if q.ndim == 0:
        return q * jnp.eye(n, dtype=q.dtype)
    if q.ndim == 1:
        return jnp.diag(q)
    return q


def from_function(f: Callable[[Array, Array], Array], h: Callable[[Array], Array], *, Q, R,
                  state_dim: int, angles: tuple[int, ...] = (),
                  y_angles: tuple[int, ...] = ()) -> System:  # fmt: skip
    """The system of a plain ``f(x, u) -> x'`` (params unused: pass None), with the constant
    process noise covariance ``Q`` and measurement noise covariance ``R`` (a scalar times I, a
    diagonal or a matrix)."""
    q = _as_cov(Q, state_dim)
    r = _as_cov(R, jax.eval_shape(h, jnp.zeros(state_dim, jnp.float32)).shape[0])
    return System(lambda p, x, u: (f(x, u), q.astype(x.dtype)), h, r, tuple(angles),
                  tuple(y_angles))  # fmt: skip


def linear_system(H: Array, *, Q, R) -> System:
    """``x' = A x + B u + c + w``, ``y = H x + v`` with params a ``LinearModel(A, B, c)``."""
    H = jnp.asarray(H, jnp.float32)
    s, m = H.shape[1], H.shape[0]
    q, r = _as_cov(Q, s), _as_cov(R, m)
    return System(lambda p, x, u: (p.A @ x + p.B @ u + p.c, q.astype(x.dtype)),
                  lambda x: H.astype(x.dtype) @ x, r)  # fmt: skip


def from_model(model: Model, h: Callable[[Array], Array], *, R, Q=None,
               to_obs: Callable[[Array], Array] | None = None,
               from_obs: Callable[[Array], Array] | None = None, state_dim: int | None = None,
               angles: tuple[int, ...] = (), y_angles: tuple[int, ...] = ()) -> System:  # fmt: skip
    """The system of a model of the model contract (params with the member axis ``[E, ...]``).

    The model predicts observations; ``to_obs(x)`` / ``from_obs(obs)`` map the filtered state to
    and from them (default: the state is the observation, e.g. a task's ``observe`` and
    ``state_from_obs``). The members are moment-matched: the mean over them, and ``Q`` (None)
    the mean predicted variance plus the variance of the members' means (the epistemic part),
    mapped to the state through the Jacobian of ``from_obs``; or a given constant ``Q``.
    """
    to_obs = (lambda x: x) if to_obs is None else to_obs
    from_obs = (lambda o: o) if from_obs is None else from_obs
    s = model.obs_dim if state_dim is None else state_dim
    q_given = None if Q is None else _as_cov(Q, s)
    r = _as_cov(R, jax.eval_shape(h, jnp.zeros(s, jnp.float32)).shape[0])

    def step(params, x, u):
        pred = jax.vmap(lambda p: model.predict(p, to_obs(x), u))(params)
        mean_obs = jnp.mean(pred.mean, axis=0)
        mean = from_obs(mean_obs).astype(x.dtype)
        if q_given is not None:
            return mean, q_given.astype(x.dtype)
        var = jnp.mean(pred.var, axis=0) + jnp.var(pred.mean, axis=0)
        J = jax.jacfwd(from_obs)(mean_obs)
        return mean, symmetric((J * var) @ J.T).astype(x.dtype)

    return System(step, h, r, tuple(angles), tuple(y_angles))


__all__ = ["System", "diff", "finite", "from_function", "from_model", "linear_system",
           "symmetric", "weighted_cov", "weighted_mean", "wrap"]  # fmt: skip
