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
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from mbrax import acting, sysid
from mbrax.acting import actor
from mbrax.data import excitation
from mbrax.models import physics
from mbrax.models.physics_model import SYSTEM_PARAMS, task_params
from mbrax.planners import ilqr_mpc
from mbrax.tasks.base import Task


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
    position_weight: float = 0.5
    angle_weight: float = 1.0
    velocity_weight: float = 0.05
    action_weight: float = 0.01
    final_weight: float = 10.0

    def __post_init__(self):
        for name in ("episodes", "horizon", "iterations", "excitation_steps", "substeps"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.model not in ("true", "identified"):
            raise ValueError(f"unknown model '{self.model}'; choose true or identified")


def _cost(system: str, cfg: ILQRConfig) -> Callable:
    """Quadratic cost on the task's state, with the angle measured from upright (theta = pi)."""
    if system == "cartpole":

        def cost(x, u):
            p, v, th, w = x[0], x[1], x[2], x[3]
            upright = cfg.angle_weight * (th - jnp.pi) ** 2
            speed = cfg.velocity_weight * (v**2 + w**2)
            return cfg.position_weight * p**2 + upright + speed + cfg.action_weight * u[0] ** 2

    else:

        def cost(x, u):
            th, w = x[0], x[1]
            return (cfg.angle_weight * (th - jnp.pi) ** 2 + cfg.velocity_weight * w**2
                    + cfg.action_weight * u[0] ** 2)  # fmt: skip

    return cost


class ILQRMPC:
    """iLQR-MPC on a built-in task; :meth:`run_episode` is one step of the loop."""

    def __init__(self, task: Task, cfg: ILQRConfig, *, seed: int = 0):
        name = task.spec.name
        if getattr(task, "system", None) not in SYSTEM_PARAMS or not task.free_params:
            raise ValueError(f"ilqr supports the pure-JAX tasks with a physical model "
                             f"(cartpole-swingup, pendulum-swingup); got '{name}'")  # fmt: skip
        self.task, self.cfg = task, cfg
        self.true = task_params(task)
        self.free = task.free_params
        self.params = self.true._replace(
            **{f: getattr(self.true, f) * cfg.guess_scale for f in self.free}
        )
        self.step_fn = physics.make_step(task.spec.dt, "rk4", cfg.substeps)
        self.key = jax.random.PRNGKey(seed)
        self.data: list[tuple[np.ndarray, np.ndarray]] = []  # (xs[T+1, S], us[T, A]) per run
        self.episode = 0
        self.env_steps = 0
        self.last_fit: sysid.SysIdResult | None = None
        self._episode_fn = self._build_episode()

    def _model_dynamics(self, params):
        true, step = self.true, self.step_fn

        def f(x, u):  # the task's state layout in and out
            return physics.to_task_state(true, step(params, physics.from_task_state(true, x), u))

        return f

    def _build_episode(self):
        task, cfg = self.task, self.cfg
        cost = _cost(task.system, cfg)
        final = lambda x: cfg.final_weight * cost(x, jnp.zeros(task.spec.act_dim))
        use_true = cfg.model == "true"

        @jax.jit
        def episode(params, key):
            dynamics = task.dynamics if use_true else self._model_dynamics(params)
            mpc = ilqr_mpc(dynamics=dynamics, cost=cost, final_cost=final, horizon=cfg.horizon,
                           act_dim=task.spec.act_dim, low=task.spec.act_low,
                           high=task.spec.act_high, iterations=cfg.iterations)  # fmt: skip

            def act(ms, k, obs, ts):  # iLQR plans from the true state
                u, ms, _ = mpc.step(ms, ts.x)
                return u, ms, ()

            act = actor(act, lambda k, obs: mpc.init())
            ep = acting.episode(task, act, key)
            return ep.ret, ep.x, ep.transitions.action

        return episode

    def identify(self) -> sysid.SysIdResult:
        x = np.concatenate([xs[:-1] for xs, _ in self.data])
        x_next = np.concatenate([xs[1:] for xs, _ in self.data])
        u = np.concatenate([us for _, us in self.data])
        to_model = lambda a: physics.from_task_state(self.true, jnp.asarray(a))
        data = sysid.transitions_dataset(to_model(x), jnp.asarray(u), to_model(x_next))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", sysid.SysIdWarning)  # kept in the result
            res = sysid.identify(self.step_fn, data, self.params, self.free)
        self.params = res.params
        self.last_fit = res
        return res

    def param_errors(self) -> dict[str, float]:
        return {f: float(getattr(self.params, f) / getattr(self.true, f) - 1) for f in self.free}

    def run_episode(self) -> dict:
        """The excitation run first (identified model), then one MPC episode per call."""
        t0 = time.perf_counter()
        fit_s, residual = 0.0, float("nan")
        if self.cfg.model == "identified" and (not self.data or self.cfg.refit):
            if not self.data:
                self.key, k_sig, k_run = jax.random.split(self.key, 3)
                acts = excitation.random_steps(k_sig, self.cfg.excitation_steps, 1)
                xs, us = sysid.collect(self.task, k_run, acts)
                self.data.append((np.asarray(xs), np.asarray(us)))
                self.env_steps += self.cfg.excitation_steps
            t_fit = time.perf_counter()
            residual = float(self.identify().residual_rms)
            fit_s = time.perf_counter() - t_fit
        self.key, k_ep = jax.random.split(self.key)
        t_ep = time.perf_counter()
        ret, xs, us = self._episode_fn(self.params, k_ep)
        ret = float(ret)
        ep_s = time.perf_counter() - t_ep
        self.data.append((np.asarray(xs), np.asarray(us)))
        self.episode += 1
        self.env_steps += self.task.spec.episode_len
        row = {"episode": self.episode, "env_steps": self.env_steps, "return": ret,
               "model_holdout_loss": residual,
               "plan_ms": 1e3 * ep_s / self.task.spec.episode_len, "fit_s": fit_s,
               "fit_epochs": 0, "episode_s": time.perf_counter() - t0}  # fmt: skip
        if self.cfg.model == "identified":
            row.update({f"error_{k}": v for k, v in self.param_errors().items()})
        return row
