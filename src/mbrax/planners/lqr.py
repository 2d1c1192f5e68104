"""Linear-quadratic regulators: infinite-horizon DLQR, linearisation and time-varying LQR.

Conventions (shapes: ``S`` state size, ``A`` action size, ``H`` horizon):

* dynamics ``x_{t+1} = A x_t + B u_t``; stage cost ``x'Q x + 2 x'N u + u'R u`` (no factor 1/2),
  so the cost-to-go is ``V_t(x) = x'P_t x``;
* feedback ``u = -K x`` (``K`` is [A, S]).

Functions:

* :func:`dlqr` solves the discrete algebraic Riccati equation (DARE) by the structure-preserving
  doubling algorithm (SDA; Chu, Fan, Lin & Wang 2004, "Structure-preserving algorithms for
  periodic discrete-time algebraic Riccati equations"; convergence: Lin & Xu 2006, "Convergence
  analysis of structure-preserving doubling algorithms for Riccati-type matrix equations"):
  iteration ``k`` is worth ``2^k`` steps of the Riccati recursion, so it converges quadratically
  and a budget of 64 iterations covers any problem with a stabilising solution in practice.
* :func:`linearize` is the package's one linearisation of dynamics ``f(x, u)``: ``A``, ``B``
  and the affine offset ``c`` (:class:`Linearization`) at a point or along a trajectory, by
  ``jax.jacfwd``; iLQR's derivatives and TVLQR tracking use it.
* :func:`tvlqr` runs the finite-horizon, time-varying Riccati recursion backwards with
  ``lax.scan``, e.g. to track a reference ``(x_ref, u_ref)`` with
  ``u_t = u_ref_t - K_t (x_t - x_ref_t)`` on ``As, Bs, _ = linearize(f, x_ref[:-1], u_ref)``.

Precision: the infinite-horizon DARE can be ill-conditioned (closed-loop poles near the unit
circle), so :func:`dlqr` on concrete inputs always runs in float64, in numpy (no compilation,
independent of the JAX x64 setting), and returns numpy float64 arrays. Inside ``jit`` (traced
inputs) the same doubling runs in JAX in the inputs' dtype: float32 unless the caller enables
x64. :func:`tvlqr` is a
finite recursion, well conditioned for moderate horizons, and runs in the inputs' dtype.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from mbrax.types import Array


def _sym(m):
    return 0.5 * (m + m.swapaxes(-1, -2))


def _sda_init(xp, A, B, Q, R, N):
    """Starting matrices of the doubling: cross term removed, ``G0 = B R^-1 B'``, ``H0 = Q``."""
    if N is None:
        a0, h0 = A, Q
    else:
        r_inv_nt = xp.linalg.solve(R, N.T)
        a0, h0 = A - B @ r_inv_nt, Q - N @ r_inv_nt
    return a0, _sym(B @ xp.linalg.solve(R, B.T)), _sym(h0)


def _sda_step(xp, ak, gk, hk):
    """One doubling step (numpy or jax.numpy) and the relative change of ``H``.

    ``W = I + G H``, ``A' = A W^-1 A``, ``G' = G + A W^-1 G A'``, ``H' = H + A'H W^-1 A``;
    ``H_k -> P`` quadratically, ``A_k -> 0`` like the ``2^k``-th power of the closed loop.
    """
    w = xp.eye(ak.shape[0], dtype=ak.dtype) + gk @ hk
    w_inv_a = xp.linalg.solve(w, ak)
    w_inv_g = xp.linalg.solve(w, gk)
    a1 = ak @ w_inv_a
    g1 = _sym(gk + ak @ w_inv_g @ ak.T)
    h1 = _sym(hk + ak.T @ hk @ w_inv_a)
    err = xp.linalg.norm(h1 - hk) / xp.maximum(xp.linalg.norm(h1), 1e-30)
    return a1, g1, h1, err


def _gain(xp, A, B, R, N, P):
    rhs = B.T @ P @ A if N is None else B.T @ P @ A + N.T
    return xp.linalg.solve(R + B.T @ P @ B, rhs)


def _dare_numpy(A, B, Q, R, N, tol, max_iterations):
    a, g, h = _sda_init(np, A, B, Q, R, N)
    err = np.inf
    with np.errstate(all="ignore"):  # a diverging iteration is reported below
        for _ in range(max_iterations):
            try:
                a, g, h, err = _sda_step(np, a, g, h)
            except np.linalg.LinAlgError:
                err = np.nan
            if not np.isfinite(err) or err <= tol:
                break
    if not (np.isfinite(err) and err <= tol and np.all(np.isfinite(h))):
        raise ValueError(
            "the doubling iteration for the DARE did not converge: is (A, B) stabilisable and "
            "(A, Q) detectable, and R positive definite?"
        )
    return _gain(np, A, B, R, N, h), h


