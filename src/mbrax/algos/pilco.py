"""PILCO: GP dynamics, moment-matching rollouts and analytic policy search
(Deisenroth & Rasmussen 2011; Deisenroth, Fox & Rasmussen 2015).

The loop: one (or more) trials of random actions; then repeat: fit one GP per state dimension
on ``(x, u) -> x' - x``, optimise the controller on the expected saturating cost over the
horizon, predicted by propagating the state distribution as a Gaussian through the controller
and the GP (moment matching, gradients by autodiff through the whole rollout), apply the
controller for one trial on the real task, add the data.

The model works on the physical state of a pure-JAX task (``TaskState.x``, for the cart-pole
``[p, v, theta, omega]`` with the angle unwrapped), not on its observation; the task's
``pilco_problem`` lays it out (:func:`mbrax.moment_rollout.task_problem`). Angles enter the
controller, the GP inputs and the cost through ``[sin, cos]`` augmentation: one step of the
rollout builds the joint Gaussian of ``j = [x, sin x_ang, cos x_ang, u]``:

    z = [x, sin, cos]           exact moments (controllers.trig_moments)
    u~ = pi(z[policy_idx])      exact moments of the linear / RBF controller at a Gaussian input
    u = u_max sin(u~)           exact moments of the squashing
    delta = f(j[gp_idx])        exact moments of the GP at a Gaussian input (moment_match)
    x' = x + delta              mean m + M, covariance S + Sigma + cov(x, delta) + cov(x, delta)^T

where the cross-covariances are chained through PILCO's ``C = S^-1 cov`` matrices (exact for the
linear parts, PILCO's approximation for the rest). The cost of a state is
``1 - exp(-|A (z_c - t)|^2 / (2 width^2))`` (for the cart-pole: the pole tip's distance to the
upright tip), whose expectation under a Gaussian is closed form; the rollout and the cost are
in :mod:`mbrax.moment_rollout`.

Speed: the whole optimisation (``iterations`` L-BFGS or Adam steps, each a rollout and its
gradient) is one compiled function; the GP training set is padded to a power-of-two bucket
(with a mask, :func:`mbrax.models.gp.make_gp`) so it compiles once per bucket, and above
``max_exact`` points it is replaced by a greedily chosen subset of that size
(:mod:`mbrax.models.sparse_gp`). All of it runs in float64 (``jax.enable_x64(True)``).

:func:`mbrax.moment_rollout.propagate_particles` is the sampling alternative: particles
through the same GP and controller, each step drawing the next state from the GP's predictive
Gaussian.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import partial
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mbrax import acting
from mbrax.acting import actor
from mbrax.models.gp import GPParams, fit_gp
from mbrax.models.moment_matching import pair_weights
from mbrax.models.sparse_gp import fit_sparse_gp, greedy_subset
from mbrax.moment_rollout import (
    PILCOProblem,
    augment_moments,
    gp_inputs,
    policy_action,
    propagate_mm,
    propagate_particles,
    saturating_cost,
    task_problem,
)
from mbrax.optim import minimise
from mbrax.policies.controllers import linear_init, rbf_init
from mbrax.tasks.base import Task
from mbrax.types import Array

# --------------------------------------------------------------------------------------------
# Policy search


def optimise_policy(prob: PILCOProblem, gp: GPParams, ctrl, m0, S0, *, horizon: int,
                    iterations: int, method: str = "lbfgs", lr: float = 0.01,
                    patience: int = 10, tol: float = 1e-6):  # fmt: skip
    """Minimise the mean expected cost J over the horizon; one compiled function for the whole
    optimisation. Returns ``(ctrl, losses [iterations])``; the best iterate is kept. It stops
    early once ``patience`` steps in a row gained less than ``tol`` (the losses of the steps
    not taken are NaN).

    The objective handed to the optimiser is ``-log(1 - J)``, a monotone transform with the
    same minimisers: far from the goal the saturating cost is flat (``1 - J`` ~ 1e-5 with a
    gradient as small), where L-BFGS's unit first step and Armijo tests make no progress; the
    transform rescales the gradient by ``1 / (1 - J)``.
    """
    return _optimise_policy(prob, gp, ctrl, m0, S0, patience, tol, horizon=horizon,
                            iterations=iterations, method=method, lr=lr)  # fmt: skip


# patience and tol are traced: a search that stops at another point reuses the compiled one
@partial(jax.jit, static_argnames=("prob", "horizon", "iterations", "method", "lr"))
def _optimise_policy(prob, gp, ctrl, m0, S0, patience, tol, *, horizon, iterations, method, lr):
    W = pair_weights(gp)

    def loss(c):
        return -jnp.log1p(-jnp.mean(propagate_mm(prob, gp, c, m0, S0, horizon, W)[2]))

    # The zoom (strong Wolfe) line search: with Armijo backtracking the curvature pairs went bad
    # on this objective and line searches failed for whole runs (each failure costing 15
    # evaluations), far from the optimum. A non-finite step restarts from the best iterate.
    ls = optax.scale_by_zoom_linesearch(max_linesearch_steps=15)
    return minimise(loss, ctrl, iterations=iterations, method=method, lr=lr, linesearch=ls,
                    patience=patience, tol=tol, on_nonfinite="restart")  # fmt: skip


# --------------------------------------------------------------------------------------------
# The loop


@dataclass(frozen=True)
class PILCOConfig:
    """Everything a PILCO run needs besides the task."""

    trials: int = 10  # real trials, the random ones included
    random_trials: int = 1
    controller: Literal["rbf", "linear"] = "rbf"
    basis: int = 50  # RBF centres
    optimizer: Literal["lbfgs", "adam"] = "lbfgs"
    policy_iterations: int = 150
    restarts: int = 2  # policy optimisations per trial (the first from the current policy)
    lr: float = 0.01  # Adam only
    gp_iterations: int = 100
    width: float = 0.25  # cost width (m)
    init_std: float = 0.1  # std of the start-state distribution the rollout assumes
    max_exact: int = 256  # above this many points: a greedily chosen subset of this size
    min_bucket: int = 64  # the GP training set is padded to a power of two at least this

    def __post_init__(self):
        for name in ("trials", "basis", "policy_iterations", "gp_iterations", "max_exact",
                     "restarts", "min_bucket"):  # fmt: skip
            if getattr(self, name) <= 0:
                raise ValueError(f"{name.replace('_', ' ')} must be positive, got "
                                 f"{getattr(self, name)}")  # fmt: skip
        if not 0 <= self.random_trials < self.trials:
            raise ValueError(f"random trials must be in [0, trials), got {self.random_trials}")
        if self.controller not in ("rbf", "linear"):
            raise ValueError(f"unknown controller '{self.controller}'; choose rbf or linear")
        if self.optimizer not in ("lbfgs", "adam"):
            raise ValueError(f"unknown optimizer '{self.optimizer}'; choose lbfgs or adam")
        if self.width <= 0 or self.init_std <= 0:
            raise ValueError("width and init std must be positive")


def bucket(n: int, min_bucket: int) -> int:
    """The padded size of a training set of n points: a power of two, at least min_bucket."""
    return max(min_bucket, 1 << max(n - 1, 0).bit_length())


class TrialResult(NamedTuple):
    x: np.ndarray  # [H + 1, D] states
    u: np.ndarray  # [H, A]
    reward: np.ndarray  # [H] the task's rewards
    cost: np.ndarray  # [H] PILCO's cost of x_1..x_H


class PILCOState(NamedTuple):
    """Everything a PILCO run carries from one trial to the next (float64 arrays)."""

    key: Array  # the run's PRNG key
    ctrl: Any  # the controller's params (LinearController or RBFController)
    gp: GPParams | None  # the last fit (None before the first)
    X: Array  # [capacity, len(gp_idx)] GP inputs; the first ``n`` rows are the data
    Y: Array  # [capacity, state_dim] GP targets x' - x
    n: Array  # int32: data points
    trial: Array  # int32: trials done


def _trial_fn(task: Task, prob: PILCOProblem, horizon: int):
    """One trial on the real task as a function of (ctrl, key): no state but its arguments."""

    def rollout(ctrl, key, *, random: bool):
        u_max = jnp.asarray(prob.u_max)

        def act(state, k, obs, task_state):  # state feedback on the true (float64) state
            if random:
                u = jax.random.uniform(k, u_max.shape, jnp.float64, -u_max, u_max)
            else:
                u = policy_action(prob, ctrl, task_state.x.astype(jnp.float64))
            return u.astype(jnp.float32), state, u

        ep = acting.episode(task, actor(act), key, length=horizon)
        xs = ep.x.astype(jnp.float64)
        costs = jax.vmap(partial(saturating_cost, prob))(xs[1:])
        return xs, ep.extras, ep.transitions.reward, costs

    return rollout


class PILCO:
    """A PILCO run on a pure-JAX task whose ``pilco_problem`` says what PILCO models.

    The run's state is one value, ``self.state`` (a :class:`PILCOState`);
    :meth:`iterate` is one trial as a function of it, and ``ctrl``, ``gp``, ``X``, ``Y``,
    ``key`` and ``trial`` are views of it. ``prob`` overrides the task's problem."""

    def __init__(self, task: Task, cfg: PILCOConfig, prob: PILCOProblem | None = None, *,
                 seed: int = 0):  # fmt: skip
        if not isinstance(task, Task):
            raise TypeError("PILCO needs a pure-JAX task (it models the physical state)")
        self.task, self.cfg = task, cfg
        self.prob = prob or task_problem(task, cfg.width)
        self.horizon = task.spec.episode_len
        key = jax.random.PRNGKey(seed)
        with jax.enable_x64(True):
            D = self.prob.state_dim
            self.m0 = jnp.zeros(D)
            self.S0 = cfg.init_std**2 * jnp.eye(D)
            key, k = jax.random.split(key)
            cap = cfg.trials * self.horizon
            self.state = PILCOState(key, self._init_ctrl(k), None,
                                    jnp.zeros((cap, len(self.prob.gp_idx))), jnp.zeros((cap, D)),
                                    _int(0), _int(0))  # fmt: skip
        self.compiles: set = set()  # (what, bucket) pairs compiled so far
        rollout = _trial_fn(task, self.prob, self.horizon)
        self._rollout = jax.jit(rollout, static_argnames="random")
        self._eval = jax.jit(jax.vmap(lambda c, k: rollout(c, k, random=False)[2],
                                      in_axes=(None, 0)))  # fmt: skip

    def _init_ctrl(self, key):
        prob, cfg = self.prob, self.cfg
        mz, Sz = augment_moments(prob, self.m0, self.S0)
        ip = np.asarray(prob.policy_idx)
        if cfg.controller == "linear":
            return linear_init(key, len(ip), prob.act_dim)
        return rbf_init(key, mz[ip], Sz[np.ix_(ip, ip)], prob.act_dim, n=cfg.basis)

    # -- views of the state ------------------------------------------------------------------

    key = property(lambda self: self.state.key, lambda self, v: self._set(key=v))
    ctrl = property(lambda self: self.state.ctrl, lambda self, v: self._set(ctrl=v))
    gp = property(lambda self: self.state.gp, lambda self, v: self._set(gp=v))
    trial = property(lambda self: int(self.state.trial), lambda self, v: self._set(trial=_int(v)))
    X = property(lambda self: _data(self.state)[0],
                 lambda self, v: self._set(X=_put(self.state.X, v), n=_int(len(v))))  # fmt: skip
    Y = property(lambda self: _data(self.state)[1],
                 lambda self, v: self._set(Y=_put(self.state.Y, v), n=_int(len(v))))  # fmt: skip

    def _set(self, **fields) -> None:
        self.state = self.state._replace(**fields)

    # -- real trials -------------------------------------------------------------------------

    def _trial(self, ctrl, key, random: bool) -> TrialResult:
        with jax.enable_x64(True):
            out = self._rollout(ctrl, key, random=random)
        return TrialResult(*(np.asarray(a, np.float64) for a in out))

    def apply(self, *, random: bool = False, key=None) -> TrialResult:
        """One trial on the real task with the current controller (or random actions)."""
        if key is None:
            self.key, key = jax.random.split(self.key)
        return self._trial(self.ctrl, key, random)

    def evaluate(self, episodes: int, seed: int = 12345) -> np.ndarray:
        """Returns [episodes] of the current controller from fresh start states (no learning)."""
        with jax.enable_x64(True):
            keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
            return np.asarray(self._eval(self.ctrl, keys), np.float64).sum(1)

    def added(self, state: PILCOState, tr: TrialResult) -> PILCOState:
        """``state`` with a trial's transitions appended to its data."""
        with jax.enable_x64(True):
            X = jax.vmap(partial(gp_inputs, self.prob))(jnp.asarray(tr.x[:-1]), jnp.asarray(tr.u))
        n = int(state.n)
        return state._replace(X=_put(state.X, np.asarray(X), n),
                              Y=_put(state.Y, tr.x[1:] - tr.x[:-1], n),
                              n=_int(n + len(tr.u)))  # fmt: skip

    def add(self, tr: TrialResult) -> None:
        self.state = self.added(self.state, tr)

    # -- model and policy --------------------------------------------------------------------

    def fitted(self, state: PILCOState) -> GPParams:
        """The GP fitted on all of ``state``'s data: exact (padded to a bucket) or on a greedy
        subset (chosen with the last fit's kernel)."""
        cfg = self.cfg
        X_all, Y_all = _data(state)
        n = X_all.shape[0]
        gp = state.gp
        init = None if gp is None else (gp.log_ell, gp.log_sf, gp.log_sn)
        if n > cfg.max_exact:
            # refit with the same compiled function as the padded exact sets (an all-true mask)
            if gp is None:
                gp, _ = fit_sparse_gp(X_all, Y_all, cfg.max_exact, iterations=cfg.gp_iterations,
                                      seed=int(state.trial))  # fmt: skip
            idx = greedy_subset(X_all, np.asarray(gp.log_ell), np.asarray(gp.log_sf),
                                cfg.max_exact)  # fmt: skip
            self.compiles.add(("fit", cfg.max_exact))
            return fit_gp(X_all[idx], Y_all[idx], iterations=cfg.gp_iterations, init=init,
                          mask=np.ones(len(idx), bool))  # fmt: skip
        size = min(bucket(n, cfg.min_bucket), max(cfg.max_exact, cfg.min_bucket))
        X, Y = (np.concatenate([a, np.zeros((size - n, a.shape[1]))]) for a in (X_all, Y_all))
        self.compiles.add(("fit", size))
        return fit_gp(X, Y, iterations=cfg.gp_iterations, mask=np.arange(size) < n, init=init)

    def fit_model(self) -> GPParams:  # fit on all data (:meth:`fitted`) and keep it
        self.gp = self.fitted(self.state)
        return self.gp

    def improved(self, gp: GPParams, ctrl, key) -> tuple[Any, Array, int, float]:
        """The controller optimised through ``gp``: ``restarts`` searches, from ``ctrl`` and from
        fresh ones drawn from ``key``. Returns the lowest predicted cost's controller, the key
        left, the optimiser steps taken in all and that controller's predicted cost."""
        cfg = self.cfg
        steps = 0
        with jax.enable_x64(True):
            best, best_loss = None, np.inf
            for r in range(cfg.restarts):
                if r == 0:
                    start = ctrl
                else:
                    key, k = jax.random.split(key)
                    start = self._init_ctrl(k)
                c, vals = optimise_policy(self.prob, gp, start, self.m0, self.S0,
                                          horizon=self.horizon, iterations=cfg.policy_iterations,
                                          method=cfg.optimizer, lr=cfg.lr)  # fmt: skip
                steps += int(np.sum(~np.isnan(np.asarray(vals))))
                loss = self._predicted(gp, c)
                if best is None or loss < best_loss:
                    best, best_loss = c, loss
        self.compiles.add(("policy", gp.X.shape[0]))
        return best, key, steps, best_loss

    def _predicted(self, gp, ctrl) -> float:
        with jax.enable_x64(True):
            return float(_mm_cost(self.prob, gp, ctrl, self.m0, self.S0, self.horizon))

    def predicted_cost(self, ctrl=None) -> float:
        """Mean expected cost over the horizon predicted by moment matching."""
        return self._predicted(self.gp, self.ctrl if ctrl is None else ctrl)

    def particle_cost(self, particles: int = 1000, seed: int = 0) -> float:
        """The same prediction by particle propagation through the GP."""
        with jax.enable_x64(True):
            return float(_particle_cost(self.prob, self.gp, self.ctrl, jax.random.PRNGKey(seed),
                                        self.m0, self.S0, self.horizon, particles))  # fmt: skip

    def iterate(self, state: PILCOState) -> tuple[PILCOState, dict]:
        """One trial as a function of the state: (after the random trials) fit, improve the
        policy; apply; add. ``state`` is left as it was; returns the new state and the
        metrics row."""
        t0 = time.perf_counter()
        random = int(state.trial) < self.cfg.random_trials
        fit_s = opt_s = 0.0
        pred, steps = float("nan"), 0
        gp, ctrl, key = state.gp, state.ctrl, state.key
        if not random:
            t = time.perf_counter()
            gp = self.fitted(state)
            fit_s = time.perf_counter() - t
            t = time.perf_counter()
            ctrl, key, steps, pred = self.improved(gp, ctrl, key)
            opt_s = time.perf_counter() - t
        key, k = jax.random.split(key)
        tr = self._trial(ctrl, k, random)
        new = self.added(state._replace(key=key, ctrl=ctrl, gp=gp), tr)
        new = new._replace(trial=_int(int(state.trial) + 1))
        return new, {"episode": int(new.trial), "env_steps": int(new.n),
                     "return": float(tr.reward.sum()), "cost": float(tr.cost.mean()),
                     "predicted_cost": pred, "gp_points": 0 if gp is None else int(gp.X.shape[0]),
                     "fit_s": fit_s, "policy_s": opt_s, "policy_steps": steps,
                     "episode_s": time.perf_counter() - t0}  # fmt: skip

    def run_trial(self) -> dict:
        """One iteration (:meth:`iterate`) on ``self.state``."""
        self.state, row = self.iterate(self.state)
        return row


