"""System identification of physical parameters by Levenberg-Marquardt least squares.

Given measured trajectories of the physical state and a parametric step function
``step_fn(params, x, u) -> x'`` (e.g. :func:`mbrax.models.physics.make_step`), find the free
parameters theta minimising

    sum_windows sum_{j=1..k} 1/2 |w * (x_{t+j} - f^j(x_t, u_t..u_{t+j-1}; theta))|^2,

the one-step prediction error for k = 1 (equation error: the maximum-likelihood fit under
process noise) or the error of k-step rollouts from the measured x_t (``horizon=k``). With
``free_initial_states=True`` the data are cut into segments of k steps whose initial states
are decision variables too (multiple shooting; the output-error fit, right under observation
noise): residuals are then the measured minus predicted states at every point of a segment,
its first included.

Free parameters are optimised in log space (theta = exp(phi), so they stay positive); the
Jacobians come from ``jax.jacfwd`` and the whole iteration is jitted; everything runs in
float64. Afterwards the information matrix F = J^T J (in log parameters; for multiple
shooting, its Schur complement over the initial states) gives:

* standard errors from sigma^2 F^-1 with sigma^2 = |r|^2 / (m - n) (dof-corrected); in
  physical units by the delta method (se_theta = theta * se_phi);
* the condition numbers of F and of its column-scaled (correlation) form;
* warnings when a parameter has no effect on the predictions (not excited: a zero or
  constant input, a state that never moves), when it is poorly determined (relative standard
  error above ``poor_rel_se``), when F is ill-conditioned, and when F is singular: then the
  directions of its (numerical) null space are unidentifiable and the report lists the
  identifiable combinations, monomials prod theta_i^w_i with w orthogonal to the null space
  (for a pendulum with mass, damping and gear free: only gear/mass and damping/mass).

The standard errors assume independent, equal-variance residuals (after the weights): exact
for one-step residuals under isotropic process noise, approximate for k-step residuals, which
are correlated along a window.
"""

from __future__ import annotations

import warnings as _warnings
from collections.abc import Callable, Sequence
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mbrax.sysid.data import Dataset, make_dataset
from mbrax.sysid.identifiability import analyse, data_warnings
from mbrax.sysid.result import SysIdResult, SysIdWarning
from mbrax.types import Array


class _LMState(NamedTuple):
    cand: Array  # the candidate point to evaluate next
    predicted: Array  # the decrease of the cost the linear model predicts for it
    p: Array  # the best point so far, its residual, Jacobian and cost
    r: Array
    jac: Array
    cost: Array
    lam: Array
    nu: Array
    it: Array
    done: Array
    converged: Array


def levenberg_marquardt(
    residual: Callable[[Array], Array],
    p0: Array,
    *,
    max_iter: int = 100,
    xtol: float = 1e-10,
    ftol: float = 1e-12,
    gtol: float = 1e-14,
    lam0: float = 1e-3,
) -> tuple[Array, Array, Array, Array, Array, Array]:
    """Minimise 1/2 |residual(p)|^2, jitted, with Marquardt's diagonal scaling and Nielsen's
    damping update. Returns (p, residual, Jacobian, cost, iterations, converged) at the end.

    Converged when the step is below ``xtol * (|p| + xtol)``, the relative decrease of the
    cost below ``ftol``, or the gradient's largest entry below ``gtol * (1 + cost)``. The model
    is traced once: each iteration evaluates residual and Jacobian at one candidate point.
    """

    return jax.jit(
        partial(_lm_loop, residual, max_iter=max_iter, xtol=xtol, ftol=ftol, gtol=gtol, lam0=lam0)
    )(p0)


