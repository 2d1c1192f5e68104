"""Iterative LQR (iLQR) with control limits and state constraints (MPC over it:
:mod:`mbrax.planners.ilqr_mpc`).

iLQR (Li & Todorov 2004, "Iterative linear quadratic regulator design for nonlinear biological
movement systems") minimises

    J(x_0, u) = sum_{t<H} cost(x_t, u_t) + final_cost(x_H),   x_{t+1} = dynamics(x_t, u_t),

by repeating, around the current trajectory ``(x̄, ū)``:

1. derivatives, vmapped over time: ``f_x, f_u`` (``lqr.linearize``), ``l_x, l_u`` and the exact
   cost Hessians ``l_xx, l_ux, l_uu`` (``jax.hessian``); second derivatives of the dynamics are
   dropped (Gauss-Newton; that is what makes it iLQR rather than DDP);
2. a backward pass (``lax.scan`` in reverse) for the local model of the cost-to-go,

       Q_x = l_x + f_x'V_x'        Q_xx = l_xx + f_x'V_xx' f_x
       Q_u = l_u + f_u'V_x'        Q_ux = l_ux + f_u'V_xx' f_x     Q_uu = l_uu + f_u'V_xx' f_u,

   the feedforward ``k_t`` and feedback ``K_t`` of ``δu = k + K δx``, and
   ``V_x = Q_x + K'Q_uu k + K'Q_u + Q_ux'k``, ``V_xx = Q_xx + K'Q_uu K + K'Q_ux + Q_ux'K``
   (Tassa, Erez & Todorov 2012, "Synthesis and stabilization of complex behaviors through online
   trajectory optimization", eq. 11);
3. a forward pass ``u_t = clip(ū_t + α k_t + K_t (x_t - x̄_t), low, high)`` for every step
   size ``α`` of the line search (all rolled out at once with ``vmap``), keeping the first
   ``α`` (in the order given, largest first by default) whose cost decreases by at least
   ``1e-4`` times the predicted decrease ``-(α Σ k'Q_u + α²/2 Σ k'Q_uu k)`` (Tassa et al. 2012,
   sec. II-F). Evaluating all step sizes costs ``len(line_search)`` rollouts per iteration
   but no sequential search.

Regularisation (Levenberg-Marquardt, Tassa et al. 2012 sec. II-F): ``reg_type="state"`` (the
paper's choice) uses ``Q̃_uu = l_uu + f_u'(V_xx' + μI) f_u`` and
``Q̃_ux = l_ux + f_u'(V_xx' + μI) f_x``; ``reg_type="control"`` uses ``Q̃_uu = Q_uu + μI``,
which stays positive definite even where ``f_u`` loses rank. ``k, K`` come from the regularised
terms, the value update from the plain ones. When ``Q̃_uu`` is not positive definite at some step
or no step size decreases the cost, ``μ`` is multiplied by ``reg_factor`` and the iteration
repeats from the same trajectory; after an accepted step ``μ`` is divided by it (floored at
``reg_min``; multiplicative, not quadratic). Past ``μ > reg_max`` it returns the best so far.

Control limits (Tassa, Mansard & Todorov 2014, "Control-limited differential dynamic
programming"): the feedforward solves the box QP (:func:`mbrax.planners.box_qp.box_qp`)
``min_δu ½ δu'Q̃_uu δu + Q_u'δu`` s.t. ``low - ū_t <= δu <= high - ū_t`` by projected Newton
(Bertsekas 1982) with an Armijo search along the projection arc, started from the clipped
unconstrained step; the rows of ``K`` for the clamped controls are zero and the free rows are
``-Q̃_ff^-1 Q̃_ux,f``. For one action dimension the clipped step is already the exact QP
solution, so no QP iterations are run. The forward pass also clips, so every returned control is
within the bounds.

State constraints (``constraints(x) -> h[K]``, feasible where ``h >= 0``): an augmented-Lagrangian
outer loop (Powell-Hestenes-Rockafellar, as in ALTRO, Howell, Jackson & Manchester 2019) adds to
the cost of every state ``x_t``, ``t = 0..H``, the term

    (max(0, λ_t - ρ h(x_t))^2 - λ_t^2) / (2 ρ)   (summed over the K constraints),

solves the unconstrained problem with iLQR (warm-started by the previous outer solution), then
updates ``λ_t <- max(0, λ_t - ρ h(x_t))`` and ``ρ <- min(ρ φ, ρ_max)``. The term is C^1 and
piecewise quadratic in ``h``; its exact Hessian is used, so iLQR sees a smooth barrier that
tightens from outer iteration to outer iteration. ``info.violation`` is the largest ``-h``.

Termination: the loop (``lax.while_loop``, at most ``iterations`` iterations) stops early once an
accepted step improves the cost by less than ``tol * (1 + |J|)``, or when the line search fails
while the predicted decrease is below that (a numerical optimum); ``info.converged`` reports it.

Precision: everything runs in the dtype of ``x0``/``u_init`` (float32 unless the caller enables
x64). The regularisation keeps the float32 backward pass well posed; pass float64 inputs under
``jax.enable_x64`` for tighter optima. The solver finds a local optimum: for symmetric problems
(a pendulum at rest hanging down with zero controls) the gradient vanishes by symmetry, so start
from a guess that breaks it.

Usage::

    solve = jax.jit(ilqr(dynamics=task.dynamics, cost=cost, horizon=50, act_dim=1,
                         low=[-1.0], high=[1.0]))
    xs, us, info = solve(x0, jnp.zeros((50, 1)))   # xs[H+1, S], us[H, A]
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from mbrax.planners._common import check_float, check_int, check_plan_state, parse_bounds
from mbrax.planners.box_qp import box_qp
from mbrax.planners.lqr import linearize
from mbrax.types import Array

_ARMIJO = 1e-4  # fraction of the predicted decrease a line-search step must achieve


class ILQRInfo(NamedTuple):
    """What one iLQR solve reports (scalars)."""

    cost: Array  # total cost of the returned trajectory
    initial_cost: Array  # total cost of the (clipped) initial guess
    iterations: Array  # int32: iterations run (accepted or not)
    converged: Array  # bool: stopped by the tolerance (not by the iteration cap or reg_max)
    reg: Array  # regularisation μ at exit
    violation: Array = 0.0  # max over the trajectory of max(0, -h(x_t)) (0 without constraints)


class _Derivs(NamedTuple):
    fx: Array  # [H, S, S]
    fu: Array  # [H, S, A]
    lx: Array  # [H, S]
    lu: Array  # [H, A]
    lxx: Array  # [H, S, S]
    lux: Array  # [H, A, S]
    luu: Array  # [H, A, A]
    vx: Array  # [S] final-cost gradient
    vxx: Array  # [S, S] final-cost Hessian


class _Carry(NamedTuple):
    """State of the iLQR iterations."""

    xs: Array  # [H+1, S] current trajectory
    us: Array  # [H, A]
    j: Array  # [] its cost
    d: _Derivs  # derivatives along it (valid unless ``stale``)
    stale: Array  # [] bool: the trajectory changed since ``d`` was computed
    mu: Array  # [] regularisation
    i: Array  # [] int32 iterations run
    converged: Array  # [] bool


def ilqr(
    *,
    dynamics: Callable[[Array, Array], Array],
    cost: Callable[[Array, Array], Array],
    final_cost: Callable[[Array], Array] | None = None,
    horizon: int,
    act_dim: int,
    low: float | Sequence[float] | Array | None = None,
    high: float | Sequence[float] | Array | None = None,
    iterations: int = 50,
    reg_init: float = 1.0,
    reg_min: float = 1e-6,
    reg_max: float = 1e10,
    reg_factor: float = 10.0,
    line_search: Sequence[float] = (1.0, 0.5, 0.25, 0.1, 0.05, 0.01),
    tol: float = 1e-6,
    reg_type: Literal["state", "control"] = "state",
    qp_iterations: int | None = None,
    constraints: Callable[[Array], Array] | None = None,
    al_iterations: int = 5,
    penalty_init: float = 10.0,
    penalty_factor: float = 10.0,
    penalty_max: float = 1e5,
) -> Callable[..., tuple[Array, Array, ILQRInfo]]:
    """Build a box-constrained iLQR trajectory optimiser (see the module docstring).

    Args:
      dynamics: ``dynamics(x[S], u[A]) -> x'[S]``, differentiable JAX (analytic physics, an
        identified model, a learned model's mean: any function).
      cost: per-step ``cost(x[S], u[A]) -> []``, twice differentiable.
      final_cost: ``final_cost(x[S]) -> []`` on ``x_H``; default zero.
      horizon: ``H`` (>= 1); act_dim: ``A`` (>= 1).
      low, high: control bounds, scalars or [A]; ``None`` means unbounded on that side.
      iterations: maximum iLQR iterations (>= 1), accepted or not.
      reg_init, reg_min, reg_max, reg_factor: the regularisation ``μ`` schedule
        (``0 < reg_min <= reg_init <= reg_max``, ``reg_factor > 1``).
      line_search: step sizes ``α`` in (0, 1], tried in the order given (the first one that
        decreases the cost enough wins), evaluated in parallel.
      tol: relative cost improvement below which the solve has converged.
      reg_type: ``"state"`` (regularise ``V_xx``, Tassa et al. 2012) or ``"control"``
        (regularise ``Q_uu``).
      qp_iterations: projected-Newton iterations of the box QP per time step; default 0 for one
        action dimension (the clipped step is exact) and ``2 A + 4`` otherwise. Ignored without
        finite bounds.
      constraints: ``constraints(x[S]) -> h[K]``, feasible where ``h >= 0``, on every state of the
        trajectory, by the augmented-Lagrangian outer loop above; ``None``: unconstrained.
      al_iterations: outer iterations (each an iLQR solve of at most ``iterations``).
      penalty_init, penalty_factor, penalty_max: the penalty ``ρ`` schedule.

    Returns:
      ``solve(x0[S], u_init[H, A], reg=None) -> (xs[H+1, S], us[H, A], ILQRInfo)``, pure and
      jit-able (``reg`` overrides ``reg_init`` at run time, e.g. to warm-start it). ``xs`` is the
      rollout of ``us`` from ``x0``; every control lies within the bounds.
    """
    horizon = check_int("horizon", horizon)
    act_dim = check_int("act_dim", act_dim)
    iterations = check_int("iterations", iterations)
    reg_min = check_float("reg_min", reg_min, low=0.0, low_open=True)
    reg_init = check_float("reg_init", reg_init, low=reg_min)
    reg_max = check_float("reg_max", reg_max, low=reg_init)
    reg_factor = check_float("reg_factor", reg_factor, low=1.0, low_open=True)
    tol = check_float("tol", tol, low=0.0)
    alphas_np = np.asarray(line_search, np.float64)
    if alphas_np.ndim != 1 or alphas_np.size == 0 or np.any((alphas_np <= 0) | (alphas_np > 1)):
        raise ValueError(f"line_search must be a non-empty sequence in (0, 1], got {line_search}")
    if reg_type not in ("state", "control"):
        raise ValueError(f"reg_type must be 'state' or 'control', got {reg_type!r}")
    lo_np, hi_np, bounded = parse_bounds(low, high, act_dim)
    if qp_iterations is None:
        qp_iterations = 0 if act_dim == 1 else 2 * act_dim + 4
    qp_iterations = check_int("qp_iterations", qp_iterations, minimum=0)
    if final_cost is None:
        final_cost = lambda x: jnp.zeros((), x.dtype)
    constrained = constraints is not None
    if constrained:
        al_iterations = check_int("al_iterations", al_iterations)
        penalty_init = check_float("penalty_init", penalty_init, low=0.0, low_open=True)
        penalty_factor = check_float("penalty_factor", penalty_factor, low=1.0)
        penalty_max = check_float("penalty_max", penalty_max, low=penalty_init)
    plain_cost, plain_final = cost, final_cost

    def al_term(x, lam, rho):
        h = jnp.atleast_1d(constraints(x))
        return jnp.sum(jnp.maximum(0.0, lam - rho * h) ** 2 - lam**2) / (2.0 * rho)

    # costs with the augmented-Lagrangian terms; ``al = (lam[H+1, K], rho)`` or None
    def step_cost(x, u, lam_t, rho):
        c = plain_cost(x, u)
        return c if lam_t is None else c + al_term(x, lam_t, rho)

    def end_cost(x, lam_h, rho):
        c = plain_final(x)
        return c if lam_h is None else c + al_term(x, lam_h, rho)

    def _split(al, n):
        if al is None:
            return [None] * n, None, None
        lam, rho = al
        return lam[:n], lam[n], rho

    def total_cost(xs, us, al=None):
        lam, lam_h, rho = _split(al, us.shape[0])
        if al is None:
            steps = jax.vmap(plain_cost)(xs[:-1], us)
        else:
            steps = jax.vmap(lambda x, u, lt: step_cost(x, u, lt, rho))(xs[:-1], us, lam)
        return jnp.sum(steps) + end_cost(xs[-1], lam_h, rho)

    def rollout(x0, us):
        def step(x, u):
            xn = dynamics(x, u)
            return xn, xn

        _, xs = lax.scan(step, x0, us)
        return jnp.concatenate([x0[None], xs], axis=0)

    def derivatives(xs, us, al=None) -> _Derivs:
        fx, fu, _ = linearize(dynamics, xs[:-1], us)
        if al is None:
            c, lams, fin = cost, (), final_cost
        else:
            lam, lam_h, rho = _split(al, us.shape[0])
            c = lambda x, u, lt: step_cost(x, u, lt, rho)
            lams = (lam,)
            fin = lambda x: end_cost(x, lam_h, rho)
        lx, lu = jax.vmap(jax.grad(c, argnums=(0, 1)))(xs[:-1], us, *lams)
        (lxx, _), (lux, luu) = jax.vmap(jax.hessian(c, argnums=(0, 1)))(xs[:-1], us, *lams)
        vx = jax.grad(fin)(xs[-1])
        vxx = jax.hessian(fin)(xs[-1])
        return _Derivs(fx, fu, lx, lu, lxx, lux, luu, vx, vxx)

    def backward(d: _Derivs, us, mu, lo, hi):
        """Gains ``ks[H, A], Ks[H, A, S]``, predicted-decrease terms and success flag."""
        s = d.vx.shape[0]
        eye_s = jnp.eye(s, dtype=us.dtype)
        eye_a = jnp.eye(act_dim, dtype=us.dtype)

        def step(carry, inp):
            vx, vxx, ok = carry
            fx, fu, lx, lu, lxx, lux, luu, u = inp
            qx = lx + fx.T @ vx
            qu = lu + fu.T @ vx
            qxx = lxx + fx.T @ vxx @ fx
            qux = lux + fu.T @ vxx @ fx
            quu = 0.5 * (luu + luu.T) + fu.T @ vxx @ fu
            if reg_type == "state":
                vreg = vxx + mu * eye_s
                quu_r = 0.5 * (luu + luu.T) + fu.T @ vreg @ fu
                qux_r = lux + fu.T @ vreg @ fx
            else:
                quu_r = quu + mu * eye_a
                qux_r = qux
            quu_r = 0.5 * (quu_r + quu_r.T)
            chol = jnp.linalg.cholesky(quu_r)
            ok_t = jnp.all(jnp.isfinite(chol))
            k_free = -jax.scipy.linalg.cho_solve((chol, True), qu)
            if bounded:
                k, free, chol_f = box_qp(quu_r, qu, lo - u, hi - u, k_free, qp_iterations)
                gain = -jax.scipy.linalg.cho_solve(
                    (chol_f, True), jnp.where(free[:, None], qux_r, 0)
                )
                gain = jnp.where(free[:, None], gain, 0.0)
            else:
                k = k_free
                gain = -jax.scipy.linalg.cho_solve((chol, True), qux_r)
            vx = qx + gain.T @ quu @ k + gain.T @ qu + qux.T @ k
            vxx = qxx + gain.T @ quu @ gain + gain.T @ qux + qux.T @ gain
            vxx = 0.5 * (vxx + vxx.T)
            return (vx, vxx, ok & ok_t), (k, gain, k @ qu, 0.5 * k @ quu @ k)

        inputs = (d.fx, d.fu, d.lx, d.lu, d.lxx, d.lux, d.luu, us)
        init = (d.vx, 0.5 * (d.vxx + d.vxx.T), jnp.array(True))
        (_, _, ok), (ks, gains, d1, d2) = lax.scan(step, init, inputs, reverse=True)
        ok = ok & jnp.all(jnp.isfinite(ks)) & jnp.all(jnp.isfinite(gains))
        return ks, gains, jnp.sum(d1), jnp.sum(d2), ok

    def forward(x0, xs, us, ks, gains, alpha, lo, hi, al=None):
        def step(x, inp):
            xb, ub, k, gain = inp
            u = jnp.clip(ub + alpha * k + gain @ (x - xb), lo, hi)
            return dynamics(x, u), (x, u)

        x_last, (xs_new, us_new) = lax.scan(step, x0, (xs[:-1], us, ks, gains))
        xs_new = jnp.concatenate([xs_new, x_last[None]], axis=0)
        return xs_new, us_new, total_cost(xs_new, us_new, al)

    def solve(x0: Array, u_init: Array, reg: Array | float | None = None):
        check_plan_state("u_init", u_init, horizon, act_dim)
        dtype = jnp.result_type(x0, u_init, jnp.float32)
        x0 = jnp.asarray(x0, dtype)
        lo, hi = jnp.asarray(lo_np, dtype), jnp.asarray(hi_np, dtype)
        alphas = jnp.asarray(alphas_np, dtype)
        us0 = jnp.clip(jnp.asarray(u_init, dtype), lo, hi)
        mu0 = jnp.asarray(reg_init if reg is None else reg, dtype)
        if not constrained:
            c = inner(x0, us0, mu0, None, lo, hi, alphas)
            return c.xs, c.us, ILQRInfo(cost=c.j, initial_cost=total_cost(rollout(x0, us0), us0),
                                        iterations=c.i, converged=c.converged, reg=c.mu,
                                        violation=jnp.zeros((), dtype))  # fmt: skip
        h_of = lambda xs: jax.vmap(lambda x: jnp.atleast_1d(constraints(x)))(xs)
        k = jax.eval_shape(h_of, jax.ShapeDtypeStruct((horizon + 1, x0.shape[0]), dtype)).shape[1]

        def outer(carry, _):
            us, mu, lam, rho, its = carry
            c = inner(x0, us, mu, (lam, rho), lo, hi, alphas)
            lam = jnp.maximum(0.0, lam - rho * h_of(c.xs))
            rho_n = jnp.minimum(rho * penalty_factor, penalty_max)
            mu = jnp.clip(c.mu, reg_min, reg_init)
            return (c.us, mu, lam, rho_n, its + c.i), (c.converged, c.mu)

        lam0 = jnp.zeros((horizon + 1, k), dtype)
        rho0 = jnp.asarray(penalty_init, dtype)
        (us, _, _, _, its), (conv, mus) = lax.scan(
            outer, (us0, mu0, lam0, rho0, jnp.int32(0)), None, length=al_iterations
        )
        xs = rollout(x0, us)
        viol = jnp.max(jnp.maximum(-h_of(xs), 0.0))
        return xs, us, ILQRInfo(cost=total_cost(xs, us), initial_cost=total_cost(rollout(x0, us0),
                                us0), iterations=its, converged=conv[-1], reg=mus[-1],
                                violation=viol)  # fmt: skip

    def inner(x0, us0, mu0, al, lo, hi, alphas) -> _Carry:
        """The iLQR iterations from ``us0`` on the cost with the AL terms ``al`` (or none)."""
        dtype = us0.dtype
        xs0 = rollout(x0, us0)
        j0 = total_cost(xs0, us0, al)
        thresh = lambda j: tol * (1.0 + jnp.abs(j))

        def cond(c):
            return (c.i < iterations) & ~c.converged & (c.mu <= reg_max)

        def body(c: _Carry):
            # derivatives only where the trajectory changed (one traced copy, under lax.cond)
            d = lax.cond(c.stale, lambda: derivatives(c.xs, c.us, al), lambda: c.d)
            ks, gains, d1, d2, ok = backward(d, c.us, c.mu, lo, hi)
            fwd = lambda a: forward(x0, c.xs, c.us, ks, gains, a, lo, hi, al)
            xs_n, us_n, j_n = jax.vmap(fwd)(alphas)
            predicted = -(alphas * d1 + alphas**2 * d2)  # predicted decrease for each α
            good = jnp.isfinite(j_n) & (j_n < c.j - _ARMIJO * jnp.maximum(predicted, 0.0))
            accept = ok & jnp.any(good)
            best = jnp.argmax(good)
            j_new = jnp.where(accept, j_n[best], c.j)
            conv = (accept & (c.j - j_new < thresh(c.j))) | (
                ~accept & ok & (jnp.abs(predicted[0]) < thresh(c.j))
            )
            mu = jnp.where(accept, jnp.maximum(c.mu / reg_factor, reg_min), c.mu * reg_factor)
            return _Carry(
                xs=jnp.where(accept, xs_n[best], c.xs),
                us=jnp.where(accept, us_n[best], c.us),
                j=j_new,
                d=d,
                stale=accept,
                mu=mu,
                i=c.i + 1,
                converged=conv,
            )

        d0 = jax.tree.map(jnp.zeros_like, jax.eval_shape(lambda: derivatives(xs0, us0, al)))
        mu0 = jnp.asarray(mu0, dtype)
        init = _Carry(xs0, us0, j0, d0, jnp.array(True), mu0, jnp.int32(0), jnp.array(False))
        return lax.while_loop(cond, body, init)

    return solve


__all__ = ["ILQRInfo", "ilqr"]