def _data(state: PILCOState) -> tuple[np.ndarray, np.ndarray]:
    """The data of a state: X [n, ...], Y [n, D] (float64 numpy)."""
    n = int(state.n)
    return np.asarray(state.X)[:n], np.asarray(state.Y)[:n]


def _put(buf: Array, rows: np.ndarray, at: int = 0) -> Array:
    """A new buffer: ``buf`` with ``rows`` written from row ``at`` on (grown to fit)."""
    a = np.asarray(buf)
    end = at + len(rows)
    a = np.concatenate([a, np.zeros((max(end - a.shape[0], 0), a.shape[1]), a.dtype)])
    a[at:end] = rows
    with jax.enable_x64(True):
        return jnp.asarray(a)


def _int(v: int) -> Array:
    return jnp.asarray(v, jnp.int32)


@partial(jax.jit, static_argnames=("prob", "horizon"))
def _mm_cost(prob, gp, ctrl, m0, S0, horizon):
    return jnp.mean(propagate_mm(prob, gp, ctrl, m0, S0, horizon)[2])


@partial(jax.jit, static_argnames=("prob", "horizon", "particles"))
def _particle_cost(prob, gp, ctrl, key, m0, S0, horizon, particles):
    return jnp.mean(propagate_particles(prob, gp, ctrl, key, m0, S0, horizon, particles)[1])


__all__ = ["PILCO", "PILCOConfig", "PILCOState", "TrialResult", "bucket", "optimise_policy"]
