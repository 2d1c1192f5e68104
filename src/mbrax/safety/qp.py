"""A small box-constrained QP with soft inequality constraints, for safety filters.

Solves, for ``u`` in R^A (A small, 1-6) and ``K`` small (1-8) affine constraints,

    minimise    1/2 |u - u_nom|^2 + rho |s|^2
    subject to  G u >= b - s,   s >= 0,   low <= u <= high,

with one slack ``s_k`` per constraint. The slack makes the problem always feasible (given
``low <= high``); a positive slack means the constraint had to be relaxed.

It is a different problem class from iLQR's box-only QP (a general Hessian, bounds only, solved
by projected Newton in :func:`mbrax.planners.box_qp.box_qp`, the package's one box-only solver):
here the Hessian is the identity and the general constraints carry the difficulty, so there is
no projected-Newton iteration; the box enters the interior point solve and the crossover below.

Method, all in float64 (inside ``jax.enable_x64(True)``, whatever the caller's mode; the results
are cast back to the caller's dtype):

1. An interior point solve with ``qpax.solve_qp`` (a primal-dual predictor-corrector method) on
   the variables ``(u, t)``, ``t = sqrt(2 rho) s``, so that the objective is
   ``1/2 |u - u_nom|^2 + 1/2 |t|^2`` (identity Hessian) and the constraints are
   ``G u + t / sqrt(2 rho) >= b`` and the box (``t >= 0`` holds at the optimum anyway and is
   left out). qpax floors its slacks and multipliers at ``sqrt(eps)`` and tests an absolute
   tolerance, so the problem handed to it is normalised: centred at ``u_nom`` and divided by an
   upper bound on the size of the solution (``sqrt(2 f)`` for the objective value ``f`` of a
   feasible point, since ``1/2 |u* - u_nom|^2 + 1/2 |t*|^2 <= f``), the box shrunk to that
   radius around ``u_nom``, every constraint that cannot be active within it moved closer (both
   exact: the optimum lies strictly inside), and the rows scaled by ``(2 rho)^0.15`` (unscaled
   rows have multipliers up to ``2 rho s`` against gaps of order 1, and qpax's floor then stops
   it short of its tolerance; much larger rows slow its steps down). It runs twice: a coarse
   solve (tolerance 1e-3) gives a feasible point whose objective sets the scale of the fine
   solve (tolerance 1e-6 on the normalised problem), so that the scale is the solution's own
   rather than a bound inflated by ``rho``.
2. A crossover: an interior point solution says which constraints are active (multiplier larger
   than gap) and which coordinates sit on a bound; on that piece the problem is an
   equality-constrained quadratic, solved exactly (one ``A x A`` symmetric positive definite
   system, ``I + 2 rho G_C^T G_C`` on the free coordinates, ``C`` the constraints with a
   positive slack). Where constraints are nearly degenerate (multiplier and gap both small) or
   duplicated, the guess can be wrong, so more pieces are solved: every cut of the constraints
   ordered by the ratio multiplier / gap (such constraints sit next to each other in that
   order), and the guess with one constraint or one coordinate switched.
3. The KKT residual of every candidate (the interior point solutions and all crossover
   solutions, of both solves) is computed here, unscaled (``QPSolution.kkt``), and the candidate
   with the smallest residual relative to its tolerance among the converged ones is returned.

``converged`` is true when qpax reported convergence for the solve a candidate came from and
that candidate's residual is at most ``tol = (1e-6 + 64 eps (1 + 2 rho |G|_F^2)) * scale + 1e-12``
with ``scale = max(|u_nom|_inf, |u|_inf, |G^T dual|_inf)``: a relative 1e-6 in the magnitude of
the terms of the stationarity condition, plus the round-off of a backward-stable solve of the
crossover system (``eps`` of float64, ``|I + 2 rho G_C^T G_C| <= 1 + 2 rho |G|_F^2``). On the
optimum's piece the crossover solution is exact to round-off (residual ~1e-11 for
``rho = 1e4``), so ``converged`` false means that no candidate was the optimum: qpax hit
``iterations``, or the active set differs from its guess in a way none of the candidates covers.
On random problems with ``A <= 6``, ``K <= 8`` (feasible, infeasible, degenerate, duplicated
rows, far, scaled by 1e-3 and 1e3) that happened for about 1 in 20000 with ``rho = 1e4`` (mostly
qpax stalling until ``iterations``), 1 in 5000 with ``rho = 1e5`` and 1 in 400 with ``rho = 1e6``.

For ``K = 1`` the half-space projection (closed form) is used whenever it leaves the box
inactive; its residual is computed the same way and it counts as converged when that residual is
within the tolerance.
"""

