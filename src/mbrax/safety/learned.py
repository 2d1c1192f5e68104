"""Discrete-time CBF filters through learned models, with uncertainty margins.

With a learned one-step model the filter enforces, for every barrier ``k``,

    E[h_k(x_{t+1})] - kappa * std[h_k(x_{t+1})] >= (1 - gamma) h_k(x_t),

the discrete-time barrier condition (Zeng, Zhang & Sreenath 2021) tightened by the model's
uncertainty about the next barrier value (in the spirit of Cheng et al. 2019, "End-to-end safe
reinforcement learning through barrier functions", who use a GP's predictive std):

* ensemble (``ensemble_cbf_filter``): ``E`` and ``std`` over the members' mean predictions
  ``h_k(f_i(x, u))`` (the epistemic disagreement); optionally plus each member's aleatoric
  variance pushed through ``dh/dx``;
* Gaussian predictive model, e.g. a GP (``gaussian_cbf_filter``): ``h_k`` at the predictive
  mean, ``std = sqrt(dh/dx diag(var) dh/dx^T)`` (the variance pushed through h's gradient).

The left-hand side is a nonlinear function ``c(u)`` of the action. It is linearised in ``u``
by autodiff at the nominal action and the QP ``min |u - u_nom|^2`` subject to the linearised
conditions and the input bounds is solved (``mbrax.safety.qp.solve_qp``, with a slack that
reports infeasibility and a check of its KKT residual that reports non-convergence);
``sqp_steps > 1`` re-linearises at the previous solution (a few sequential-QP steps), which
matters where ``h`` is curved in ``u``. A step whose QP did not converge is reported as
infeasible.

Build the filter inside the jitted call from params passed as arguments (like an objective),
so a new model does not recompile::

    flt = ensemble_cbf_filter(model, params, barrier=h, low=-1.0, high=1.0, kappa=1.0)
    u_safe, state, info = flt.filter(flt.init(), obs, u_nom)
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mbrax.models.calibration import shrink_members
from mbrax.models.ensemble import DynamicsModel, EnsembleParams
from mbrax.safety.cbf import CBFState, SafetyFilter, disturbance_margin
from mbrax.safety.qp import solve_qp
from mbrax.types import Array

Barrier = Callable[[Array], Array]


class MarginCBFInfo(NamedTuple):
    """What one call of a learned-model filter did.

    Attributes:
      delta: ``|u_safe - u_nom|``.
      slack: slack per barrier, [K], in the units of h (how much each condition was relaxed).
      feasible: bool: the QP of the returned action converged, every normalised slack (action
        units) is at most ``feas_tol``, and the returned action meets the nonlinear condition to
        ``feas_tol`` (units of h).
      active: bool, the filter changed the action (``delta > 0``; the nominal action is
        returned exactly wherever it satisfies the condition).
      h: barrier values at the current observation, [K].
      h_next: predicted mean of the next barrier values at ``u_safe``, [K].
      margin: ``kappa * std`` of the next barrier values at ``u_safe``, [K].
      residual: the (nonlinear) condition at ``u_safe``,
        ``h_next - margin - (1 - gamma) h``, [K] (>= 0 means satisfied under the model).
      converged: bool, the QP solve behind ``u_safe`` converged (``QPSolution.converged``; true
        where the nominal action is returned without a QP).
    """

    delta: Array
    slack: Array
    feasible: Array
    active: Array
    h: Array
    h_next: Array
    margin: Array
    residual: Array
    converged: Array


def _vec(v: Array) -> Array:
    return jnp.atleast_1d(jnp.asarray(v))


def margin_filter(
    next_barrier: Callable[[Array, Array], tuple[Array, Array]],
    *,
    barrier: Barrier,
    low: float | Sequence[float] | Array,
    high: float | Sequence[float] | Array,
    gamma: float | Array = 0.3,
    kappa: float | Array = 1.0,
    offset: float | Array = 0.0,
    slack_weight: float = 1e4,
    feas_tol: float = 1e-3,
    sqp_steps: int = 3,
    iterations: int = 30,
) -> SafetyFilter:
    """The discrete-time filter for any model that predicts the next barrier values.

    Args:
      next_barrier: ``(obs[D], u[A]) -> (mean[K], std[K])`` of ``h(x_{t+1})`` under the model.
      barrier: ``h(obs) -> [K]``.
      low, high: action bounds, scalar or [A].
      gamma: decay of the discrete condition, in (0, 1].
      kappa: the margin in standard deviations (0: no margin).
      offset: enforce the condition on ``h - offset`` (a small back-off, in units of h, so that
        a system held at the boundary does not cross it by round-off).
      slack_weight, feas_tol: as in ``mbrax.safety.cbf_filter``.
      sqp_steps: linearisations of the condition in ``u`` (the first at ``u_nom``).
      iterations: iteration cap of each interior point solve of the QP (``solve_qp``).
    """
    if sqp_steps < 1:
        raise ValueError(f"sqp_steps must be >= 1, got {sqp_steps}")

    def init() -> CBFState:
        return CBFState(steps=jnp.zeros((), jnp.int32), interventions=jnp.zeros((), jnp.int32))

    def filter_(state: CBFState, obs: Array, u_nom: Array):
        u_nom = jnp.asarray(u_nom, jnp.float32)
        lo = jnp.broadcast_to(jnp.asarray(low, jnp.float32), u_nom.shape)
        hi = jnp.broadcast_to(jnp.asarray(high, jnp.float32), u_nom.shape)
        h0 = _vec(barrier(obs))
        req = (1.0 - gamma) * (h0 - offset) + offset

        def cond(u):
            mean, std = next_barrier(obs, u)
            return _vec(mean) - kappa * _vec(std) - req

        u_clip = jnp.clip(u_nom, lo, hi)
        c_nom = cond(u_clip)
        ok_nom = jnp.all(c_nom >= 0.0)
        # the best iterate: converged QP first, then smallest violation of the nonlinear
        # condition (units of h), then closest to u_nom (a step re-linearised at a curved point
        # can jump back to a violating action); the first iterate is always taken
        best = None
        u = u_clip
        for _ in range(sqp_steps):  # a few (static) steps
            c, a = cond(u), jax.jacfwd(cond)(u)  # c(u') ~ c(u) + a (u' - u) >= 0
            b = a @ u - c
            scale = jnp.maximum(jnp.linalg.norm(a, axis=1), 1e-6)
            sol = solve_qp(u_nom, a / scale[:, None], b / scale, lo, hi,
                           slack_weight=slack_weight, iterations=iterations)  # fmt: skip
            u = sol.u
            # a QP that did not converge ranks behind every one that did
            viol = jnp.where(sol.converged, jnp.max(jnp.maximum(-cond(u), 0.0)), jnp.inf)
            # infeasible: the QP needed slack, or its solution misses the nonlinear condition
            # (or the QP did not converge: viol is then infinite)
            bad = jnp.maximum(jnp.max(sol.slack), viol)
            cand = (u, viol, bad, sol.slack * scale, sol.converged)
            if best is None:
                best = cand
            else:
                d_new, d_best = jnp.sum((u - u_nom) ** 2), jnp.sum((best[0] - u_nom) ** 2)
                tie = (viol <= 1e-6) & (best[1] <= 1e-6)
                take = jnp.where(tie, d_new < d_best, viol < best[1])
                best = jax.tree.map(lambda n, o: jnp.where(take, n, o), cand, best)
        # where the nominal action satisfies the (nonlinear) condition it is returned exactly
        u = jnp.where(ok_nom, u_clip, best[0])
        bad = jnp.where(ok_nom, 0.0, best[2])
        slack = jnp.where(ok_nom, 0.0, best[3])
        converged = ok_nom | best[4]
        mean, std = next_barrier(obs, u)
        delta = jnp.linalg.norm(u - u_nom)
        active = delta > 0
        info = MarginCBFInfo(
            delta=delta,
            slack=slack,
            feasible=bad <= feas_tol,
            active=active,
            h=h0,
            h_next=_vec(mean),
            margin=kappa * _vec(std),
            residual=_vec(mean) - kappa * _vec(std) - req,
            converged=converged,
        )
        new_state = CBFState(
            steps=state.steps + 1, interventions=state.interventions + active.astype(jnp.int32)
        )
        return u, new_state, info

    return SafetyFilter(init=init, filter=filter_)


def _bound(disturbance) -> Array | None:
    """None for a bound that is statically zero (the filter as it was), else the bound."""
    if isinstance(disturbance, jax.core.Tracer):
        return disturbance
    return jnp.asarray(disturbance, jnp.float32) if np.any(np.asarray(disturbance)) else None


def ensemble_next_barrier(
    model: DynamicsModel,
    params: EnsembleParams,
    *,
    barrier: Barrier,
    members: Array | None = None,
    aleatoric: bool = False,
    disturbance: float | Array = 0.0,
) -> Callable[[Array, Array], tuple[Array, Array]]:
    """``(obs, u) -> (mean[K], std[K])`` of the next barrier values over the ensemble's members
    (the arguments as in :func:`ensemble_cbf_filter`): what its filter enforces."""
    if members is None:
        members = jnp.arange(jax.tree.leaves(params)[0].shape[0])
    sub = jax.tree.map(lambda x: x[members], params)
    hfun = lambda o: _vec(barrier(o))
    disturbance = _bound(disturbance)
    cal = getattr(params, "cal", None)
    cal = None if cal is None else jax.tree.map(lambda x: x[0], cal)

    def next_barrier(obs, u):
        pred = jax.vmap(lambda p: model.predict(p, obs, u))(sub)
        # a recalibrated ensemble: its temperature on the disagreement too (the variances
        # come recalibrated from predict)
        means, var = shrink_members(cal, pred.mean), pred.var  # [E, D]
        hs = jax.vmap(hfun)(means)  # [E, K]
        v = jnp.var(hs, axis=0)
        if aleatoric:
            jac = jax.vmap(jax.jacfwd(hfun))(means)  # [E, K, D]
            v = v + jnp.mean(jnp.einsum("ekd,ed->ek", jac**2, var), axis=0)
        if disturbance is not None:
            hs = hs - jax.vmap(lambda z: disturbance_margin(hfun, z, disturbance))(means)
        return jnp.mean(hs, axis=0), jnp.sqrt(v + 1e-12)

    return next_barrier


def ensemble_cbf_filter(
    model: DynamicsModel,
    params: EnsembleParams,
    *,
    barrier: Barrier,
    members: Array | None = None,
    aleatoric: bool = False,
    disturbance: float | Array = 0.0,
    **kwargs,
) -> SafetyFilter:
    """The discrete CBF filter through a learned ensemble, margin ``kappa * std`` over members.

    Args:
      model, params: the ensemble (``mbrax.models``; params with a leading member axis).
      barrier: ``h(obs) -> [K]``.
      members: the members to use (the elites), default all.
        A recalibrated ensemble (``params.cal``) has the deviations of the members' means
        from their average scaled by the square root of its variance scale.
      aleatoric: also add each member's predicted (aleatoric) variance, pushed through
        ``dh/dx``, to the variance of the next barrier values.
      disturbance: ``D``, a bound on a disturbance of the next observation, ``|w_i| <= D``:
        each member's next barrier values are lowered by ``disturbance_margin`` at its
        prediction (``mbrax.safety.cbf``, the robust CBF); 0 leaves the filter as it was.
      **kwargs: ``low``, ``high`` (required), ``gamma``, ``kappa``, ... of :func:`margin_filter`.
    """
    next_barrier = ensemble_next_barrier(model, params, barrier=barrier, members=members,
                                         aleatoric=aleatoric, disturbance=disturbance)  # fmt: skip
    return margin_filter(next_barrier, barrier=barrier, **kwargs)


def gaussian_cbf_filter(
    predict: Callable[[Array, Array], tuple[Array, Array]],
    *,
    barrier: Barrier,
    disturbance: float | Array = 0.0,
    **kwargs,
) -> SafetyFilter:
    """The discrete CBF filter through a Gaussian one-step prediction (e.g. a GP).

    ``predict(obs[D], u[A]) -> (mean[D], var[D])`` of the next observation (for a GP on state
    differences: ``obs + mu``, ``var``). The margin is ``kappa`` times the predictive std of
    ``h`` to first order, ``sqrt(sum_d (dh_k/dx_d)^2 var_d)``, at the predictive mean.
    """
    hfun = lambda o: _vec(barrier(o))
    disturbance = _bound(disturbance)

    def next_barrier(obs, u):
        mean, var = predict(obs, u)
        jac = jax.jacfwd(hfun)(mean)  # [K, D]
        h = hfun(mean)
        if disturbance is not None:  # the robust CBF margin, sum_i |dh/dx_i| D_i
            h = h - jnp.abs(jac) @ jnp.broadcast_to(disturbance, mean.shape)
        return h, jnp.sqrt(jac**2 @ var + 1e-12)

    return margin_filter(next_barrier, barrier=barrier, **kwargs)


def model_filter(
    dynamics: Callable[[Array, Array], Array],
    *,
    barrier: Barrier,
    disturbance: float | Array = 0.0,
    **kwargs,
) -> SafetyFilter:
    """The discrete CBF filter through a known model ``dynamics(obs, u) -> next obs`` (no
    margin but the robust one of ``disturbance``): the filter of an oracle, or of a physical
    model."""
    disturbance = _bound(disturbance)
    hfun = lambda o: _vec(barrier(o))

    def next_barrier(obs, u):
        nxt = dynamics(obs, u)
        h = hfun(nxt)
        if disturbance is not None:
            h = h - disturbance_margin(hfun, nxt, disturbance)
        return h, jnp.zeros_like(h)

    return margin_filter(next_barrier, barrier=barrier, **{**kwargs, "kappa": 0.0})
