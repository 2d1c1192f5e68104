"""Iterative learning control: repeat an open-loop control sequence on the real system and
correct it with gradients through an (inaccurate) model.

Each trial runs the current controls u[T, A] on the real system from its fixed initial state
and records the real states x_real[T + 1, S]. The controls are then improved for the tracking
loss

    L(u) = sum_{t=1..T} |w_t * (x_t - x_ref_t)|^2 + c_u sum_t |u_t|^2
           + c_du sum_{t>=1} |u_t - u_{t-1}|^2,

with the derivatives of x_t with respect to u taken from the model ``f(x, u)`` linearised
*along the real trajectory*, at (x_real_t, u_t): "a forward pass through the real world, a
backward pass through the model" (Abbeel, Quigley & Ng, 2006, "Using inaccurate models in
reinforcement learning"). The residuals are the real ones, so a biased model only distorts
the direction of the correction, not its target: the trials converge to controls that track
well on the real system wherever the model's Jacobians are roughly right (the right signs and
orders of magnitude), although a plan optimised on the model alone may track badly.

The linearisation comes from a model rollout pinned to the real trajectory: each model step
adds the correction ``stop_gradient(x_real_{t+1} - f(x_t, u_t))``, so its forward values are
the real states while its derivatives are the model's (``dx_{t+1} = A_t dx_t + B_t du_t``
with A_t, B_t the model's Jacobians at the real (x_t, u_t)).

Updates (``method=``):

* ``"gauss-newton"`` (default): the damped least-squares step over the whole horizon,
  ``(J^T J + lambda I) du = -J^T r`` with J the stacked Jacobian of all residuals with respect
  to all controls (a dense [T A, T A] solve: fine for the short horizons of one experiment)
  and ``lambda = damping * mean(diag(J^T J))``;
* ``"gradient"``: ``du = -step_size * dL/du``.

Either way the new controls are clipped to [low, high]. The step length is searched on the
real system (a backtracking line search spread over the trials): a trial whose real loss is
not below the best so far is rejected, and the next update starts again from the best trial
with the step halved (``backtrack``); an accepted trial keeps the step (``regrow`` > 1
lengthens it again, up to the initial one, e.g. under measurement noise) and lowers the
Gauss-Newton damping (``damping_decay``). A model whose gain is too low (it predicts too weak
a response to u) overshoots at the full Gauss-Newton step; the search finds the shorter step
that converges, at the cost of the rejected trials. A learning gain ``step_size`` below 1
(0.5 to 0.7) from the start is the more robust choice when the model may be far off, the full
step the faster one when it is not. ``adaptive=False`` takes every step as it comes.

Everything inside a trial is jitted (compiled once per model step function and shapes); the
loop over trials is Python, since each trial is an experiment on the real system:
``real_rollout`` may be anything that maps controls to measured states, a simulator or a
Python-stepped environment. :func:`task_rollout` makes one from a :class:`mbrax.tasks.base.Task`
and :func:`plan_on_model` gives the naive alternative, the controls optimised on the model
alone (to be run open loop).
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mbrax.sysid import collect
from mbrax.tasks.base import Task
from mbrax.types import Array, PRNGKey

METHODS = ("gauss-newton", "gradient")


class ILCResult(NamedTuple):
    """The outcome of :func:`ilc`; per-trial arrays have a leading axis [trials].

    ``u`` is the best controls tried on the real system (lowest real loss); ``errors`` the
    tracking error of each trial, sqrt(mean_{t=1..T} |w_t * (x_t - x_ref_t)|^2) on the real
    states; ``losses`` the full loss L (control costs included); ``x_real`` and ``us`` the
    measured states and the controls of each trial; ``accepted`` whether a trial improved on
    the best so far; ``step`` the step length (Gauss-Newton gain or gradient step size) of
    the update that produced each trial's controls (the initial value for the first trial).
    """

    u: Array  # [T, A]
    errors: np.ndarray  # [trials]
    losses: np.ndarray  # [trials]
    x_real: Array  # [trials, T + 1, S]
    us: Array  # [trials, T, A]
    accepted: np.ndarray  # [trials] bool
    step: np.ndarray  # [trials]
    best_trial: int


# ---------------------------------------------------------------------------------------------
# Building blocks (pure, jittable)


def pinned_rollout(model_step: Callable[[Array, Array], Array], x_real: Array, u: Array) -> Array:
    """The model rollout pinned to the real trajectory: values x_real[1:], model derivatives.

    Returns xs[T, S] equal to ``x_real[1:]`` whose derivatives with respect to ``u[T, A]``
    are those of the model linearised at each real (x_real_t, u_t).
    """

    def one(x, inp):
        u_t, x_next_real = inp
        pred = model_step(x, u_t)
        x_next = pred + jax.lax.stop_gradient(x_next_real - pred)
        return x_next, x_next

    _, xs = jax.lax.scan(one, x_real[0], (u, x_real[1:]))
    return xs


def model_rollout(model_step: Callable[[Array, Array], Array], x0: Array, u: Array) -> Array:
    """The model's own open-loop rollout xs[T + 1, S] from x0 under u[T, A]."""

    def one(x, u_t):
        x = model_step(x, u_t)
        return x, x

    _, xs = jax.lax.scan(one, x0, u)
    return jnp.concatenate([x0[None], xs], axis=0)