from __future__ import annotations

import functools
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import qpax
from jax import lax
from jax.custom_batching import custom_vmap

from mbrax.types import Array


class QPSolution(NamedTuple):
    """Solution of the soft-constrained box QP.

    Attributes:
      u: the minimiser, [A], inside ``[low, high]``.
      slack: the slack per constraint, [K], ``max(b - G u, 0)`` (the smallest feasible one for
        ``u``, so ``(u, slack)`` is feasible by construction).
      dual: multipliers of the general constraints, [K], >= 0 (``2 rho slack`` at the optimum).
      kkt: the KKT residual of ``(u, slack)`` with the multipliers ``dual`` (general
        constraints) and ``mu_low, mu_high`` (box), in the units of ``u`` when the rows of ``G``
        have unit norm, not divided by anything: the largest of the stationarity residuals
        ``|u - u_nom - G^T dual - mu_low + mu_high|_inf`` and
        ``|2 rho slack - dual|_inf / sqrt(2 rho)`` (stationarity in ``t = sqrt(2 rho) slack``),
        the negative parts of the multipliers, and the complementarity
        ``max_i min(multiplier_i, gap_i)`` over all constraints (gap: ``G u + slack - b``,
        ``u - low``, ``high - u``). Primal feasibility holds by construction. 0 at the optimum.
        Computed in float64.
      converged: bool, the solve that produced ``u`` converged and ``kkt`` is within the
        tolerance of the module docstring.
      iterations: interior point iterations used (both solves).
    """

    u: Array
    slack: Array
    dual: Array
    kkt: Array
    converged: Array
    iterations: Array


# qpax's tolerances on the normalised problem (the coarse solve only sets the scale)
_COARSE_TOL, _FINE_TOL = 1e-3, 1e-6
_REL_TOL = 1e-6  # relative KKT tolerance of ``converged``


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
    the compiled program small.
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


def _argmin(v: Array) -> Array:
    """First index of the minimum of a 1-d array (``jnp.argmin`` of float64 fails to trace in
    an x64 context inside a jit traced in float32 mode)."""
    idx = jnp.arange(v.shape[0], dtype=jnp.int32)
    return jnp.min(jnp.where(v == jnp.min(v), idx, v.shape[0]))


