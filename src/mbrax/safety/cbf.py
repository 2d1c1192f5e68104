"""Control-barrier-function (CBF) safety filters.

A filter keeps a system inside a safe set ``{x : h(x) >= 0}`` (``h`` returns [K] barrier values,
all of which must stay non-negative) by changing a nominal action ``u_nom`` as little as possible:

    u_safe = argmin_{u in [low, high], s >= 0} 1/2 |u - u_nom|^2 + rho |s|^2
             subject to   a_k(x) . u / |a_k| >= b_k(x) / |a_k| - s_k   for every barrier k,

a QP solved by ``mbrax.safety.qp.solve_qp`` (in float64: an interior point solve, then an exact
solve on the active set it finds, with its KKT residual checked). Each constraint row is
normalised by ``|a_k|`` (an equivalent constraint) so that the slack ``s_k`` is measured in
action units and the slack weight does not depend on the scale of ``h`` or of ``dt``;
``info.slack`` reports it back in the units of
the barrier condition, ``|a_k| s_k``. The affine constraint depends on the form:

* ``form='continuous'`` (Ames et al. 2017/2019, "Control barrier functions: theory and
  applications"): for ``xdot = f(x) + g(x) u``,
  ``dh/dx (f + g u) + alpha h(x) >= margin(x)``, i.e. ``a = dh/dx g``,
  ``b = -dh/dx f - alpha h + margin``.
* ``form='discrete'`` (Zeng, Zhang & Sreenath 2021, discrete-time CBFs): for
  ``x_{t+1} = F(x_t, u_t)``, ``h(x_{t+1}) >= (1 - gamma) h(x_t) + margin(x_t)``, with
  ``h(F(x, u))`` linearised in ``u`` at ``u_nom`` (one Gauss-Newton / SQP step; exact when ``F``
  is affine in ``u`` and ``h`` is affine in ``x``).

``margin(x) -> [K]`` is an optional uncertainty margin (e.g. from ensemble disagreement) that
tightens every constraint; it defaults to zero.

Robust CBF (Jankovic 2018, "Robust control barrier functions for constrained stabilization of
nonlinear systems"): with ``disturbance=D`` the model's next state may be off by any ``w`` with
``|w_i| <= D_i`` (a box; a scalar D is the infinity-norm ball, the same bound on every
dimension), ``x_{t+1} = F(x_t, u_t) + w``. To first order ``h_k(F + w) >= h_k(F) - m_k(F)``
with ``m_k(z) = sum_i |dh_k/dx_i(z)| D_i`` (the dual, 1-norm of the gradient for the
infinity norm; ``disturbance_margin``), exact for an affine ``h``, and the discrete condition
becomes ``h(F(x, u)) - m(F(x, u)) >= (1 - gamma) h(x) + margin(x)``, linearised in ``u`` with
the rest: ``h`` then stays non-negative under every disturbance within D. In the continuous
form D bounds a disturbance of ``xdot`` and the condition gains ``m(x)`` on its right.

High-order barriers (Nguyen & Sreenath 2016; Xiao & Belta 2019) for constraints of relative
degree 2 (positions of second-order systems): ``hocbf`` builds ``psi_1 = dh/dt + alpha1 h`` and
filters with the continuous condition on ``psi_1``: ``dpsi_1/dt + alpha2 psi_1 >= 0``.

Contract (optax-style factory, pure jit-able functions, batch with ``jax.vmap``)::

    flt = cbf_filter(h=h, dynamics_affine=fg, low=-1.0, high=1.0)
    state = flt.init()
    u_safe, state, info = flt.filter(state, x, u_nom)

``info.delta`` is ``|u_safe - u_nom|``, ``info.slack`` the slack per barrier (how much each
condition was relaxed, in its own units), ``info.converged`` whether the QP solver converged
(``QPSolution.converged``), ``info.feasible`` whether the constraints could be met within the
input bounds (every normalised slack ``s_k`` at most ``feas_tol``, in action units) by a solution
that converged: a QP that did not converge is reported as infeasible, never as feasible.
With a finite slack weight the slack of an active constraint is never exactly zero: it is
``lam / (2 rho)``, for a single constraint ``d / (1 + 2 rho)`` where ``d`` is the distance (in
action space) from ``u_nom`` to the constraint's half-space; hence the tolerance.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mbrax.safety.qp import solve_qp
from mbrax.types import Array

# dynamics_affine(x[S]) -> (f[S], g[S, A]) with xdot = f + g u.
AffineDynamics = Callable[[Array], tuple[Array, Array]]
# dynamics(x[S], u[A]) -> xdot[S] (continuous) or x_next[S] (discrete).
Dynamics = Callable[[Array, Array], Array]
# barrier(x[S]) -> [K] (or scalar, treated as K = 1); margin(x[S]) -> [K].
Barrier = Callable[[Array], Array]


class CBFState(NamedTuple):
    """Counters: filter calls and calls that changed the action (``delta > 0``)."""

    steps: Array
    interventions: Array


class CBFInfo(NamedTuple):
    """What one filter call did.

    Attributes:
      delta: ``|u_safe - u_nom|`` (Euclidean norm).
      slack: slack per barrier, [K], >= 0: the amount each barrier condition was relaxed.
      feasible: bool, the QP converged and every normalised slack (``slack_k / |a_k|``, action
        units) is at most ``feas_tol``: the conditions could be met within the input bounds.
      h: barrier values ``h(x)``, [K] (``psi_1`` for a high-order filter).
      residual: barrier condition at ``u_safe`` under the filter's model, [K]:
        ``a . u_safe - b`` (>= -slack; >= 0 means satisfied).
      kkt: the QP's KKT residual in action units (``QPSolution.kkt``, unscaled; 0 at the
        optimum).
      converged: bool, the QP solver converged (``QPSolution.converged``).
    """

    delta: Array
    slack: Array
    feasible: Array
    h: Array
    residual: Array
    kkt: Array
    converged: Array


class SafetyFilter(NamedTuple):
    """``init() -> state`` and ``filter(state, x, u_nom) -> (u_safe, state, info)``."""

    init: Callable[[], CBFState]
    filter: Callable[[CBFState, Array, Array], tuple[Array, CBFState, CBFInfo]]


def control_affine_from(dynamics: Dynamics) -> Callable[[Array, Array], tuple[Array, Array]]:
    """Linearise ``dynamics(x, u)`` in ``u`` at ``u0``: ``(x, u0) -> (f[S], g[S, A])``.

    ``g = d dynamics / du`` at ``u0`` (``jax.jacfwd``) and ``f = dynamics(x, u0) - g u0``, so that
    ``dynamics(x, u) ~ f + g u``; exact for control-affine dynamics.
    """

    def fg(x: Array, u0: Array) -> tuple[Array, Array]:
        u0 = jnp.asarray(u0)
        g = jax.jacfwd(dynamics, argnums=1)(x, u0)
        return dynamics(x, u0) - g @ u0, g

    return fg


def _vec(v: Array) -> Array:
    return jnp.atleast_1d(jnp.asarray(v))


def _constraint(
    *,
    h: Barrier,
    x: Array,
    u_nom: Array,
    form: str,
    alpha: Array,
    gamma: Array,
    dt: float | None,
    dynamics_affine: AffineDynamics | None,
    dynamics: Dynamics | None,
    margin: Barrier | None,
    disturbance: Array | None = None,
) -> tuple[Array, Array, Array]:
    """The barrier condition as ``a u >= b``: returns ``(a[K, A], b[K], h(x)[K])``."""
    hfun = lambda z: _vec(h(z))
    hx = hfun(x)
    m = jnp.zeros_like(hx) if margin is None else jnp.broadcast_to(_vec(margin(x)), hx.shape)
    if form == "continuous":
        if dynamics_affine is not None:
            f, g = dynamics_affine(x)
        else:
            f, g = control_affine_from(dynamics)(x, u_nom)
        dh = jax.jacfwd(hfun)(x)  # [K, S]
        if disturbance is not None:
            m = m + disturbance_margin(hfun, x, disturbance)
        return dh @ g, m - dh @ f - alpha * hx, hx
    # discrete
    if dynamics_affine is not None:

        def step(z, u):
            f, g = dynamics_affine(z)
            return z + dt * (f + g @ u)

    elif dt is not None:
        step = lambda z, u: z + dt * dynamics(z, u)
    else:
        step = dynamics
    if disturbance is None:
        h_next = lambda u: hfun(step(x, u))
    else:  # the worst next h over the disturbances within D (first order, exact for affine h)
        h_next = lambda u: hfun(step(x, u)) - disturbance_margin(hfun, step(x, u), disturbance)
    hn = h_next(u_nom)
    a = jax.jacfwd(h_next)(u_nom)  # [K, A]
    # h(x_next(u)) ~ hn + a (u - u_nom) >= (1 - gamma) h(x) + margin
    return a, (1.0 - gamma) * hx + m - hn + a @ u_nom, hx


def disturbance_margin(h: Barrier, x: Array, bound: float | Array) -> Array:
    """``m_k = sum_i |dh_k/dx_i(x)| D_i``, [K]: the most a disturbance ``w`` with
    ``|w_i| <= D_i`` (``bound`` a scalar or [S]) lowers ``h_k(x + w)`` to first order (exactly
    for an affine ``h``)."""
    jac = jax.jacfwd(lambda z: _vec(h(z)))(x)  # [K, S]
    return jnp.abs(jac) @ jnp.broadcast_to(jnp.asarray(bound, jac.dtype), x.shape[-1:])


def cbf_filter(
    *,
    h: Barrier,
    low: float | Sequence[float] | Array,
    high: float | Sequence[float] | Array,
    dynamics_affine: AffineDynamics | None = None,
    dynamics: Dynamics | None = None,
    alpha: float | Sequence[float] | Array = 1.0,
    form: Literal["continuous", "discrete"] = "continuous",
    gamma: float | Sequence[float] | Array = 0.5,
    dt: float | None = None,
    margin: Barrier | None = None,
    disturbance: float | Sequence[float] | Array = 0.0,
    slack_weight: float = 1e4,
    feas_tol: float = 1e-3,
    iterations: int = 30,
) -> SafetyFilter:
    """Build a CBF safety filter (Ames et al. 2017/2019; Zeng, Zhang & Sreenath 2021).

    Args:
      h: barrier ``h(x) -> [K]`` (or a scalar); the safe set is ``h(x) >= 0`` componentwise.
      low, high: action bounds, scalar or [A].
      dynamics_affine: ``x -> (f[S], g[S, A])`` with ``xdot = f + g u`` (analytic model).
      dynamics: ``(x, u) -> xdot`` (continuous form, or discrete form with ``dt``) or
        ``(x, u) -> x_next`` (discrete form without ``dt``). Give exactly one of the two models.
        A continuous ``dynamics`` is linearised in ``u`` at ``u_nom`` (``control_affine_from``).
      alpha: class-K gain of the continuous condition ``hdot + alpha h >= 0``, scalar or [K].
      form: ``'continuous'`` or ``'discrete'``.
      gamma: discrete decay, ``h(x_{t+1}) >= (1 - gamma) h(x_t)``, in (0, 1], scalar or [K].
      dt: Euler step for the discrete form with a continuous-time model,
        ``x_next = x + dt xdot``; required with ``dynamics_affine`` in the discrete form.
      margin: optional ``x -> [K]`` uncertainty margin added to the required barrier condition
        (tightening it); default zero.
      disturbance: ``D``, a bound on the disturbance of the next state (discrete form) or of
        ``xdot`` (continuous form), ``|w_i| <= D_i``, scalar or [S], in the units of the state:
        the condition is tightened by ``disturbance_margin`` (the robust CBF of the module
        docstring); 0 (the default) leaves the filter as it was.
      slack_weight: ``rho``, the weight of the squared slack.
      feas_tol: ``info.feasible`` is ``max_k slack_k / |a_k| <= feas_tol`` (action units) and
        the QP converged.
      iterations: iteration cap of each interior point solve of the QP (``solve_qp``); when
        it is hit the solve does not converge and the step is reported infeasible.

    Returns:
      ``SafetyFilter(init, filter)``.
    """
    if form not in ("continuous", "discrete"):
        raise ValueError(f"form must be 'continuous' or 'discrete', got {form!r}")
    if (dynamics_affine is None) == (dynamics is None):
        raise ValueError("give exactly one of dynamics_affine and dynamics")
    if form == "discrete" and dynamics_affine is not None and dt is None:
        raise ValueError("the discrete form with dynamics_affine needs dt")
    if slack_weight <= 0:
        raise ValueError(f"slack_weight must be > 0, got {slack_weight}")
    dist = None
    if isinstance(disturbance, jax.core.Tracer):  # a traced bound (a sweep under vmap)
        dist = disturbance
    elif np.any(np.asarray(disturbance) != 0):
        if not np.all(np.asarray(disturbance) >= 0):
            raise ValueError(f"disturbance bound must be >= 0, got {disturbance}")
        dist = jnp.asarray(disturbance, jnp.float32)
    alpha_ = jnp.asarray(alpha, jnp.float32)
    gamma_ = jnp.asarray(gamma, jnp.float32)
    low_ = jnp.asarray(low, jnp.float32)
    high_ = jnp.asarray(high, jnp.float32)
    if np.any(np.asarray(low, np.float32) > np.asarray(high, np.float32)):
        raise ValueError("low must be <= high")

    # Jitted separately from the (jitted) QP solver: eager calls stay cheap, and under an outer
    # jit both are simply inlined.
    @jax.jit
    def constraint(x, u_nom, alpha, gamma):
        return _constraint(
            h=h,
            x=x,
            u_nom=u_nom,
            form=form,
            alpha=alpha,
            gamma=gamma,
            dt=dt,
            dynamics_affine=dynamics_affine,
            dynamics=dynamics,
            margin=margin,
            disturbance=dist,
        )

    def init() -> CBFState:
        return CBFState(steps=jnp.zeros((), jnp.int32), interventions=jnp.zeros((), jnp.int32))

    def filter_(state: CBFState, x: Array, u_nom: Array) -> tuple[Array, CBFState, CBFInfo]:
        x = jnp.asarray(x)
        u_nom = jnp.asarray(u_nom)
        dtype = jnp.result_type(u_nom.dtype, jnp.float32)
        u_nom = u_nom.astype(dtype)
        a, b, hx = constraint(x, u_nom, alpha_.astype(dtype), gamma_.astype(dtype))
        a, b = a.astype(dtype), b.astype(dtype)
        lo = jnp.broadcast_to(low_.astype(dtype), u_nom.shape)
        hi = jnp.broadcast_to(high_.astype(dtype), u_nom.shape)
        # Normalise each row so that the slack is measured in action units (scale-free weight).
        scale = jnp.maximum(jnp.linalg.norm(a, axis=1), 1e-6)
        sol = solve_qp(
            u_nom,
            a / scale[:, None],
            b / scale,
            lo,
            hi,
            slack_weight=slack_weight,
            iterations=iterations,
        )
        delta = jnp.linalg.norm(sol.u - u_nom)
        info = CBFInfo(
            delta=delta,
            slack=sol.slack * scale,
            feasible=sol.converged & jnp.all(sol.slack <= feas_tol),
            h=hx,
            residual=a @ sol.u - b,
            kkt=sol.kkt,
            converged=sol.converged,
        )
        new_state = CBFState(
            steps=state.steps + 1,
            interventions=state.interventions + (delta > 0).astype(jnp.int32),
        )
        return sol.u, new_state, info

    return SafetyFilter(init=init, filter=filter_)


def hocbf_barrier(h: Barrier, dynamics_affine: AffineDynamics, alpha1: float | Array) -> Barrier:
    """``psi_1(x) = dh/dx f(x) + alpha1 h(x)`` for a barrier of relative degree 2.

    Relative degree 2 means ``dh/dx g = 0``, so ``dh/dt = dh/dx f`` does not depend on ``u``.
    """

    def psi1(x: Array) -> Array:
        hfun = lambda z: _vec(h(z))
        f, _ = dynamics_affine(x)
        hx, hdot = jax.jvp(hfun, (x,), (f,))
        return hdot + alpha1 * hx

    return psi1


def hocbf(
    h: Barrier,
    dynamics_affine: AffineDynamics,
    alpha1: float | Array,
    alpha2: float | Array,
    **kwargs,
) -> SafetyFilter:
    """High-order CBF filter (Nguyen & Sreenath 2016; Xiao & Belta 2019), relative degree 2.

    Enforces ``dpsi_1/dt + alpha2 psi_1 >= 0`` with ``psi_1 = dh/dt + alpha1 h``; if
    ``psi_1(x_0) >= 0`` and ``h(x_0) >= 0`` both stay non-negative, hence so does ``h``.

    Args:
      h: barrier ``x -> [K]`` of relative degree 2 under ``dynamics_affine``.
      dynamics_affine: ``x -> (f[S], g[S, A])``.
      alpha1, alpha2: the two linear class-K gains (scalar or [K]).
      **kwargs: passed to ``cbf_filter`` (``low``, ``high`` required; ``margin``,
        ``slack_weight``, ``feas_tol``, ``iterations``).
    """
    for key in ("form", "dynamics", "h", "alpha", "dynamics_affine", "disturbance"):
        if key in kwargs:
            raise TypeError(f"hocbf does not take {key!r}")
    return cbf_filter(
        h=hocbf_barrier(h, dynamics_affine, alpha1),
        dynamics_affine=dynamics_affine,
        alpha=alpha2,
        form="continuous",
        **kwargs,
    )