def _lm_loop(residual, p0, *, max_iter, xtol, ftol, gtol, lam0):
    """The Levenberg-Marquardt iteration (to be called under jit)."""

    def lin(p):
        r = residual(p)
        return r, r

    jac_aux = jax.jacfwd(lin, has_aux=True)
    dtype = p0.dtype
    m = jax.eval_shape(residual, p0).shape[0]
    inf = jnp.asarray(jnp.inf, dtype)
    tiny = jnp.finfo(dtype).tiny
    s0 = _LMState(
        cand=p0,
        predicted=inf,
        p=p0,
        r=jnp.zeros((m,), dtype),
        jac=jnp.zeros((m, p0.shape[0]), dtype),
        cost=inf,
        lam=jnp.asarray(lam0, dtype),
        nu=jnp.asarray(2.0, dtype),
        it=jnp.zeros((), jnp.int32),
        done=jnp.zeros((), bool),
        converged=jnp.zeros((), bool),
    )

    def cond(s):
        return (~s.done) & (s.it <= max_iter)

    def body(s):
        jac_c, r_c = jac_aux(s.cand)
        cost_c = 0.5 * r_c @ r_c
        first = s.it == 0
        accept = first | (jnp.isfinite(cost_c) & (cost_c < s.cost))
        rho = (s.cost - cost_c) / jnp.maximum(s.predicted, tiny)
        shrink = jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
        lam = jnp.where(first, s.lam, jnp.where(accept, s.lam * shrink, s.lam * s.nu))
        nu = jnp.where(accept, 2.0, 2.0 * s.nu)
        p = jnp.where(accept, s.cand, s.p)
        r = jnp.where(accept, r_c, s.r)
        jac = jnp.where(accept, jac_c, s.jac)
        cost = jnp.where(accept, cost_c, s.cost)
        step = jnp.linalg.norm(s.cand - s.p)
        small_step = ~first & (step <= xtol * (jnp.linalg.norm(s.p) + xtol))
        small_df = ~first & accept & (s.cost - cost_c <= ftol * s.cost)
        g = jac.T @ r
        small_g = jnp.max(jnp.abs(g)) <= gtol * (1.0 + cost)
        converged = small_step | small_df | small_g
        a = jac.T @ jac
        dg = jnp.diag(a)
        dg = jnp.maximum(dg, 1e-12 * jnp.max(dg) + tiny)
        delta = -jnp.linalg.solve(a + lam * jnp.diag(dg), g)
        predicted = -(delta @ g + 0.5 * delta @ (a @ delta))
        return _LMState(
            cand=p + delta,
            predicted=predicted,
            p=p,
            r=r,
            jac=jac,
            cost=cost,
            lam=lam,
            nu=nu,
            it=s.it + 1,
            done=converged | (lam > 1e20),
            converged=converged,
        )

    s = jax.lax.while_loop(cond, body, s0)
    return s.p, s.r, s.jac, s.cost, s.it - 1, s.converged


def identify(
    step_fn: Callable[[Any, Array, Array], Array],
    data: Dataset | tuple[Array, Array],
    init: Any,
    free: Sequence[str],
    *,
    horizon: int = 1,
    stride: int | None = None,
    free_initial_states: bool = False,
    weights: Array | None = None,
    max_iter: int = 100,
    xtol: float = 1e-10,
    ftol: float = 1e-12,
    rcond: float = 1e-10,
    ill_conditioned: float = 1e6,
    poor_rel_se: float = 0.5,
    warn: bool = True,
) -> SysIdResult:
    """Identify the ``free`` fields of the params NamedTuple ``init`` (their initial guesses;
    the other fields stay fixed) from ``data``: a :class:`Dataset`, or trajectories
    (xs[(N,) T + 1, S], us[(N,) T, A]) cut into windows of ``horizon`` steps every ``stride``
    steps (default: every step; with ``free_initial_states``, non-overlapping segments).

    ``weights[S]`` scale the residual of each state component (e.g. 1 / typical size); the
    standard errors assume the weighted residuals independent with equal variance.
    ``rcond``: eigenvalues of the scaled J^T J below rcond times the largest are treated as
    zero (unidentifiable); ``ill_conditioned``: a scaled condition number above it is warned
    about; ``poor_rel_se``: a relative standard error above it is warned about. With ``warn``
    the warnings are also issued as :class:`SysIdWarning`.
    """
    free = tuple(free)
    fields = getattr(type(init), "_fields", None)
    if fields is None:
        raise TypeError("init must be a NamedTuple of parameters")
    unknown = [f for f in free if f not in fields]
    if unknown or not free or len(set(free)) != len(free):
        raise ValueError(f"free must name fields of {type(init).__name__}: {unknown or free}")
    theta0 = np.array([float(getattr(init, f)) for f in free])
    if np.any(theta0 <= 0):
        bad = [f for f, v in zip(free, theta0, strict=True) if v <= 0]
        raise ValueError(f"free parameters need positive initial guesses (log space): {bad}")
    if not isinstance(data, Dataset):
        xs, us = data
        if stride is None and free_initial_states:
            stride = horizon
        data = make_dataset(xs, us, horizon, stride)

    with jax.enable_x64(True):
        return _identify64(
            step_fn,
            data,
            init,
            free,
            theta0,
            free_initial_states,
            weights,
            max_iter,
            xtol,
            ftol,
            rcond,
            ill_conditioned,
            poor_rel_se,
            warn,
        )