def solve_qp(
    u_nom: Array,
    G: Array,
    b: Array,
    low: Array,
    high: Array,
    *,
    slack_weight: float = 1e4,
    iterations: int = 30,
) -> QPSolution:
    """Solve ``min 1/2|u - u_nom|^2 + rho|s|^2 s.t. G u >= b - s, s >= 0, low <= u <= high``.

    Args:
      u_nom: nominal point, [A].
      G: constraint matrix, [K, A].
      b: constraint right-hand side, [K].
      low, high: box bounds, [A] (or broadcastable), ``low <= high`` (may be infinite).
      slack_weight: ``rho > 0``, the weight of the squared slack.
      iterations: the iteration cap of each of the two interior point solves; static. When it
        is hit, ``converged`` is false.

    Returns:
      ``QPSolution(u, slack, dual, kkt, converged, iterations)`` in the dtype of ``u_nom`` (at
      least float32; the solve itself runs in float64). Works eagerly, under ``jax.jit`` (also
      one traced in float32 mode) and ``jax.vmap``.
    """
    u_nom = jnp.asarray(u_nom)
    dtype = jnp.result_type(u_nom.dtype, jnp.float32)
    # jnp.array copies: under an eager vmap of numpy float64 inputs the traced values keep their
    # float64 buffers unless materialised in the caller's dtype here
    u_nom = jnp.array(u_nom, dtype)
    G = jnp.array(G, dtype)
    b = jnp.array(b, dtype)
    low = jnp.array(jnp.broadcast_to(jnp.asarray(low, dtype), u_nom.shape), dtype)
    high = jnp.array(jnp.broadcast_to(jnp.asarray(high, dtype), u_nom.shape), dtype)
    if G.ndim != 2 or G.shape[1] != u_nom.shape[0] or b.shape != (G.shape[0],):
        raise ValueError(f"shapes: u_nom {u_nom.shape}, G {G.shape}, b {b.shape}")
    return _solver(iterations)(u_nom, G, b, low, high, jnp.asarray(slack_weight, dtype))


@functools.cache
def _solver(iterations: int):
    """The float64 solver as a function of arrays only, traced inside ``jax.enable_x64(True)``.

    It is a ``custom_vmap`` whose batching rule also enters the x64 context: a vmap applied later
    to a jaxpr holding the solver (a ``lax.scan`` or jitted function that calls it, batched
    after tracing) would otherwise re-trace its float64 operations in float32 mode.
    """
    inner = partial(_solve_qp64, iterations=iterations)

    @custom_vmap
    def solver(*args):
        with jax.enable_x64(True):
            return inner(*args)

    @solver.def_vmap
    def _rule(axis_size, in_batched, *args):
        args = [x if bt else jnp.broadcast_to(x, (axis_size,) + x.shape)
                for x, bt in zip(args, in_batched, strict=True)]  # fmt: skip
        with jax.enable_x64(True):
            out = jax.vmap(inner)(*args)
        return out, jax.tree.map(lambda _: True, out)

    return solver


