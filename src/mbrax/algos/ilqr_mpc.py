"""iLQR-MPC on the true or an identified physical model, with data aggregation.

The lectures' practitioner path: excite the real system (random steps), identify the physical
parameters by Levenberg-Marquardt (``sysid`` over ``models/physics``), then control with
receding-horizon iLQR through the identified model. With ``refit`` on, every episode's
transitions join the data and the parameters are identified again before the next episode
(DAgger for system identification: Ross & Bagnell 2012, the model improves where the
controller goes). With ``model="true"`` the controller plans through the task's own simulator:
the reference.

One MPC episode is one compiled ``lax.scan``; the identified parameters are an argument of it,
so re-identification does not recompile.

On a partially observed task (``tasks.make(..., obs="positions")``) with ``estimator`` ekf, ukf
or pf, iLQR plans from the estimate's mean (``estimation.acting.estimating_actor``), the filter
running through the model iLQR plans with (the task's physics, or the identified parameters, an
argument like them). The episodes then join the identification data as their estimated states
(the filtered means; the last one corrected by the final measurement), not the true ones; the
excitation run is logged with its states (a bench test before the measured runs).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mbrax import acting, estimation, sysid
from mbrax.acting import actor
from mbrax.data import excitation
from mbrax.estimation import make_estimator
from mbrax.estimation.acting import build_estimator, estimating_actor, task_system
from mbrax.models import physics
from mbrax.models.physics_model import SYSTEM_PARAMS, task_params
from mbrax.planners import ilqr_mpc
from mbrax.tasks.base import ILQR_FINAL_WEIGHT, ILQR_WEIGHTS, Task, ilqr_costs
from mbrax.types import Array


@dataclass(frozen=True)
class ILQRConfig:
    episodes: int = 3  # MPC episodes (the excitation run comes first, when identifying)
    model: Literal["true", "identified"] = "identified"
    horizon: int = 40
    iterations: int = 5
    excitation_steps: int = 300  # random-step transitions for the first identification
    refit: bool = True  # identify again on all data after every episode (data aggregation)
    guess_scale: float = 1.4  # initial guess of every free parameter: truth times this
    substeps: int = 2  # RK4 substeps of the identified model
    position_weight: float = ILQR_WEIGHTS["position"]
    angle_weight: float = ILQR_WEIGHTS["angle"]
    velocity_weight: float = ILQR_WEIGHTS["velocity"]
    action_weight: float = ILQR_WEIGHTS["action"]
    final_weight: float = ILQR_FINAL_WEIGHT
    estimator: Literal["none", "ekf", "ukf", "pf"] = "none"  # the filter on a measured task
    estimator_particles: int = 1000

    def __post_init__(self):
        for name in ("episodes", "horizon", "iterations", "excitation_steps", "substeps"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.model not in ("true", "identified"):
            raise ValueError(f"unknown model '{self.model}'; choose true or identified")
        if self.estimator_particles < 1:
            raise ValueError(f"estimator particles must be positive, got "
                             f"{self.estimator_particles}")  # fmt: skip


class IdentificationData(NamedTuple):
    """The transitions so far (the excitation run, then every episode), in a buffer."""

    x: Array  # [capacity, S]
    u: Array  # [capacity, A]
    x_next: Array  # [capacity, S]
    size: Array  # int32: transitions held


class ILQRMPCState(NamedTuple):
    """Everything an iLQR-MPC run carries from one episode to the next."""

    key: Array  # the run's PRNG key
    params: NamedTuple  # the model's physical parameters (the identified ones, or the guess)
    data: IdentificationData
    episode: Array  # int32: MPC episodes done
    env_steps: Array  # int32: real transitions, the excitation run included


def _weights(cfg: ILQRConfig) -> dict[str, float]:
    return {"position": cfg.position_weight, "angle": cfg.angle_weight,
            "velocity": cfg.velocity_weight, "action": cfg.action_weight}  # fmt: skip


def _estimator(task: Task, cfg: ILQRConfig, model: Callable):
    """The filter of a measured task through the planning model (None: the task's state)."""
    est = build_estimator(task, cfg.estimator, particles=cfg.estimator_particles)
    if est is None or cfg.model == "true":
        return est
    system = task_system(task)  # its measurement and noises, the identified model's step
    step = lambda p, x, u: (model(p)(x, u), system.step(None, x, u)[1])
    return make_estimator(cfg.estimator, system._replace(step=step), state_dim=len(task.prior[0]),
                          particles=cfg.estimator_particles)  # fmt: skip


def _episode_fn(task: Task, cfg: ILQRConfig, true: NamedTuple, step_fn: Callable) -> Callable:
    """One MPC episode as a compiled function of (params, key) -> (return, xs, us, true xs):
    xs the states, or with an estimator their estimates."""
    cost, final = ilqr_costs(task, _weights(cfg), cfg.final_weight)

    def model(params):
        def f(x, u):  # the task's state layout in and out
            return physics.to_task_state(true, step_fn(params, physics.from_task_state(true, x), u))

        return f

    est = _estimator(task, cfg, model)

    @jax.jit
    def episode(params, key):
        dynamics = task.dynamics if cfg.model == "true" else model(params)
        mpc = ilqr_mpc(dynamics=dynamics, cost=cost, final_cost=final, horizon=cfg.horizon,
                       act_dim=task.spec.act_dim, state_dim=len(task.prior[0]),
                       low=task.spec.act_low, high=task.spec.act_high,
                       iterations=cfg.iterations)  # fmt: skip

        def act(ms, k, obs, ts):  # iLQR plans from the true state
            u, ms, _ = mpc.step(ms, ts.x)
            return u, ms, ()

        act = actor(act, lambda k, obs: mpc.init())
        if est is None:
            ep = acting.episode(task, act, key)
            return ep.ret, ep.x, ep.transitions.action, ep.x
        p = None if cfg.model == "true" else params
        k_ep, k_last = jax.random.split(key)
        ep = acting.episode(task, estimating_actor(act, est, task, params=p), k_ep)
        e, us = ep.extras[1], ep.transitions.action
        # the last state's estimate: the last belief (its moments) corrected by y_T
        u_last = jnp.clip(us[-1], jnp.asarray(task.spec.act_low), jnp.asarray(task.spec.act_high))
        b = est.update(est.init(k_last, e.mean[-1], e.cov[-1]), ep.transitions.next_obs[-1],
                       u_last, p)  # fmt: skip
        return ep.ret, jnp.concatenate([e.mean, est.moments(b)[0][None]]), us, ep.x

    return episode


def _append(data: IdentificationData, xs, us) -> IdentificationData:
    """``data`` with one run's transitions (xs[T + 1, S], us[T, A]) appended (a new buffer,
    grown when full)."""
    n, k = int(data.size), len(us)
    parts = []
    for buf, rows in ((data.x, xs[:-1]), (data.u, us), (data.x_next, xs[1:])):
        a = np.asarray(buf)
        a = np.concatenate([a, np.zeros((max(n + k - len(a), 0), a.shape[1]), a.dtype)])
        a[n : n + k] = rows
        parts.append(jnp.asarray(a))
    return IdentificationData(*parts, jnp.asarray(n + k, jnp.int32))


class ILQRMPC:
    """iLQR-MPC on a built-in task with a physical model and an iLQR cost.

    The run's state is one value, ``self.state`` (an :class:`ILQRMPCState`); :meth:`iterate`
    is one episode as a function of it, and ``params``, ``key``, ``episode``, ``env_steps``
    and ``data`` (the runs so far as (xs, us) pairs) are views of it."""

    def __init__(self, task: Task, cfg: ILQRConfig, *, seed: int = 0):
        name = task.spec.name
        if (getattr(task, "system", None) not in SYSTEM_PARAMS or not task.free_params
                or getattr(task, "ilqr_cost", None) is None):  # fmt: skip
            raise ValueError(f"ilqr supports the pure-JAX tasks with a physical model and an "
                             f"iLQR cost (cartpole-swingup, pendulum-swingup, ...); got "
                             f"'{name}'")  # fmt: skip
        self.task, self.cfg = task, cfg
        self.true = task_params(task)
        self.free = task.free_params
        params = self.true._replace(
            **{f: getattr(self.true, f) * cfg.guess_scale for f in self.free}
        )
        self.step_fn = physics.make_step(task.spec.dt, "rk4", cfg.substeps)
        x = jax.eval_shape(lambda k: task.reset(k)[0].x, jax.random.PRNGKey(0))
        cap = cfg.excitation_steps + cfg.episodes * task.spec.episode_len
        xbuf, ubuf = (jnp.zeros((cap, d), x.dtype) for d in (x.shape[0], task.spec.act_dim))
        empty = IdentificationData(xbuf, ubuf, xbuf, jnp.zeros((), jnp.int32))
        zero = jnp.zeros((), jnp.int32)
        self.state = ILQRMPCState(jax.random.PRNGKey(seed), params, empty, zero, zero)
        self.last_fit: sysid.SysIdResult | None = None
        self._episode_fn = _episode_fn(task, cfg, self.true, self.step_fn)

    # -- views of the state ------------------------------------------------------------------

    key = property(lambda self: self.state.key, lambda self, v: self._set(key=v))
    params = property(lambda self: self.state.params, lambda self, v: self._set(params=v))
    episode = property(lambda self: int(self.state.episode))
    env_steps = property(lambda self: int(self.state.env_steps))

    def _set(self, **fields) -> None:
        self.state = self.state._replace(**fields)

    @property
    def data(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """The runs so far, (xs[T + 1, S], us[T, A]) each: the excitation run (identified
        model) and every episode."""
        d = self.state.data
        x, u, x_next = (np.asarray(a)[: int(d.size)] for a in (d.x, d.u, d.x_next))
        lengths = [self.task.spec.episode_len] * self.episode
        if self.cfg.model == "identified" and len(u) > sum(lengths):
            lengths.insert(0, self.cfg.excitation_steps)
        runs, at = [], 0
        for k in lengths:
            runs.append((np.concatenate([x[at : at + k], x_next[at + k - 1 : at + k]]),
                         u[at : at + k]))  # fmt: skip
            at += k
        return runs

    def identified(self, state: ILQRMPCState) -> sysid.SysIdResult:
        """The parameters identified on all of ``state``'s data, from ``state.params``."""
        d = state.data
        x, u, x_next = (jnp.asarray(np.asarray(a)[: int(d.size)]) for a in d[:3])
        to_model = lambda a: physics.from_task_state(self.true, a)
        data = sysid.transitions_dataset(to_model(x), u, to_model(x_next))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", sysid.SysIdWarning)  # kept in the result
            return sysid.identify(self.step_fn, data, state.params, self.free)

    def identify(self) -> sysid.SysIdResult:
        res = self.last_fit = self.identified(self.state)
        self.params = res.params
        return res

    def param_errors(self, params=None) -> dict[str, float]:
        params = self.params if params is None else params
        return {f: float(getattr(params, f) / getattr(self.true, f) - 1) for f in self.free}

    def iterate(self, state: ILQRMPCState) -> tuple[ILQRMPCState, dict]:
        """One episode as a function of the state: the excitation run first (identified
        model), identification, one MPC episode; its transitions join the data. ``state`` is
        left as it was; returns the new state and the metrics row."""
        t0 = time.perf_counter()
        cfg, spec = self.cfg, self.task.spec
        fit_s, residual = 0.0, float("nan")
        key, params, data, env_steps = state.key, state.params, state.data, int(state.env_steps)
        if cfg.model == "identified" and (int(data.size) == 0 or cfg.refit):
            if int(data.size) == 0:
                key, k_sig, k_run = jax.random.split(key, 3)
                acts = excitation.random_steps(k_sig, cfg.excitation_steps, 1)
                xs, us = sysid.collect(self.task, k_run, acts)
                data = _append(data, np.asarray(xs), np.asarray(us))
                env_steps += cfg.excitation_steps
            t_fit = time.perf_counter()
            res = self.last_fit = self.identified(state._replace(data=data))
            params, residual = res.params, float(res.residual_rms)
            fit_s = time.perf_counter() - t_fit
        key, k_ep = jax.random.split(key)
        t_ep = time.perf_counter()
        ret, xs, us, x_true = self._episode_fn(params, k_ep)
        ret = float(ret)
        ep_s = time.perf_counter() - t_ep
        env_steps += spec.episode_len
        new = ILQRMPCState(key, params, _append(data, np.asarray(xs), np.asarray(us)),
                           jnp.asarray(int(state.episode) + 1, jnp.int32),
                           jnp.asarray(env_steps, jnp.int32))  # fmt: skip
        row = {"episode": int(new.episode), "env_steps": env_steps, "return": ret,
               "model_holdout_loss": residual, "plan_ms": 1e3 * ep_s / spec.episode_len,
               "fit_s": fit_s, "fit_epochs": 0, "episode_s": time.perf_counter() - t0}  # fmt: skip
        if cfg.model == "identified":
            row.update({f"error_{k}": v for k, v in self.param_errors(params).items()})
        if cfg.estimator != "none":  # the estimates' RMSE per state component (angles wrapped)
            err = np.asarray(estimation.diff(xs, x_true, self.task.angles))
            row.update({f"estimate_rmse_{i}": float(v)
                        for i, v in enumerate(np.sqrt(np.mean(err**2, axis=0)))})  # fmt: skip
        return new, row

    def run_episode(self) -> dict:
        """One iteration (:meth:`iterate`) on ``self.state``."""
        self.state, row = self.iterate(self.state)
        return row