def residuals(
    xs: Array,
    u: Array,
    x_ref: Array,
    weights: Array,
    control_cost: float = 0.0,
    smooth_cost: float = 0.0,
) -> Array:
    """The stacked residual vector r with L = |r|^2, for xs[T, S] (the states x_1..x_T).

    ``weights`` [S] or [T + 1, S] (diagonal) weigh the tracking errors; x_ref is [T + 1, S].
    """
    weights = jnp.broadcast_to(weights, x_ref.shape)
    track = (weights[1:] * (xs - x_ref[1:])).ravel()
    parts = [track, jnp.sqrt(control_cost) * u.ravel()]
    if u.shape[0] > 1:
        parts.append(jnp.sqrt(smooth_cost) * jnp.diff(u, axis=0).ravel())
    return jnp.concatenate(parts)


def tracking_error(x: Array, x_ref: Array, weights: Array) -> Array:
    """sqrt(mean_{t=1..T} |w_t * (x_t - x_ref_t)|^2) for x, x_ref[T + 1, S] (t = 0 is fixed)."""
    weights = jnp.broadcast_to(weights, x_ref.shape)
    e = weights[1:] * (x[1:] - x_ref[1:])
    return jnp.sqrt(jnp.mean(jnp.sum(e**2, axis=-1)))


@partial(jax.jit, static_argnames=("model_step", "method"))
def _linearise(model_step, method, x_real, u, x_ref, weights, control_cost, smooth_cost):
    """(H = J^T J, g = J^T r, loss) for Gauss-Newton, or (None, dL/du, loss) for gradient."""
    shape = u.shape

    def r_of(flat):
        uu = flat.reshape(shape)
        return residuals(
            pinned_rollout(model_step, x_real, uu), uu, x_ref, weights, control_cost, smooth_cost
        )

    flat = u.ravel()
    r = r_of(flat)
    loss = r @ r
    if method == "gradient":
        g = jax.grad(lambda f: jnp.sum(r_of(f) ** 2))(flat)
        return None, g.reshape(shape), loss
    jac = jax.jacfwd(r_of)(flat)
    return jac.T @ jac, jac.T @ r, loss


def _gn_step(h, g, u, damping, step_size, low, high):
    """The damped Gauss-Newton step, solved in float64 with numpy (a small dense system)."""
    h, g = np.asarray(h, np.float64), np.asarray(g, np.float64)
    lam = damping * np.mean(np.diag(h)) + np.finfo(np.float64).tiny
    du = np.linalg.solve(h + lam * np.eye(h.shape[0]), -g)
    return jnp.clip(u + jnp.asarray(step_size * du.reshape(u.shape), u.dtype), low, high)