@partial(jax.jit, static_argnames=("iterations",))
def _solve_qp64(u_nom, G, b, low, high, slack_weight, *, iterations: int) -> QPSolution:
    dtype = u_nom.dtype
    f64 = jnp.float64
    u_nom, G, b, low, high, rho = (x.astype(f64) for x in (u_nom, G, b, low, high, slack_weight))
    a, k = u_nom.shape[0], G.shape[0]
    two_rho = 2.0 * rho
    c = jnp.sqrt(two_rho)
    eye = jnp.eye(a, dtype=f64)

    def objective(u):  # the objective with the smallest feasible slack for u
        r = jnp.maximum(b - G @ u, 0.0)
        return 0.5 * jnp.sum((u - u_nom) ** 2) + 0.5 * two_rho * jnp.sum(r * r)

    # -- the interior point solves -------------------------------------------------------------
    # row scale, between 1 (multipliers up to 2 rho s against gaps of order 1) and
    # (2 rho)^(1/4) (the two balanced): large rows slow qpax's steps, unscaled ones let its
    # floor of sqrt(eps) on multipliers and gaps stop it short of the tolerance
    w = c**0.3
    gq = w * jnp.concatenate(
        [
            jnp.concatenate([-G, -jnp.eye(k, dtype=f64) / c], axis=1),
            jnp.concatenate([-eye, jnp.zeros((a, k), f64)], axis=1),
            jnp.concatenate([eye, jnp.zeros((a, k), f64)], axis=1),
        ]
    )
    n = a + k
    zero_eq = (jnp.zeros((0, n), f64), jnp.zeros((0,), f64))

    def ipm(f_bound, tol):
        """qpax on the problem centred at u_nom and normalised by the radius sqrt(2 f_bound)."""
        rad = 1.01 * jnp.sqrt(2.0 * f_bound) + 1e-9 * (1.0 + jnp.max(jnp.abs(u_nom)))
        # |u* - u_nom| <= sqrt(2 f*) < rad: a box of that radius is inactive at the optimum, and a
        # constraint row can be moved up to where it is still inactive over the whole box
        lo = jnp.maximum(low, u_nom - rad) - u_nom
        hi = jnp.minimum(high, u_nom + rad) - u_nom
        beta = b - G @ u_nom
        beta = jnp.maximum(beta, jnp.sum(jnp.minimum(G * lo, G * hi), axis=1) - rad)
        h = w * jnp.concatenate([-beta, -lo, hi]) / rad
        x, s, z, _, conv, it = qpax.solve_qp(
            jnp.eye(n, dtype=f64), jnp.zeros((n,), f64), *zero_eq, gq, h,
            solver_tol=tol, max_iter=iterations,
        )  # fmt: skip
        u = u_nom + rad * x[:a]
        # back to the problem's units: constraint gaps and multipliers per row
        return u, rad * s / w, rad * w * z, conv == 1, it

    def solve(f_bound, tol):
        u, s, z, ok, it = ipm(f_bound, tol)
        f = objective(jnp.clip(u, low, high))
        return jnp.where(f < f_bound, f, f_bound), (u, s, z, ok, it)

    # coarse, then fine (one compiled copy of the solver); stacked [fine, coarse]
    _, (U_ip, S_ip, Z_ip, ok_ip, it_ip) = lax.scan(
        solve, objective(jnp.clip(u_nom, low, high)), jnp.array([_COARSE_TOL, _FINE_TOL], f64)
    )
    U_ip, S_ip, Z_ip, ok_ip = (x[::-1] for x in (U_ip, S_ip, Z_ip, ok_ip))

    # -- crossover: exact solutions on the pieces the interior point solutions point to --------
    def patterns(u, s, z):
        """Active sets to try: every cut of the constraints ordered by multiplier / gap (the
        interior point guess is the cut at 1; near-degenerate or duplicated constraints sit
        next to each other in that order), and the guess with one constraint or one coordinate
        switched."""
        m = k + 2 * a
        tiny = jnp.finfo(f64).tiny
        lr = jnp.log(jnp.maximum(z, tiny)) - jnp.log(jnp.maximum(s, tiny))
        rank = jnp.zeros((m,), jnp.int32).at[jnp.argsort(-lr)].set(jnp.arange(m, dtype=jnp.int32))
        cut = rank[None, :] < jnp.arange(m + 1)[:, None]  # [m + 1, m]
        guess = lr > 0
        flip_rows = jnp.eye(m, dtype=bool)[:k]  # one constraint switched
        # one coordinate switched: off its bound, or onto its nearer bound
        g_low, g_high = guess[k : k + a], guess[k + a :]
        on = g_low | g_high
        nearer_low = u - low <= high - u
        j = jnp.arange(a)
        flip_coords = jnp.zeros((a, m), bool)
        flip_coords = flip_coords.at[j, k + j].set(jnp.where(on, g_low, nearer_low))
        flip_coords = flip_coords.at[j, k + a + j].set(jnp.where(on, g_high, ~nearer_low))
        act = jnp.concatenate([cut, guess[None] ^ flip_rows, guess[None] ^ flip_coords])
        pen, act_low, act_high = act[:, :k], act[:, k : k + a], act[:, k + a :]
        # a coordinate on both bounds: the one with the larger ratio
        low_first = lr[k : k + a] >= lr[k + a :]
        both = act_low & act_high
        return pen, act_low & ~(both & ~low_first), act_high & ~(both & low_first)

    def crossover(pen, at_low, at_high):
        act = pen.astype(f64)
        hess = eye + two_rho * (G.T * act) @ G
        rhs = u_nom + two_rho * G.T @ jnp.where(pen, b, 0.0)
        fixed = at_low | at_high
        u_b = jnp.where(at_low, low, jnp.where(at_high, high, 0.0))
        rhs = jnp.where(fixed, u_b, rhs - hess @ u_b)
        hm = jnp.where(fixed[:, None] | fixed[None, :], eye, hess)
        u = jnp.clip(jnp.where(fixed, u_b, _spd_solve(hm, rhs)), low, high)
        lam = two_rho * jnp.maximum(b - G @ u, 0.0)
        grad = u - u_nom - G.T @ lam
        return u, lam, jnp.where(at_low, grad, 0.0), jnp.where(at_high, -grad, 0.0)

    pats = jax.vmap(patterns)(U_ip, S_ip, Z_ip)  # [2, P, .]
    n_pat = pats[0].shape[1]
    pats = tuple(p.reshape((2 * n_pat,) + p.shape[2:]) for p in pats)
    u_ip = jnp.clip(U_ip, low, high)
    cands = [
        jax.vmap(crossover)(*pats),
        (u_ip, Z_ip[:, :k], Z_ip[:, k : k + a], Z_ip[:, k + a :]),
    ]
    from_ok = jnp.concatenate([jnp.repeat(ok_ip, n_pat), ok_ip])
    if k == 1:
        uh, sh, lh = halfspace_projection(u_nom, G[0], b[0], slack_weight=rho)
        inside = jnp.all((uh >= low) & (uh <= high)) & jnp.all((u_nom >= low) & (u_nom <= high))
        zeros = jnp.zeros((1, a), f64)
        cands.insert(0, (uh[None], lh[None, None], zeros, zeros))
        from_ok = jnp.concatenate([inside[None], from_ok])
    U, LAM, ML, MH = (jnp.concatenate(x) for x in zip(*cands, strict=True))

    def kkt(u, lam, ml, mh):
        s = jnp.maximum(b - G @ u, 0.0)
        mult = jnp.concatenate([lam, ml, mh])
        gaps = jnp.concatenate([G @ u + s - b, u - low, high - u])
        parts = jnp.stack(
            [
                jnp.max(jnp.abs(u - u_nom - G.T @ lam - ml + mh)),
                jnp.max(jnp.abs(two_rho * s - lam)) / c,
                jnp.max(jnp.maximum(-mult, 0.0)),
                jnp.max(jnp.minimum(jnp.maximum(mult, 0.0), jnp.maximum(gaps, 0.0))),
            ]
        )
        finite = jnp.all(jnp.isfinite(u)) & jnp.all(jnp.isfinite(mult))
        r = jnp.where(finite & jnp.all(jnp.isfinite(parts)), jnp.max(parts), jnp.inf)
        scale = jnp.max(jnp.abs(jnp.concatenate([u, u_nom, G.T @ lam])))
        tol = (_REL_TOL + 64 * jnp.finfo(f64).eps * (1.0 + two_rho * jnp.sum(G * G))) * scale
        return r, jnp.where(finite, tol + 1e-12, 0.0)

    res, tol = jax.vmap(kkt)(U, LAM, ML, MH)
    ok = from_ok & (res <= tol)
    rel = res / jnp.maximum(tol, 1e-300)
    best = jnp.where(jnp.any(ok), _argmin(jnp.where(ok, rel, jnp.inf)), _argmin(rel))
    if k == 1:  # the closed form wherever it applies
        best = jnp.where(ok[0], 0, best)
    u = U[best]
    return QPSolution(
        u=u.astype(dtype),
        slack=jnp.maximum(b - G @ u, 0.0).astype(dtype),
        dual=LAM[best].astype(dtype),
        kkt=res[best].astype(dtype),
        converged=ok[best],
        iterations=jnp.sum(it_ip).astype(jnp.int32),
    )