def _dare_jax(A, B, Q, R, N, tol, max_iterations):
    def cond(carry):
        return (carry[3] < max_iterations) & (carry[4] > tol)

    def body(carry):
        a, g, h, i, _ = carry
        a, g, h, err = _sda_step(jnp, a, g, h)
        return a, g, h, i + 1, err

    a0, g0, h0 = _sda_init(jnp, A, B, Q, R, N)
    inf = jnp.asarray(jnp.inf, A.dtype)
    _, _, p, _, _ = lax.while_loop(cond, body, (a0, g0, h0, jnp.int32(0), inf))
    return _gain(jnp, A, B, R, N, p), p


def dlqr(
    A: Array,
    B: Array,
    Q: Array,
    R: Array,
    N: Array | None = None,
    *,
    tol: float | None = None,
    max_iterations: int = 64,
) -> tuple[Array, Array]:
    """Infinite-horizon discrete-time LQR: the gain ``K`` of ``u = -K x`` and the DARE solution.

    Minimises ``sum_t x_t'Q x_t + 2 x_t'N u_t + u_t'R u_t`` subject to ``x_{t+1} = A x_t + B u_t``.
    ``P`` solves ``P = A'PA - (A'PB + N)(R + B'PB)^-1 (B'PA + N') + Q`` (the same equation as
    ``scipy.linalg.solve_discrete_are(A, B, Q, R, s=N)``) and ``K = (R + B'PB)^-1 (B'PA + N')``.

    Args:
      A: [S, S]; B: [S, A]; Q: [S, S] symmetric positive semi-definite; R: [A, A] symmetric
        positive definite; N: [S, A] cross term or ``None``. ``(A, B)`` must be stabilisable and
        ``(A - B R^-1 N', Q - N R^-1 N')`` detectable, so that a stabilising solution exists.
      tol: relative change of ``P`` (Frobenius) at which the doubling stops; default 1e-14 in
        float64 and 1e-6 in float32.
      max_iterations: cap on doubling steps (each doubles the horizon; 64 is plenty).

    Returns:
      ``(K[A, S], P[S, S])``, with the closed loop ``A - B K`` stable (spectral radius < 1).
      Concrete inputs (numpy or JAX arrays) are solved with numpy in float64 and come back as
      numpy float64 arrays, whatever the JAX x64 setting; ``ValueError`` if the iteration does
      not converge. Traced inputs (inside ``jit``/``vmap``) are solved with ``lax.while_loop``
      in their own dtype (float32 unless x64 is enabled) and come back as JAX arrays; there a
      problem without a stabilising solution shows up as NaN or a non-stabilising ``K``.
    """
    mats = (A, B, Q, R) + (() if N is None else (N,))
    if any(isinstance(m, jax.core.Tracer) for m in mats):
        dtype = jnp.result_type(*mats, jnp.float32)
        args = [jnp.asarray(m, dtype) for m in mats] + ([] if N is not None else [None])
        eps_tol = 1e-6 if jnp.finfo(dtype).bits <= 32 else 1e-14
        return _dare_jax(*args, eps_tol if tol is None else tol, max_iterations)
    args = [np.asarray(m, np.float64) for m in mats] + ([] if N is not None else [None])
    return _dare_numpy(*args, 1e-14 if tol is None else float(tol), max_iterations)


class Linearization(NamedTuple):
    """First-order (affine) model of ``dynamics`` about points ``(x, u)``: at each point

        dynamics(x', u') ≈ A x' + B u' + c,   i.e.   dynamics(x + dx, u + du) ≈ f + A dx + B du

    with ``f = dynamics(x, u)``, so ``c = f - A x - B u`` is the affine offset (not ``f``).
    Along a trajectory ``xs[T + 1], us[T]``, linearised at ``(xs[:-1], us)``, the residual of the
    deviation model ``dx_{t+1} = A_t dx_t + B_t du_t + r_t`` is
    ``r_t = A_t x_t + B_t u_t + c_t - x_{t+1}`` (zero up to round-off on a rollout of
    ``dynamics``). The leading axes ``[...]`` are those of the points: none for one point,
    ``[T]`` along a trajectory. The fields are named as in ``mbrax.models.linear.LinearModel``,
    so a linearisation serves as one (``predict_linear``, the ``prior`` of the fits).
    """

    A: Array  # [..., S, S]: d dynamics / dx
    B: Array  # [..., S, A]: d dynamics / du
    c: Array  # [..., S]: dynamics(x, u) - A x - B u


