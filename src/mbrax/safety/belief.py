"""The discrete-time CBF filter on a belief: safety under estimation error.

An estimator gives a Gaussian belief ``x_t ~ N(m, P)`` instead of the state. The filter acts on
the mean and tightens the barrier by the belief's spread. For a barrier ``h`` (one component
shown) the *confident barrier* of a belief is the lower confidence bound of ``h(x)``,

    h_k(m, P) = h(m) - k sqrt(grad_h(m)^T P grad_h(m)),     k = Phi^-1(c),

exact for an affine ``h`` and a Gaussian belief: then ``P(h(x) < 0) <= 1 - c`` wherever
``h_k >= 0`` (to first order for a curved ``h``). The filter enforces the discrete barrier
condition (Zeng, Zhang & Sreenath 2021) on it, between the belief now and the belief predicted
one step ahead under the action:

    h_k(F(m, u), P') >= (1 - gamma) h_k(m, P),     P' = F_x P F_x^T + Q,

so that the predicted state's barrier holds with confidence ``c`` and decays no faster than
``1 - gamma``. To first order ``h(F(x, u))`` has the std ``sqrt(J P J^T + g Q g^T)`` with
``J = d h(F(x, u)) / dx`` at the mean (the chain rule carries ``F_x``) and ``g = grad_h`` at the
predicted mean: that is what :func:`belief_margin_filter` adds to any model's own std of the
next barrier (through ``next_barrier(x, u) -> (mean, std)``, differentiable in ``x``), with one
confidence ``k`` for every Gaussian term. :func:`belief_model_filter` is the one of a known model
``x' = F(x, u) + w``, ``w ~ N(0, Q)``. The margin is the Gaussian analogue of the robust CBF's
``sum_i |dh/dx_i| D_i`` (:func:`mbrax.safety.cbf.disturbance_margin`), with the belief's
ellipsoid in place of a box; with ``P = Q = 0`` the filter is the plain one.

Build it inside the jitted step from the belief's covariance (an argument, like the params):
nothing recompiles as the covariance changes.
"""

from __future__ import annotations

from collections.abc import Callable
from statistics import NormalDist

import jax
import jax.numpy as jnp

from mbrax.safety.cbf import SafetyFilter, disturbance_margin
from mbrax.safety.learned import _bound, margin_filter
from mbrax.types import Array

Barrier = Callable[[Array], Array]
_EPS = 1e-12


def confidence_k(confidence: float | Array) -> float | Array:
    """``k = Phi^-1(confidence)``: the one-sided Gaussian quantile of the margin (0.5 -> 0); a
    traced confidence (a sweep under ``vmap``) gives a traced ``k``."""
    if isinstance(confidence, jax.core.Tracer):
        return jax.scipy.special.ndtri(confidence)
    if not 0.5 <= confidence < 1.0:
        raise ValueError(f"the belief filter's confidence must lie in [0.5, 1), got {confidence}")
    return NormalDist().inv_cdf(confidence)


def _vec(v: Array) -> Array:
    return jnp.atleast_1d(jnp.asarray(v))


def _spread(J: Array, P: Array) -> Array:
    """``diag(J P J^T)`` for ``J[K, S]``: the variance of each row's linear form."""
    return jnp.maximum(jnp.einsum("ks,st,kt->k", J, P, J), 0.0)


def confident_barrier(barrier: Barrier, cov: Array, k: float | Array) -> Barrier:
    """``m -> h(m) - k sqrt(grad_h^T P grad_h)``, [K]: the barrier's lower confidence bound at
    the belief ``N(m, cov)``."""
    hfun = lambda z: _vec(barrier(z))

    def lower(m):
        h, J = hfun(m), jax.jacfwd(hfun)(m)
        return h - k * jnp.sqrt(_spread(J, cov.astype(J.dtype)) + _EPS)

    return lower


def belief_margin_filter(
    next_barrier: Callable[[Array, Array], tuple[Array, Array]],
    *,
    barrier: Barrier,
    cov: Array,
    confidence: float = 0.999,
    **kwargs,
) -> SafetyFilter:
    """The filter on the belief ``N(x, cov)`` (see the module docstring) for a model that
    predicts the next barrier values from a state: ``next_barrier(x[S], u[A]) -> (mean[K],
    std[K])``, ``mean`` differentiable in ``x`` (its ``std`` the model's own: the process
    noise, an ensemble's disagreement). ``barrier(x) -> [K]`` reads the same state.
    ``filter(state, mean, u_nom)``; ``kwargs`` (``low``, ``high``, ``gamma``, ``offset``, ...)
    go to :func:`mbrax.safety.learned.margin_filter`."""
    if "kappa" in kwargs:
        raise TypeError("the belief filter's margin is set by its confidence, not kappa")
    k = confidence_k(confidence)
    cov = jnp.asarray(cov)

    def tightened(x, u):
        mean, std = next_barrier(x, u)
        J = jax.jacfwd(lambda z: _vec(next_barrier(z, u)[0]))(x)  # [K, S]
        var = _vec(std) ** 2 + _spread(J, cov.astype(J.dtype))
        return _vec(mean), jnp.sqrt(var + _EPS)

    return margin_filter(tightened, barrier=confident_barrier(barrier, cov, k), kappa=k, **kwargs)


def belief_model_filter(
    dynamics: Callable[[Array, Array], Array],
    *,
    barrier: Barrier,
    cov: Array,
    process_cov: Array | float = 0.0,
    confidence: float = 0.999,
    disturbance: float | Array = 0.0,
    **kwargs,
) -> SafetyFilter:
    """The filter on the belief ``N(x, cov)`` through a known model ``x' = dynamics(x, u) + w``,
    ``w ~ N(0, process_cov)`` (a scalar times I, or [S, S]): the filter of the oracle, or of a
    physical model, acting on an estimate. ``disturbance`` adds the robust margin of a bounded
    one (:func:`mbrax.safety.cbf.disturbance_margin`) at the predicted mean."""
    hfun = lambda z: _vec(barrier(z))
    dist = _bound(disturbance)

    def next_barrier(x, u):
        nxt = dynamics(x, u)
        Q = jnp.asarray(process_cov, nxt.dtype)
        Q = Q if Q.ndim == 2 else Q * jnp.eye(nxt.shape[-1], dtype=nxt.dtype)
        g, h = jax.jacfwd(hfun)(nxt), hfun(nxt)
        if dist is not None:
            h = h - disturbance_margin(hfun, nxt, dist)
        return h, jnp.sqrt(_spread(g, Q) + _EPS)

    return belief_margin_filter(next_barrier, barrier=barrier, cov=cov, confidence=confidence,
                                **kwargs)  # fmt: skip


__all__ = ["belief_margin_filter", "belief_model_filter", "confidence_k", "confident_barrier"]