@jax.jit
def _gradient_step(g, u, step_size, low, high):
    return jnp.clip(u - step_size * g, low, high)


# ---------------------------------------------------------------------------------------------
# The trial loop


def ilc(
    real_rollout: Callable[[Array], Array],
    model_step: Callable[[Array, Array], Array],
    x_ref: Array,
    u_init: Array,
    *,
    weights: Array | None = None,
    trials: int = 10,
    method: str = "gauss-newton",
    step_size: float | None = None,
    damping: float = 1e-3,
    control_cost: float = 0.0,
    smooth_cost: float = 0.0,
    low: float | Array = -1.0,
    high: float | Array = 1.0,
    adaptive: bool = True,
    backtrack: float = 0.5,
    regrow: float = 1.0,
    damping_decay: float = 0.3,
    min_damping: float = 1e-6,
    callback: Callable[[int, float, bool], None] | None = None,
) -> ILCResult:
    """Iterative learning control of the open-loop controls u[T, A] to track x_ref[T + 1, S].

    ``real_rollout(u[T, A]) -> x[T + 1, S]`` runs one trial on the real system from its
    fixed initial state (x[0]) and returns the measured states, in the same layout as the
    model's ``model_step(x[S], u[A]) -> x'[S]`` and as ``x_ref``. ``weights`` ([S] or
    [T + 1, S], diagonal; default ones) weigh the tracking errors. ``trials`` counts the real
    rollouts (the first runs ``u_init``, each later one the update computed from the best
    trial so far). ``method`` is ``"gauss-newton"`` (damped least squares over the horizon,
    ``damping`` relative to the mean diagonal of J^T J; ``step_size``, default 1, is the
    learning gain that scales the step) or ``"gradient"`` (``step_size`` required; it
    multiplies dL/du, whose scale grows with the horizon and the weights). ``control_cost``
    and ``smooth_cost`` weigh |u_t|^2 and |u_t - u_{t-1}|^2. Controls are clipped to
    [low, high]. ``callback(trial, error, accepted)`` is called after each trial.

    With ``adaptive`` the step length is searched on the real system: a trial whose loss is
    not below the best so far is rejected, and the next update restarts from the best trial
    with the step scaled by ``backtrack``; an accepted trial scales it by ``regrow``, up to
    the initial ``step_size``, and the Gauss-Newton damping by ``damping_decay`` (down to
    ``min_damping``). Without it every update starts from the latest trial, at a fixed step.

    The jitted linearisation is cached on ``model_step`` (by identity) and the shapes: pass
    the same function object to later calls to reuse the compilation.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method '{method}'; choose one of {METHODS}")
    if method == "gradient" and step_size is None:
        raise ValueError("method='gradient' needs a step_size")
    if trials < 1:
        raise ValueError("trials must be at least 1")
    u = jnp.asarray(u_init)
    if u.ndim != 2:
        raise ValueError(f"u_init must be [T, A], got shape {u.shape}")
    dtype = u.dtype if jnp.issubdtype(u.dtype, jnp.floating) else jnp.float32
    u = u.astype(dtype)
    x_ref = jnp.asarray(x_ref, dtype)
    t_len = u.shape[0]
    if x_ref.ndim != 2 or x_ref.shape[0] != t_len + 1:
        raise ValueError(f"x_ref must be [T + 1, S] = [{t_len + 1}, S], got {x_ref.shape}")
    s_dim = x_ref.shape[1]
    w = jnp.ones((s_dim,), dtype) if weights is None else jnp.asarray(weights, dtype)
    w = jnp.broadcast_to(w, (t_len + 1, s_dim))
    low = jnp.broadcast_to(jnp.asarray(low, dtype), u.shape[1:])
    high = jnp.broadcast_to(jnp.asarray(high, dtype), u.shape[1:])
    if bool(jnp.any(low > high)):
        raise ValueError("low must not exceed high")
    u = jnp.clip(u, low, high)
    c_u = jnp.asarray(control_cost, dtype)
    c_du = jnp.asarray(smooth_cost, dtype)
    max_step = 1.0 if step_size is None else float(step_size)
    step, lam = max_step, float(damping)

    errors, losses, xs_all, us_all, accepted, steps = [], [], [], [], [], []
    best = None  # (loss, u, linearisation) of the best trial so far
    for k in range(trials):
        x = jnp.asarray(real_rollout(u), dtype)
        if x.shape != (t_len + 1, s_dim):
            raise ValueError(f"real_rollout returned {x.shape}, expected {(t_len + 1, s_dim)}")
        lin = _linearise(model_step, method, x, u, x_ref, w, c_u, c_du)
        loss = float(lin[2])
        if not np.isfinite(loss):
            if best is None:
                raise ValueError(f"the first trial's loss is {loss}: check real_rollout, x_ref")
            loss = np.inf
        ok = best is None or loss < best[0] or (not adaptive and np.isfinite(loss))
        errors.append(float(tracking_error(x, x_ref, w)))
        losses.append(loss)
        xs_all.append(x)
        us_all.append(u)
        accepted.append(ok)
        steps.append(step)
        if callback is not None:
            callback(k, errors[-1], ok)
        if ok:
            if best is not None and adaptive:
                step = min(step * regrow, max_step)
                lam = max(lam * damping_decay, min_damping)
            best = (loss, u, lin)
        elif adaptive:
            step = step * backtrack
        if k == trials - 1:
            break
        _, u_b, (h, g, _) = best
        if method == "gauss-newton":
            u = _gn_step(h, g, u_b, lam, step, low, high)
        else:
            u = _gradient_step(g, u_b, jnp.asarray(step, dtype), low, high)

    best_k = int(np.argmin(losses))
    return ILCResult(
        u=us_all[best_k],
        errors=np.asarray(errors),
        losses=np.asarray(losses),
        x_real=jnp.stack(xs_all),
        us=jnp.stack(us_all),
        accepted=np.asarray(accepted),
        step=np.asarray(steps),
        best_trial=best_k,
    )


# ---------------------------------------------------------------------------------------------
# Conveniences


def plan_on_model(
    model_step: Callable[[Array, Array], Array],
    x0: Array,
    x_ref: Array,
    u_init: Array,
    *,
    iterations: int = 30,
    **kwargs,
) -> ILCResult:
    """The naive alternative to ILC: optimise u on the model alone (to run it open loop).

    Damped Gauss-Newton on the model's own rollout from ``x0``: :func:`ilc` with the model in
    place of the real system, ``iterations`` model "trials" and the same keyword arguments.
    The result's ``u`` is the model's plan and ``errors`` its *predicted* tracking errors.
    """
    x0 = jnp.asarray(x0)
    rollout = jax.jit(lambda u: model_rollout(model_step, x0, u))
    return ilc(rollout, model_step, x_ref, u_init, trials=iterations, **kwargs)


def task_rollout(
    task: Task,
    x0: Array,
    *,
    key: PRNGKey | None = None,
    to_model: Callable[[Array], Array] | None = None,
) -> Callable[[Array], Array]:
    """A ``real_rollout`` for :func:`ilc` from a task's own simulator, started at ``x0``.

    Each call runs ``task.step`` from ``x0`` (in the task's state layout) under the controls,
    clipped to the task's bounds, and returns the states mapped by ``to_model`` (e.g.
    ``partial(physics.from_task_state, params)`` for the cart-pole's layout). ``key`` seeds
    the task's noise if it has any (every trial then sees the same noise).
    """
    key = jax.random.PRNGKey(0) if key is None else key
    x0 = jnp.asarray(x0, jnp.float32)
    convert = (lambda x: x) if to_model is None else to_model

    @jax.jit
    def rollout(u):
        xs, _ = collect(task, key, u, x0=x0)
        return convert(xs)

    return rollout


__all__ = [
    "METHODS",
    "ILCResult",
    "ilc",
    "model_rollout",
    "pinned_rollout",
    "plan_on_model",
    "residuals",
    "task_rollout",
    "tracking_error",
]
