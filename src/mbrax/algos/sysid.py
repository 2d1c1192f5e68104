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

from mbrax.algos.identifiability import Combination, analyse, data_warnings, format_table
from mbrax.tasks.base import Task
from mbrax.types import Array, PRNGKey


class SysIdWarning(UserWarning):
    """The data do not identify some parameters (see :attr:`SysIdResult.warnings`)."""


class Dataset(NamedTuple):
    """Windows of measured data: start states, the actions of each window and the states
    measured after each of its steps."""

    x0: Array  # [W, S]
    us: Array  # [W, K, A]
    targets: Array  # [W, K, S]


class SysIdResult(NamedTuple):
    params: Any  # the full params NamedTuple, free fields at their estimates
    names: tuple[str, ...]  # the free parameters, in order
    estimates: np.ndarray  # [n]
    std_errors: np.ndarray  # [n] physical units; inf where the data do not identify it
    log_std_errors: np.ndarray  # [n] of log theta (~ relative standard errors)
    covariance: np.ndarray  # [n, n] of log theta (pseudo-inverse on identifiable directions)
    condition_number: float  # of J^T J in log parameters
    condition_number_scaled: float  # of the column-scaled J^T J (the correlation form)
    singular_values: np.ndarray  # of the column-scaled J, descending, excited parameters
    excitation: np.ndarray  # [n] RMS change of the residuals per unit change of log theta
    identifiable: tuple[Combination, ...]  # combinations, when some directions are not
    null_directions: np.ndarray  # [k, n] unidentifiable directions in log theta
    warnings: tuple[str, ...]
    residual_rms: float
    sigma2: float  # residual variance, dof-corrected
    cost: float  # 1/2 |r|^2 at the estimate
    n_residuals: int
    iterations: int
    converged: bool
    initial_states: np.ndarray | None  # [W, S] estimated segment starts (multiple shooting)


# ---------------------------------------------------------------------------------------------
# Data


def collect(
    task: Task, key: PRNGKey, actions: Array, x0: Array | None = None
) -> tuple[Array, Array]:
    """Run a task's own simulator under ``actions[T, A]`` and record its physical state.

    Returns (xs[T + 1, S], us[T, A]) with xs the task's state ``state.x`` (in the task's
    layout, process noise included if the task has it) and us the actions as applied
    (clipped to the task's bounds). ``x0`` overrides the reset state.
    """
    return _collect(task, key, jnp.asarray(actions, jnp.float32), x0)


@jax.jit(static_argnums=0)
def _collect(task, key, actions, x0):
    state, _ = task.reset(key)
    if x0 is not None:
        state = state._replace(x=jnp.asarray(x0, state.x.dtype))
    low = jnp.asarray(task.spec.act_low, jnp.float32)
    high = jnp.asarray(task.spec.act_high, jnp.float32)
    actions = jnp.clip(actions, low, high)

    def one(s, a):
        s, *_ = task.step(s, a)
        return s, s.x

    _, xs = jax.lax.scan(one, state, actions)
    return jnp.concatenate([state.x[None], xs], axis=0), actions


def make_dataset(xs: Array, us: Array, horizon: int = 1, stride: int | None = None) -> Dataset:
    """Windows of ``horizon`` steps from trajectories xs[(N,) T + 1, S], us[(N,) T, A].

    Windows start every ``stride`` steps (default 1: every step); a window never crosses from
    one trajectory into the next.
    """
    xs, us = np.asarray(xs), np.asarray(us)
    if xs.ndim == 2:
        xs, us = xs[None], us[None]
    if xs.shape[1] != us.shape[1] + 1:
        raise ValueError(f"need xs[T + 1] for us[T], got {xs.shape} and {us.shape}")
    t_len = us.shape[1]
    if horizon < 1 or horizon > t_len:
        raise ValueError(f"horizon must be in 1..{t_len}, got {horizon}")
    starts = np.arange(0, t_len - horizon + 1, stride or 1)
    j = starts[:, None] + np.arange(horizon)[None]  # [W, K]
    x0 = xs[:, starts].reshape(-1, xs.shape[-1])
    u = us[:, j].reshape(-1, horizon, us.shape[-1])
    tgt = xs[:, j + 1].reshape(-1, horizon, xs.shape[-1])
    return Dataset(x0=x0, us=u, targets=tgt)


def transitions_dataset(x: Array, u: Array, x_next: Array) -> Dataset:
    """A one-step dataset from transitions x[N, S], u[N, A] -> x_next[N, S]."""
    x, u, x_next = np.asarray(x), np.asarray(u), np.asarray(x_next)
    return Dataset(x0=x, us=u[:, None], targets=x_next[:, None])


# ---------------------------------------------------------------------------------------------
# Levenberg-Marquardt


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


# ---------------------------------------------------------------------------------------------
# Identification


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


