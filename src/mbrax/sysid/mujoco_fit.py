"""Derivative-free identification of MuJoCo model parameters by the cross-entropy method.

The lecture's "mujoco -> CEM" idea: treat the simulator as a black box, sample candidate
physical parameters, simulate the recorded experiments with each candidate and keep the ones
whose simulated trajectories match the recordings best. No gradients of the simulator are
needed, so any ``mujoco.MjModel`` field can be fitted (here: body masses, joint damping,
armature, stiffness, friction loss and actuator gears).

The search runs the cross-entropy method (CEM; Rubinstein 1999, "The cross-entropy method for
combinatorial and continuous optimization"; Rubinstein & Kroese 2004, *The Cross-Entropy
Method*) over the log-parameters phi = log(theta), with a Gaussian N(mu, C) whose samples are
clipped to log-bounds. Each iteration draws ``population`` candidates, evaluates

    L(theta) = 1/N sum_trajectories sum_{t=1..T} sum_d ((x_sim[t, d] - x_rec[t, d]) / s_d)^2,

(the sum of squared state errors, scaled per state dimension by ``s_d`` and divided by the
number N of compared entries; the initial states, equal by construction, are left out) and
refits mu and C to the ``elites`` best. Every trajectory is re-simulated from its own recorded
initial state (qpos, qvel) under its own recorded controls: an open-loop output-error fit.
Since theta = exp(phi), the parameters stay positive and sqrt(diag C) is a relative spread
(0.05 is about +-5%).

By default C is a full covariance, measured about the previous mean (the rank-mu update of
CMA-ES; Hansen 2016, "The CMA evolution strategy: a tutorial") and smoothed,
mu, C <- 0.5 old + 0.5 elite statistics. The classic CEM (diagonal, about the elites' own mean,
no smoothing; ``covariance="diag", centre="elites", smoothing=0``) contracts faster than it
travels along the elongated valleys that correlated parameters make (pole mass with hinge
damping, say) and stalls: on the cart-pole of the tests, after 30 iterations it stops up to
~50% off (the weakly excited slider damping; the masses ~15%), where the default is within 0.1%.

Identifiability: scaling every mass, inertia, armature, damping, stiffness and gear by a factor
leaves the motion of a model unchanged under gravity and the same controls (all terms of
M(q) qdd + c(q, qd) + g(q) + D qd = G u scale together), so at least one of them must be known:
fix the gear (or one mass) and fit the rest.

The model side (the fields that can be fitted and their units, reading and writing them,
simulating experiments) is :mod:`mbrax.sysid.mujoco_model`; NumPy/MuJoCo code, no JAX.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import NamedTuple

import mujoco
import numpy as np

from mbrax.sysid.mujoco_model import (
    CARTPOLE_XML,
    Param,
    Spec,
    Trajectory,
    _check_controls,
    _initial_state,
    _mj_rollout,
    _rollout,
    _write,
    cartpole_model,
    get_values,
    record,
    resolve_spec,
    simulate,
    with_values,
)


class MujocoFitResult(NamedTuple):
    spec: tuple[Param, ...]
    values: np.ndarray  # [n] the best parameters found, physical units
    params: dict  # {(field, name): value} of ``values``, for :func:`simulate`
    loss: float  # L(values)
    mean: np.ndarray  # [n] exp of the final CEM mean
    std: np.ndarray  # [n] final elite std of log theta (~ relative spread)
    loss_history: np.ndarray  # [iterations] the best loss of each iteration's population
    elite_loss_history: np.ndarray  # [iterations] the mean loss of each iteration's elites
    mean_history: np.ndarray  # [iterations + 1, n] exp(mu), the initial guess first
    std_history: np.ndarray  # [iterations + 1, n] sigma, init_std first
    state_scale: np.ndarray  # [nq + nv] the s_d the errors were divided by
    evaluations: int  # candidates simulated (each over all trajectories)


def _check_trajectories(model, trajectories) -> list[Trajectory]:
    if isinstance(trajectories, Trajectory):
        trajectories = [trajectories]
    out = []
    nx = model.nq + model.nv
    for i, traj in enumerate(trajectories):
        states, controls = (np.asarray(a, dtype=np.float64) for a in traj)
        if states.ndim != 2 or states.shape[1] != nx or states.shape[0] < 2:
            raise ValueError(
                f"trajectory {i}: states must have shape [T + 1, nq + nv] = [T + 1 >= 2, {nx}],"
                f" got {states.shape}"
            )
        controls = _check_controls(model, controls, f"trajectory {i}: controls")
        if controls.shape[0] != states.shape[0] - 1:
            raise ValueError(
                f"trajectory {i}: {states.shape[0]} states need {states.shape[0] - 1} controls "
                f"(states[T + 1], controls[T]), got {controls.shape[0]}"
            )
        if not (np.all(np.isfinite(states)) and np.all(np.isfinite(controls))):
            raise ValueError(f"trajectory {i}: states and controls must be finite")
        out.append(Trajectory(states, controls))
    if not out:
        raise ValueError("need at least one trajectory")
    return out


def fit_mujoco_params(
    model: mujoco.MjModel,
    spec: Spec,
    trajectories: Sequence[Trajectory | tuple],
    *,
    population: int = 64,
    elites: int = 8,
    iterations: int = 20,
    init_std: float | Sequence[float] = 0.5,
    seed: int = 0,
    bounds: Sequence[tuple[float, float]] | None = None,
    init: Sequence[float] | None = None,
    state_scale: Sequence[float] | None = None,
    smoothing: float = 0.5,
    covariance: str = "full",
    centre: str = "previous",
    min_std: float = 0.0,
    threads: int = 1,
) -> MujocoFitResult:
    """Fit the parameters ``spec`` of ``model`` to recorded trajectories by CEM.

    Args:
      model: the ``mujoco.MjModel`` to identify; its values of the fitted fields are the
        initial guess (unless ``init``); it is not changed.
      spec: the parameters, ``[("body_mass", "pole"), ("dof_damping", "hinge"), ...]``
        (see :class:`Param`).
      trajectories: :class:`Trajectory` s (or (states, controls) pairs) with
        ``states[T + 1, nq + nv]`` (qpos, qvel; the first row is the initial state the fit
        re-simulates from) and ``controls[T, nu]``; T may differ between trajectories.
      population, elites: candidates per iteration and how many best of them refit the
        sampling distribution.
      iterations: CEM iterations (``population * iterations`` candidates, each simulated
        over all trajectories).
      init_std: initial std of log theta (0.5: about a factor e^0.5 = 1.65 either way);
        a scalar or one per parameter.
      seed: of the NumPy generator; the fit is deterministic given it.
      bounds: ``(low, high)`` per parameter in physical units (> 0); default: a factor 10
        around the initial guess. Samples are clipped to them in log space.
      init: initial guess ``[n]`` in physical units instead of the model's values.
      state_scale: ``s_d`` per state dimension ``[nq + nv]``; default: the std of the
        recorded states over all trajectories and steps (1 where a dimension is constant).
      smoothing: mu, cov <- smoothing * old + (1 - smoothing) * elite statistics.
      covariance: ``"full"`` (the elites' covariance: the search follows correlated valleys,
        e.g. pole mass vs hinge damping) or ``"diag"`` (per-parameter variances only).
      centre: the elites' spread is measured about the ``"previous"`` mean (the rank-mu
        covariance update of CMA-ES, Hansen 2016, "The CMA evolution strategy: a tutorial":
        the distribution stretches along the direction it moves in) or about the
        ``"elites"``' own mean (the classic CEM, which shrinks faster than it moves in an
        elongated valley and can stall short of the minimum).
      min_std: floor on sigma (keeps the search from collapsing early; 0: none).
      threads: worker threads of ``mujoco.rollout`` (1: in the calling thread).

    Returns:
      :class:`MujocoFitResult`: ``values`` (the lowest-loss candidate evaluated, the final
      mean included) and ``params`` (the same as {(field, name): value}), the per-iteration
      ``loss_history`` and ``elite_loss_history``, the final elite ``std`` of log theta (a
      spread of the search, not a standard error), the mean/std histories and the
      ``state_scale`` used.
    """
    resolved = resolve_spec(model, spec)
    params = tuple(r.param for r in resolved)
    n = len(resolved)
    if n == 0:
        raise ValueError("spec lists no parameters")
    if not 1 <= elites <= population:
        raise ValueError(f"need 1 <= elites <= population, got {elites}, {population}")
    if iterations < 1:
        raise ValueError(f"need iterations >= 1, got {iterations}")
    if covariance not in ("full", "diag"):
        raise ValueError(f"covariance must be 'full' or 'diag', got {covariance!r}")
    if centre not in ("previous", "elites"):
        raise ValueError(f"centre must be 'previous' or 'elites', got {centre!r}")
    if not 0.0 <= smoothing < 1.0:
        raise ValueError(f"smoothing must be in [0, 1), got {smoothing}")
    trajs = _check_trajectories(model, trajectories)

    x0 = get_values(model, spec) if init is None else np.asarray(init, dtype=np.float64)
    if x0.shape != (n,) or not np.all(np.isfinite(x0) & (x0 > 0)):
        raise ValueError(f"the initial guess must be {n} positive values, got {x0}")
    if bounds is None:
        lo, hi = x0 / 10.0, x0 * 10.0
    else:
        b = np.asarray(bounds, dtype=np.float64)
        if b.shape != (n, 2) or not np.all((b[:, 0] > 0) & (b[:, 0] < b[:, 1])):
            raise ValueError(f"bounds must be {n} pairs 0 < low < high, got {bounds}")
        lo, hi = b[:, 0], b[:, 1]
    log_lo, log_hi = np.log(lo), np.log(hi)
    mu = np.clip(np.log(x0), log_lo, log_hi)
    sigma = np.broadcast_to(np.asarray(init_std, dtype=np.float64), (n,)).copy()
    if not np.all(sigma > 0):
        raise ValueError(f"init_std must be positive, got {init_std}")
    cov = np.diag(sigma**2)

    all_states = np.concatenate([t.states for t in trajs], axis=0)
    if state_scale is None:
        scale = all_states.std(axis=0)
        scale = np.where(scale > 1e-12, scale, 1.0)
    else:
        scale = np.asarray(state_scale, dtype=np.float64)
        if scale.shape != (model.nq + model.nv,) or not np.all(scale > 0):
            raise ValueError(f"state_scale must be {model.nq + model.nv} positive values")
    n_entries = sum(t.controls.shape[0] for t in trajs) * scale.size

    # One private model per candidate (the caller's model is never written) and the initial
    # states of the recordings (full physics state vectors for mujoco.rollout).
    reference = copy.copy(model)
    models = [copy.copy(model) for _ in range(population)]
    datas = [mujoco.MjData(model) for _ in range(max(1, threads))]
    nq = model.nq
    s0 = np.stack(
        [_initial_state(model, datas[0], t.states[0, :nq], t.states[0, nq:]) for t in trajs]
    )

    pool = None
    if _mj_rollout is not None and threads > 1:
        pool = _mj_rollout.Rollout(nthread=threads)

    def losses(log_values: np.ndarray) -> np.ndarray:
        batch = models[: len(log_values)]
        for m, lv in zip(batch, log_values, strict=True):
            _write(m, reference, resolved, np.exp(lv), datas[0])
        total = np.zeros(len(batch))
        for k, t in enumerate(trajs):
            controls = np.broadcast_to(t.controls, (len(batch), *t.controls.shape))
            sim = _rollout(batch, datas, np.repeat(s0[k][None], len(batch), 0),
                           np.ascontiguousarray(controls), pool)  # fmt: skip
            err = (sim - t.states[None, 1:]) / scale
            total += np.einsum("btd,btd->b", err, err)
        total /= n_entries
        return np.where(np.isfinite(total), total, np.inf)

    rng = np.random.default_rng(seed)
    best_loss, best = np.inf, mu.copy()
    loss_hist, elite_hist = [], []
    mean_hist, std_hist = [np.exp(mu)], [sigma.copy()]
    try:
        for _ in range(iterations):
            # sample N(mu, cov) through a symmetric square root (robust to a singular cov)
            w, v = np.linalg.eigh(cov)
            root = (v * np.sqrt(np.maximum(w, 0.0))) @ v.T
            samples = mu + rng.standard_normal((population, n)) @ root
            samples = np.clip(samples, log_lo, log_hi)
            loss = losses(samples)
            order = np.argsort(loss, kind="stable")
            elite = samples[order[:elites]]
            if loss[order[0]] < best_loss:
                best_loss, best = float(loss[order[0]]), samples[order[0]].copy()
            loss_hist.append(float(loss[order[0]]))
            elite_hist.append(float(np.mean(loss[order[:elites]])))
            dev = elite - (mu if centre == "previous" else elite.mean(axis=0))
            stat = dev.T @ dev / elites
            if covariance == "diag":
                stat = np.diag(np.diag(stat))
            cov = smoothing * cov + (1.0 - smoothing) * stat
            cov += np.diag(np.maximum(min_std**2 - np.diag(cov), 0.0))
            mu = smoothing * mu + (1.0 - smoothing) * elite.mean(axis=0)
            sigma = np.sqrt(np.diag(cov))
            mean_hist.append(np.exp(mu))
            std_hist.append(sigma.copy())
        final = float(losses(mu[None])[0])
        if final < best_loss:
            best_loss, best = final, mu.copy()
    finally:
        if pool is not None:
            pool.close()

    values = np.exp(best)
    return MujocoFitResult(
        spec=params,
        values=values,
        params={(p.field, p.name): float(v) for p, v in zip(params, values, strict=True)},
        loss=best_loss,
        mean=np.exp(mu),
        std=sigma,
        loss_history=np.asarray(loss_hist),
        elite_loss_history=np.asarray(elite_hist),
        mean_history=np.stack(mean_hist),
        std_history=np.stack(std_hist),
        state_scale=scale,
        evaluations=population * iterations + 1,
    )


# the model side, re-exported so that one import gives the whole fitting workflow
__all__ = [
    "CARTPOLE_XML",
    "MujocoFitResult",
    "Param",
    "Spec",
    "Trajectory",
    "cartpole_model",
    "fit_mujoco_params",
    "get_values",
    "record",
    "resolve_spec",
    "simulate",
    "with_values",
]