def linearize(dynamics: Callable[[Array, Array], Array], x: Array, u: Array) -> Linearization:
    """Jacobian linearisation of any JAX ``dynamics(x[S], u[A]) -> [S]`` (see
    :class:`Linearization` for the layout), at one point or at many.

    ``x[..., S]`` and ``u[..., A]`` share their leading axes, which are vmapped over: one point
    (``x[S], u[A]``) gives ``A[S, S], B[S, A], c[S]``; a trajectory (``xs[:-1], us``, [T]
    leading) gives ``As[T, S, S], Bs[T, S, A], cs[T, S]`` for :func:`tvlqr` or iLQR. ``A`` and
    ``B`` come from one ``jax.jacfwd`` (forward mode, ``S + A`` tangents), which also yields
    ``dynamics(x, u)``; unused fields cost nothing under ``jit``. Jit- and vmap-able.
    """
    x, u = jnp.asarray(x), jnp.asarray(u)
    if x.ndim < 1 or u.ndim < 1 or x.shape[:-1] != u.shape[:-1]:
        raise ValueError(f"x[..., S], u[..., A] need the same leading axes: {x.shape}, {u.shape}")

    def with_value(x, u):
        y = dynamics(x, u)
        return y, y

    def one(x, u):
        (a, b), fx = jax.jacfwd(with_value, argnums=(0, 1), has_aux=True)(x, u)
        return Linearization(a, b, fx - a @ x - b @ u)

    for _ in range(x.ndim - 1):
        one = jax.vmap(one)
    return one(x, u)


def tvlqr(
    As: Array,
    Bs: Array,
    Qs: Array,
    Rs: Array,
    Qf: Array,
    Ns: Array | None = None,
) -> tuple[Array, Array]:
    """Finite-horizon, time-varying LQR: the backward Riccati recursion with ``lax.scan``.

    Minimises ``sum_{t<H} x_t'Q_t x_t + 2 x_t'N_t u_t + u_t'R_t u_t + x_H'Qf x_H`` subject to
    ``x_{t+1} = A_t x_t + B_t u_t``; the optimal control is ``u_t = -K_t x_t`` with

        K_t = (R_t + B_t'P_{t+1}B_t)^-1 (B_t'P_{t+1}A_t + N_t')
        P_t = Q_t + A_t'P_{t+1}(A_t - B_t K_t) - N_t K_t,   P_H = Qf

    (``P_t`` is computed in the equivalent symmetric form
    ``Q + K'RK - NK - K'N' + (A - BK)'P(A - BK)``, which keeps it positive semi-definite).

    For tracking a reference ``(x_ref[H+1], u_ref[H])`` of nonlinear dynamics, take ``As, Bs``
    from ``linearize(dynamics, x_ref[:-1], u_ref)`` and apply
    ``u_t = u_ref_t - K_t (x_t - x_ref_t)``.

    Args:
      As: [H, S, S]; Bs: [H, S, A]; Qs: [H, S, S] or [S, S] (shared); Rs: [H, A, A] or [A, A];
        Qf: [S, S]; Ns: [H, S, A], [S, A] or ``None``.

    Returns:
      ``(Ks[H, A, S], Ps[H + 1, S, S])`` with ``Ps[H] = Qf``; runs in the inputs' dtype.
    """
    h, s, _ = As.shape
    a = Bs.shape[-1]
    dtype = jnp.result_type(As, Bs, Qs, Rs, Qf, jnp.float32)
    As, Bs = jnp.asarray(As, dtype), jnp.asarray(Bs, dtype)
    Qs = jnp.broadcast_to(jnp.asarray(Qs, dtype), (h, s, s))
    Rs = jnp.broadcast_to(jnp.asarray(Rs, dtype), (h, a, a))
    Qf = _sym(jnp.asarray(Qf, dtype))
    cross = Ns is not None
    Ns = jnp.broadcast_to(jnp.asarray(0.0 if Ns is None else Ns, dtype), (h, s, a))

    def step(p, inp):
        at, bt, qt, rt, nt = inp
        btp = bt.T @ p
        rhs = btp @ at + nt.T if cross else btp @ at
        kt = jnp.linalg.solve(_sym(rt + btp @ bt), rhs)
        acl = at - bt @ kt
        p_new = qt + kt.T @ rt @ kt + acl.T @ p @ acl
        if cross:
            p_new = p_new - nt @ kt - kt.T @ nt.T
        p_new = _sym(p_new)
        return p_new, (kt, p_new)

    _, (ks, ps) = lax.scan(step, Qf, (As, Bs, Qs, Rs, Ns), reverse=True)
    return ks, jnp.concatenate([ps, Qf[None]], axis=0)


__all__ = ["Linearization", "dlqr", "linearize", "tvlqr"]