# ---------------------------------------------------------------------------------------------
# Residual whiteness


class Whiteness(NamedTuple):
    """A portmanteau test of whether residuals are white (see :func:`residual_whiteness`)."""

    statistic: float  # Q
    threshold: float  # the (1 - alpha) quantile of chi^2(dof)
    dof: int
    p_value: float  # P(chi^2(dof) >= Q)
    white: bool  # Q <= threshold: whiteness is not rejected at level alpha
    lags: int
    rank: int  # the number of residual components the test used (rank of the covariance)
    autocorrelation: np.ndarray  # [lags, D, D] R_k[i, j] = corr(e_t[i], e_{t-k}[j])


def residual_whiteness(
    residuals: Array,
    lags: int | None = None,
    alpha: float = 0.01,
    fitted: int = 0,
    rcond: float = 1e-10,
) -> Whiteness:
    """Test whether residuals e[T, D] (or e[T]) in time order are white: serially uncorrelated
    at lags 1..``lags`` (default min(10, T // 5)), cross-correlations between components
    included.

    The statistic is the multivariate portmanteau statistic of Hosking (1980),

        Q = T^2 sum_{k=1..h} tr(C_k^T C_0^-1 C_k C_0^-1) / (T - k),
        C_k = 1/T sum_{t=k+1..T} (e_t - mean)(e_{t-k} - mean)^T,

    which for D = 1 is T^2 sum_k r_k^2 / (T - k), the Ljung-Box statistic times T / (T + 2)
    (r_k the lag-k autocorrelation). For white residuals (independent, identically
    distributed) Q is asymptotically chi^2 with dof = r^2 h - ``fitted`` degrees of freedom,
    r the rank of C_0 (components with an eigenvalue of C_0 below ``rcond`` times the largest,
    e.g. a state that the noise does not reach, are left out). Whiteness is rejected when Q
    exceeds the (1 - ``alpha``) quantile: a false alarm with probability about alpha.

    ``fitted``: the number of parameters estimated from the same data, subtracted from the
    degrees of freedom (for time-series models, where fitting lowers Q by about that many).
    The default 0 is conservative: asymptotically, fitting only shrinks the residual
    autocorrelations (their covariance becomes the identity minus a projection), so the
    false-alarm rate stays at or below alpha.

    For the one-step residuals x_{t+1} - f(x_t, u_t; theta) of a fit, coloured residuals say
    the model misses some dynamics (an unmodelled friction, an actuator lag, a wrong
    integrator): what it misses carries over from one step to the next. The mean is removed
    first, so a constant offset is not detected here.
    """
    from scipy import stats

    e = np.asarray(residuals, np.float64)
    if e.ndim == 1:
        e = e[:, None]
    if e.ndim != 2:
        raise ValueError(f"residuals must have shape [T] or [T, D], got {e.shape}")
    t_len = e.shape[0]
    h = max(1, min(10, t_len // 5)) if lags is None else int(lags)
    if not 1 <= h < t_len - 1:
        raise ValueError(f"need 1 <= lags < T - 1 = {t_len - 1}, got {h}")
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    if not np.all(np.isfinite(e)):
        raise ValueError("residuals must be finite")
    e = e - e.mean(axis=0)

    def cov(z, k):
        return z[k:].T @ z[: t_len - k] / t_len

    c0 = cov(e, 0)
    ev, vecs = np.linalg.eigh(c0)
    keep = ev > rcond * max(ev[-1], 0.0)
    rank = int(keep.sum())
    if rank == 0:
        raise ValueError("the residuals are constant: nothing to test")
    z = e @ (vecs[:, keep] / np.sqrt(ev[keep]))  # whitened: covariance I_rank at lag 0
    q = t_len**2 * sum(np.sum(cov(z, k) ** 2) / (t_len - k) for k in range(1, h + 1))
    dof = rank**2 * h - int(fitted)
    if dof < 1:
        raise ValueError(f"no degrees of freedom left: rank^2 lags - fitted = {dof}")
    threshold = float(stats.chi2.ppf(1.0 - alpha, dof))
    sd = np.sqrt(np.diag(c0))
    scale = np.where(sd > 0, 1.0 / np.where(sd > 0, sd, 1.0), 0.0)
    acf = np.stack([cov(e, k) * np.outer(scale, scale) for k in range(1, h + 1)])
    return Whiteness(
        statistic=float(q),
        threshold=threshold,
        dof=dof,
        p_value=float(stats.chi2.sf(q, dof)),
        white=bool(q <= threshold),
        lags=h,
        rank=rank,
        autocorrelation=acf,
    )


__all__ = [
    "Combination",
    "Dataset",
    "SysIdResult",
    "SysIdWarning",
    "Whiteness",
    "collect",
    "format_table",
    "identify",
    "levenberg_marquardt",
    "make_dataset",
    "residual_whiteness",
    "transitions_dataset",
]
