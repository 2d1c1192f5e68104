"""A small box-constrained QP with soft inequality constraints, for safety filters.

Solves, for ``u`` in R^A (A small, 1-6) and ``K`` small (1-8) affine constraints,

    minimise    1/2 |u - u_nom|^2 + rho |s|^2
    subject to  G u >= b - s,   s >= 0,   low <= u <= high,

with one slack ``s_k`` per constraint. The slack makes the problem always feasible (given
``low <= high``); a positive slack means the constraint had to be relaxed.

Method: projected Newton (Bertsekas 1982, "Projected Newton methods for optimization problems
with simple constraints") on the primal with the slack eliminated,

    F(u) = 1/2 |u - u_nom|^2 + rho |max(b - G u, 0)|^2   over the box low <= u <= high,

a strongly convex, piecewise-quadratic C^1 function of ``u`` alone, with gradient
``u - u_nom - 2 rho G^T max(b - G u, 0)`` and generalised Hessian ``I + 2 rho G_a^T G_a`` (``G_a``:
the rows of the violated constraints). At the optimum ``s = max(b - G u, 0)`` and the
multipliers are ``2 rho s``. The method runs a fixed number of Newton steps (``lax.fori_loop``)
from ``clip(u_nom)``, with an Armijo backtracking along the projection arc (all trial steps
evaluated at once); each step is exact on a piece of the piecewise quadratic. In float64 it
reaches ~1e-11 on these small problems; in float32 the accuracy of ``u`` is ~1e-7 to ~3e-4
(worst for many constraints with a large slack weight, from round-off in ``2 rho (b - G u)``).

For ``K = 1`` the half-space projection (closed form) is used whenever it leaves the box
inactive; otherwise the Newton solution is used.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from mbrax.types import Array


class QPSolution(NamedTuple):
    """Solution of the soft-constrained box QP.

    Attributes:
      u: the minimiser, [A], inside ``[low, high]``.
      slack: the slack per constraint, [K], >= 0 (``G u >= b - slack``).
      dual: multipliers of the general constraints, [K], >= 0 (``slack = dual / (2 rho)``).
      kkt: projected-gradient residual ``|u - clip(u - grad F(u))|_inf`` scaled by
        ``1 / (1 + 2 rho |G|_F^2)`` (action units; 0 at the optimum).
    """

    u: Array
    slack: Array
    dual: Array
    kkt: Array


def halfspace_projection(
    u_nom: Array, g: Array, b: Array, *, slack_weight: float = 1e4
) -> tuple[Array, Array, Array]:
    """Closed-form solution of ``min 1/2|u - u_nom|^2 + rho s^2 s.t. g.u >= b - s, s >= 0``.

    With ``r = max(b - g.u_nom, 0)``: ``lam = 2 rho r / (1 + 2 rho |g|^2)``,
    ``u = u_nom + lam g`` and ``s = r / (1 + 2 rho |g|^2)``. No box bounds.

    Returns:
      ``(u[A], slack scalar, lam scalar)``.
    """
    two_rho = 2.0 * slack_weight
    r = jnp.maximum(b - g @ u_nom, 0.0)
    lam = two_rho * r / (1.0 + two_rho * (g @ g))
    return u_nom + lam * g, lam / two_rho, lam


def _spd_solve(a: Array, r: Array) -> Array:
    """Solve ``a x = r`` for a small symmetric positive definite ``a`` (Gauss-Jordan, no pivots).

    Elimination without pivoting is stable for SPD matrices; a ``fori_loop`` over the pivots keeps
    the compiled program small (cheaper to compile than a LAPACK-backed solve).
    """
    n = a.shape[0]

    def body(i, ar):
        a, r = ar
        row, ri = a[i] / a[i, i], r[i] / a[i, i]
        col = a[:, i].at[i].set(0.0)
        a = a - col[:, None] * row[None, :]
        r = r - col * ri
        return a.at[i].set(row), r.at[i].set(ri)

    _, x = lax.fori_loop(0, n, body, (a, r))
    return x


@partial(jax.jit, static_argnames=("iterations", "backtracks"))
def solve_qp(
    u_nom: Array,
    G: Array,
    b: Array,
    low: Array,
    high: Array,
    *,
    slack_weight: float = 1e4,
    iterations: int = 50,
    backtracks: int = 24,
) -> QPSolution:
    """Solve ``min 1/2|u - u_nom|^2 + rho|s|^2 s.t. G u >= b - s, s >= 0, low <= u <= high``.

    Args:
      u_nom: nominal point, [A].
      G: constraint matrix, [K, A].
      b: constraint right-hand side, [K].
      low, high: box bounds, [A] (or broadcastable), ``low <= high``.
      slack_weight: ``rho > 0``, the weight of the squared slack.
      iterations: projected Newton steps (fixed, ``lax.fori_loop``); static.
      backtracks: number of trial step sizes ``1, 1/2, 1/4, ...`` of the Armijo search.

    Returns:
      ``QPSolution(u, slack, dual, kkt)``. Jitted (``iterations`` and ``backtracks`` static), so
      eager callers with the same shapes share one compilation; batch with ``jax.vmap``.
    """
    u_nom = jnp.asarray(u_nom)
    dtype = jnp.result_type(u_nom.dtype, jnp.float32)
    u_nom = u_nom.astype(dtype)
    G = jnp.asarray(G, dtype)
    b = jnp.asarray(b, dtype)
    low = jnp.broadcast_to(jnp.asarray(low, dtype), u_nom.shape)
    high = jnp.broadcast_to(jnp.asarray(high, dtype), u_nom.shape)
    if G.ndim != 2 or G.shape[1] != u_nom.shape[0] or b.shape != (G.shape[0],):
        raise ValueError(f"shapes: u_nom {u_nom.shape}, G {G.shape}, b {b.shape}")
    k = G.shape[0]
    two_rho = jnp.asarray(2.0, dtype) * slack_weight
    eye = jnp.eye(u_nom.shape[0], dtype=dtype)

    def objective(u):
        r = jnp.maximum(b - G @ u, 0.0)
        du = u - u_nom
        return 0.5 * du @ du + 0.5 * two_rho * r @ r

    def gradient(u):
        r = b - G @ u
        return u - u_nom - two_rho * G.T @ jnp.maximum(r, 0.0), r

    def residual(u):
        g, _ = gradient(u)
        return jnp.max(jnp.abs(u - jnp.clip(u - g, low, high)))

    ts = 0.5 ** jnp.arange(backtracks, dtype=dtype)

    def step(_, u):
        g, r = gradient(u)
        w = residual(u)
        eps = jnp.minimum(jnp.asarray(1e-3, dtype), w)
        binding = ((u <= low + eps) & (g > 0)) | ((u >= high - eps) & (g < 0))
        free = ~binding
        act = (r > 0).astype(dtype)
        hess = eye + two_rho * (G.T * act) @ G
        hm = jnp.where(free[:, None] & free[None, :], hess, eye)
        p_free = _spd_solve(hm, jnp.where(free, g, 0.0))
        p = jnp.where(free, p_free, g)
        cand = jnp.clip(u[None, :] - ts[:, None] * p[None, :], low, high)  # [T, A]
        fs = jax.vmap(objective)(cand)
        f0 = objective(u)
        pred = ts * jnp.sum(jnp.where(free, g * p, 0.0)) + jnp.sum(
            jnp.where(binding, g, 0.0)[None, :] * (u[None, :] - cand), axis=1
        )
        ok = f0 - fs >= 1e-4 * pred
        # Near the optimum with a large slack weight, float32 round-off can hide the decrease of
        # the objective; then fall back to the trial point with the smallest stationarity residual.
        ws = jax.vmap(residual)(cand)
        best = jnp.argmin(ws)
        idx = jnp.where(jnp.any(ok), jnp.argmax(ok), best)
        improves = jnp.any(ok) | (ws[best] < w)
        return jnp.where(improves, cand[idx], u)

    u = lax.fori_loop(0, iterations, step, jnp.clip(u_nom, low, high))
    s = jnp.maximum(b - G @ u, 0.0)
    lam = two_rho * s
    kkt = residual(u) / (1.0 + two_rho * jnp.sum(G * G))  # in action units

    if k == 1:
        u1, s1, lam1 = halfspace_projection(u_nom, G[0], b[0], slack_weight=slack_weight)
        inside = jnp.all((u1 >= low) & (u1 <= high)) & jnp.all((u_nom >= low) & (u_nom <= high))
        u = jnp.where(inside, u1, u)
        s = jnp.where(inside, s1[None], s)
        lam = jnp.where(inside, lam1[None], lam)
        kkt = jnp.where(inside, jnp.zeros_like(kkt), kkt)
    return QPSolution(u=u, slack=s, dual=lam, kkt=kkt)