def _identify64(
    step_fn,
    data,
    init,
    free,
    theta0,
    free_initial_states,
    weights,
    max_iter,
    xtol,
    ftol,
    rcond,
    ill_conditioned,
    poor_rel_se,
    warn,
):
    x0 = np.asarray(data.x0, np.float64)
    us = np.asarray(data.us, np.float64)
    targets = np.asarray(data.targets, np.float64)
    n_win, horizon, s_dim = targets.shape
    w = np.ones((s_dim,)) if weights is None else np.asarray(weights, np.float64)
    n = len(free)
    base = jax.tree.map(lambda v: jnp.asarray(v, jnp.float64), init)
    p0 = np.log(theta0)
    if free_initial_states:
        p0 = np.concatenate([p0, x0.reshape(-1)])
    free_idx = jnp.asarray([init._fields.index(f) for f in free], jnp.int32)
    fit = partial(
        _fit,
        free_idx=free_idx,
        base=base,
        x0=x0,
        us=us,
        targets=targets,
        w=w,
        step_fn=step_fn,
        free_initial_states=free_initial_states,
    )
    p, r, jac, cost, iters, converged = fit(
        jnp.asarray(p0, jnp.float64), max_iter=max_iter, xtol=xtol, ftol=ftol
    )
    p, r, jac = np.asarray(p), np.asarray(r), np.asarray(jac)

    m, n_total = jac.shape
    info = jac.T @ jac
    fisher = info[:n, :n]
    if free_initial_states:  # the information on theta with the initial states eliminated
        fxx = info[n:, n:]
        ftx = info[:n, n:]
        fisher = fisher - ftx @ np.linalg.solve(fxx, ftx.T)
    dof = max(m - n_total, 1)
    sigma2 = float(r @ r) / dof

    phi = p[:n]
    theta = np.exp(phi)
    msgs: list[str] = []
    if not bool(converged):
        msgs.append(
            f"Levenberg-Marquardt did not converge in {int(iters)} iterations; "
            "the estimates and their errors are unreliable"
        )
    msgs += data_warnings(np.asarray(data.x0), np.asarray(data.us), np.asarray(data.targets))

    def exact_symmetry(directions: np.ndarray) -> np.ndarray:
        """Whether moving along each log-direction (by 0.3, in a ball where a merely local
        null direction changes the predictions) leaves the residuals unchanged."""
        rs = []
        for d in directions:
            q = p.copy()
            q[:n] += 0.3 * d
            rs.append(np.asarray(fit(jnp.asarray(q), max_iter=0, xtol=xtol, ftol=ftol)[1]))
        rs = np.stack(rs)
        change = np.sqrt(np.mean((rs - r[None]) ** 2, axis=1))
        return change <= 1e-9 * (np.sqrt(np.mean((targets * w) ** 2)) + 1e-12)

    analysis = analyse(
        fisher, free, phi, sigma2, m, rcond, ill_conditioned, poor_rel_se, exact_symmetry
    )
    msgs += analysis["warnings"]

    estimates = dict(zip(free, theta.tolist(), strict=True))
    params = init._replace(**estimates)
    result = SysIdResult(
        params=params,
        names=free,
        estimates=theta,
        std_errors=theta * analysis["log_se"],
        log_std_errors=analysis["log_se"],
        covariance=analysis["cov"],
        condition_number=analysis["cond"],
        condition_number_scaled=analysis["cond_scaled"],
        singular_values=analysis["sv"],
        excitation=analysis["excitation"],
        identifiable=analysis["combinations"],
        null_directions=analysis["null"],
        warnings=tuple(msgs),
        residual_rms=float(np.sqrt(np.mean(r**2))),
        sigma2=sigma2,
        cost=float(cost),
        n_residuals=int(m),
        iterations=int(iters),
        converged=bool(converged),
        initial_states=p[n:].reshape(n_win, s_dim) if free_initial_states else None,
    )
    if warn:
        for msg in msgs:
            _warnings.warn(msg, SysIdWarning, stacklevel=3)
    return result


def _make_residual(step_fn, free_idx, free_initial_states, base, x0, us, targets, w):
    """residual(p) for p = [log theta_free, (segment starts)]: measured minus predicted.

    ``free_idx`` (traced) picks the free fields of the params NamedTuple ``base``, so one
    compilation serves every free set of the same size."""
    n = free_idx.shape[0]
    n_win, _, s_dim = targets.shape
    values = jnp.stack([jnp.asarray(v) for v in base])

    def rollout(params, x, u_seq):
        def one(x, u):
            x = step_fn(params, x, u)
            return x, x

        return jax.lax.scan(one, x, u_seq)[1]  # [K, S]

    def residual(p):
        new = values.at[free_idx].set(jnp.exp(p[:n]))
        params = type(base)(*(new[i] for i in range(len(base))))
        starts = p[n:].reshape(n_win, s_dim) if free_initial_states else x0
        pred = jax.vmap(rollout, (None, 0, 0))(params, starts, us)
        r = ((targets - pred) * w).reshape(-1)
        if free_initial_states:
            r = jnp.concatenate([((x0 - starts) * w).reshape(-1), r])
        return r

    return residual


@partial(jax.jit, static_argnames=("step_fn", "free_initial_states"))
def _fit(p0, free_idx, base, x0, us, targets, w, max_iter, xtol, ftol, *, step_fn,
         free_initial_states):  # fmt: skip
    """Jitted identification. The compiled code is reused for the same step function, params
    type, number of free parameters and data shapes (``max_iter`` 0: just evaluate at p0)."""
    residual = _make_residual(step_fn, free_idx, free_initial_states, base, x0, us, targets, w)
    return _lm_loop(residual, p0, max_iter=max_iter, xtol=xtol, ftol=ftol, gtol=1e-14, lam0=1e-3)
