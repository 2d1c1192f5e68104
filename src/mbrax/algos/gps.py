"""Guided policy search, mirror-descent form (Montgomery & Levine 2016, "Guided policy search via
approximate mirror descent"), with known dynamics: trajectory optimisation kept near the policy,
and the policy fitted to the optimised trajectories, in alternation until they agree.

The problem: ``M`` start states (conditions, drawn once from ``task.reset``), the task's
quadratic iLQR cost ``c(x, u)``, its angles modulo 2 pi (``tasks.base.ilqr_costs``), over ``H``
steps (the episode length) and ``dynamics(x, u)`` (the task's true dynamics by default; an
identified model or an ensemble's mean: any differentiable function in the task's state
layout). One iteration (:meth:`GPS.iterate`):

1. C-step: for every condition, iLQR (``ilqr_iterations``, warm-started by the condition's last
   trajectory) on ``c(x, u) + eta / 2 |(u - pi(observe(x))) / s|^2``, the quadratic penalty that
   the KL divergence between Gaussians of equal covariance reduces to: the trajectory improves
   on the cost while staying near what the current policy does there. The local controller is
   the trajectory with TVLQR feedback on the cost's Hessians (``planners.lqr.tvlqr``),
   ``u = u_t - K_t (x - x_t)``, clipped to the bounds.
2. Samples: ``samples`` rollouts of each local controller with Gaussian action noise (std
   ``noise`` in box units) through the dynamics; every state visited (and the trajectory's own)
   is labelled with the controller's mean action there.
3. S-step: the policy (:class:`mbrax.policies.imitation.Student`) fitted, warm-started, to this
   iteration's labelled states (``fit_steps`` Adam steps, its normaliser refitted first).
4. ``eta`` grows by ``eta_factor`` (to ``eta_max``): the trajectories are pulled onto the
   policy, and the two agree (``disagreement``: the mean squared gap, in box units, between the
   trajectory's actions and the policy's at its states).

The first trajectories come from iLQR-MPC through the same dynamics from each condition (a
full-horizon iLQR from zero controls stalls in a poor local optimum of the swing-up); their
``M x H`` receding-horizon solves count among the planner calls. Everything jitted is a
function of the policy, ``eta`` and the trajectories, so nothing recompiles. Not here yet: GPS
with unknown dynamics (Levine & Abbeel 2014: time-varying linear-Gaussian dynamics fitted to the
controller's rollouts, the trajectory step bounded by a KL constraint).
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mbrax.planners import ilqr_mpc
from mbrax.planners.ilqr import ilqr
from mbrax.planners.lqr import linearize, tvlqr
from mbrax.policies.imitation import (
    Student,
    evaluate_student,
    fit_student,
    imitation_loss,
    student_init,
    with_normalizer,
)
from mbrax.tasks.base import Task, ilqr_costs
from mbrax.types import Array, PRNGKey


@dataclass(frozen=True)
class GPSConfig:
    """Mirror-descent GPS's settings (see the module docstring)."""

    conditions: int = 4
    """start states, drawn once from the task's reset"""
    samples: int = 3
    """noisy rollouts per condition and iteration (of the policy, or of the local controller:
    ``sample_from``), every state labelled with the local controller's mean action"""
    sample_from: Literal["policy", "controller", "both"] = "policy"
    """the S-step's samples: rollouts of the current policy (MDGPS with on-policy samples: the
    policy learns where it goes itself), of the local controller, or the first half of them the
    controller's and the rest the policy's"""
    noise: float = 0.2
    """std of the local controller's action noise in the samples, in box units"""
    ilqr_iterations: int = 20
    """iLQR iterations of each C-step (warm-started)"""
    init_horizon: int = 40
    """iLQR-MPC of the first trajectories: its horizon"""
    init_iterations: int = 5
    """iLQR-MPC of the first trajectories: iLQR iterations per step"""
    eta: float = 1.0
    """weight of the penalty to the policy's action in the first C-step"""
    eta_factor: float = 2.0
    """eta is multiplied by this after every iteration"""
    eta_max: float = 1000.0
    """the largest eta"""
    hidden: tuple[int, ...] = (64, 64)
    """the policy MLP's hidden layer sizes"""
    activation: Literal["tanh", "relu", "silu", "elu"] = "tanh"
    """the policy's activation between hidden layers"""
    learning_rate: float = 1e-3
    """Adam learning rate of the policy"""
    batch_size: int = 256
    """examples per minibatch of the policy's fit"""
    fit_steps: int = 1000
    """Adam steps per S-step (warm-started)"""

    def __post_init__(self):
        for name in ("conditions", "ilqr_iterations", "init_horizon", "init_iterations",
                     "batch_size", "fit_steps"):  # fmt: skip
            if getattr(self, name) <= 0:
                raise ValueError(f"{name.replace('_', ' ')} must be positive, got "
                                 f"{getattr(self, name)}")  # fmt: skip
        if self.sample_from not in ("policy", "controller", "both"):
            raise ValueError(f"unknown sample_from '{self.sample_from}'; choose policy, "
                             "controller or both")  # fmt: skip
        if self.samples < 0 or not self.noise >= 0:
            raise ValueError(f"samples and noise must be >= 0, got {self.samples}, {self.noise}")
        if not 0 < self.eta <= self.eta_max or not self.eta_factor >= 1:
            raise ValueError("need 0 < eta <= eta max and eta factor >= 1, got "
                             f"{self.eta}, {self.eta_max}, {self.eta_factor}")  # fmt: skip
        if not self.hidden or any(h <= 0 for h in self.hidden):
            raise ValueError(f"hidden sizes must be positive and non-empty, got {self.hidden}")


class GPSState(NamedTuple):
    """Everything a GPS run changes, as one pytree."""

    student: Student
    opt: optax.OptState
    x0: Array  # [M, S] the conditions
    us: Array  # [M, H, A] each condition's current trajectory (its controls)
    eta: Array  # float32 []: the penalty's weight in the next C-step
    key: PRNGKey
    iteration: Array  # int32 []
    solves: Array  # int32 []: iLQR solves so far (MPC steps and C-step trajectories)
    labels: Array  # int32 []: labelled states the policy was fitted on, all iterations


class GPS:
    """Mirror-descent GPS on one pure-JAX task with an iLQR cost: functions of
    :class:`GPSState`."""

    def __init__(self, task: Task, cfg: GPSConfig | None = None, dynamics=None):
        if not isinstance(task, Task) or getattr(task, "ilqr_cost", None) is None:
            raise ValueError("GPS needs a pure-JAX task with an iLQR cost (cartpole-swingup, "
                             "pendulum-swingup)")  # fmt: skip
        self.task, self.cfg = task, GPSConfig() if cfg is None else cfg
        self.dynamics = task.dynamics if dynamics is None else dynamics
        spec = task.spec
        self.horizon, self.act_dim = spec.episode_len, spec.act_dim
        self.low = jnp.asarray(spec.act_low, jnp.float32)
        self.high = jnp.asarray(spec.act_high, jnp.float32)
        self.cost, self.final = ilqr_costs(task, periodic=True)
        self.tx = optax.adam(self.cfg.learning_rate)
        self.c_step = jax.jit(self._c_step)
        self.s_step = jax.jit(self._s_step)

    # -- state --------------------------------------------------------------------------------

    def init(self, key: PRNGKey) -> GPSState:
        """The conditions, their first trajectories (iLQR-MPC from each) and a fresh policy."""
        cfg, spec = self.cfg, self.task.spec
        k_pol, k_x0, k_mpc, key = jax.random.split(key, 4)
        x0 = jax.vmap(lambda k: self.task.reset(k)[0].x)(jax.random.split(k_x0, cfg.conditions))
        us = self._mpc_init(x0, k_mpc)
        student = student_init(k_pol, spec, cfg.hidden, cfg.activation)
        zero = jnp.zeros((), jnp.int32)
        return GPSState(student, self.tx.init(student), x0, us, jnp.float32(cfg.eta), key, zero,
                        jnp.asarray(cfg.conditions * self.horizon, jnp.int32), zero)  # fmt: skip

    @functools.partial(jax.jit, static_argnums=0)
    def _mpc_init(self, x0, key):
        mpc = ilqr_mpc(dynamics=self.dynamics, cost=self.cost, final_cost=self.final,
                       horizon=self.cfg.init_horizon, act_dim=self.act_dim,
                       state_dim=x0.shape[-1], low=self.low,
                       high=self.high, iterations=self.cfg.init_iterations)  # fmt: skip

        def one(x, k):
            def step(carry, _):
                x, ms = carry
                u, ms, _ = mpc.step(ms, x)
                return (self.dynamics(x, u), ms), u

            _, us = jax.lax.scan(step, (x, mpc.init()), None, length=self.horizon)
            return us

        return jax.vmap(one)(x0, jax.random.split(key, x0.shape[0]))

    # -- the steps ----------------------------------------------------------------------------

    def _c_step(self, student, x0, us, eta):
        """Every condition's trajectory re-optimised near the policy: ``(xs[M, H+1, S],
        us[M, H, A], cost[M])``, the cost without the penalty."""
        scale = student.scale
        observe = self.task.observe

        def penalised(x, u):
            gap = (u - student(observe(x))) / scale
            return self.cost(x, u) + 0.5 * eta * jnp.sum(gap**2)

        solve = ilqr(dynamics=self.dynamics, cost=penalised, final_cost=self.final,
                     horizon=self.horizon, act_dim=self.act_dim, low=self.low, high=self.high,
                     iterations=self.cfg.ilqr_iterations)  # fmt: skip
        xs, us, _ = jax.vmap(solve)(x0, us)
        plain = jax.vmap(self._trajectory_cost)(xs, us)
        return xs, us, plain

    def _trajectory_cost(self, xs, us):
        return jnp.sum(jax.vmap(self.cost)(xs[:-1], us)) + self.final(xs[-1])

    def _gains(self, xs, us, eta, scale):
        """TVLQR feedback ``K[H, A, S]`` of the local controller around ``(xs, us)`` on the cost's
        Hessians (halved: tvlqr's costs carry no 1/2), the penalty's in u included."""
        fx, fu, _ = linearize(self.dynamics, xs[:-1], us)
        hxx = jax.vmap(jax.hessian(self.cost, argnums=0))(xs[:-1], us)
        huu = jax.vmap(jax.hessian(self.cost, argnums=1))(xs[:-1], us)
        huu = huu + eta * jnp.diag(1.0 / scale**2)
        ks, _ = tvlqr(fx, fu, 0.5 * hxx, 0.5 * huu, 0.5 * jax.hessian(self.final)(xs[-1]))
        return ks

    def _samples(self, student, xs, us, gains, key):
        """``samples`` noisy rollouts from ``xs[0]`` (of the policy or of the local controller)
        and the trajectory itself: states ``[samples + 1, H, S]`` and the local controller's
        mean action at each (the trajectory's own actions at its states)."""
        std = self.cfg.noise * 0.5 * (self.high - self.low)
        n = self.cfg.samples
        frm = self.cfg.sample_from
        n_ctrl = n if frm == "controller" else (n // 2 if frm == "both" else 0)
        on_policy = jnp.arange(n) >= n_ctrl

        def rollout(k, policy):
            def step(x, inp):
                xt, ut, kt, eps = inp
                mean = jnp.clip(ut - kt @ (x - xt), self.low, self.high)
                act = jnp.where(policy, student(self.task.observe(x)), mean)
                u = jnp.clip(act + std * eps, self.low, self.high)
                return self.dynamics(x, u), (x, mean)

            eps = jax.random.normal(k, us.shape)
            _, out = jax.lax.scan(step, xs[0], (xs[:-1], us, gains, eps))
            return out

        states, labels = jax.vmap(rollout)(jax.random.split(key, n), on_policy)
        return (jnp.concatenate([xs[None, :-1], states], axis=0),
                jnp.concatenate([us[None], labels], axis=0))  # fmt: skip

    def _s_step(self, student, opt, xs, us, eta, key):
        k_samples, k_fit = jax.random.split(key)
        gains = jax.vmap(lambda x, u: self._gains(x, u, eta, student.scale))(xs, us)
        keys = jax.random.split(k_samples, xs.shape[0])
        sample = lambda *a: self._samples(student, *a)  # noqa: E731
        states, labels = jax.vmap(sample)(xs, us, gains, keys)  # [M, n + 1, H, ...]
        obs = jax.vmap(self.task.observe)(states.reshape(-1, states.shape[-1]))
        labels = labels.reshape(-1, labels.shape[-1])
        w = jnp.ones(obs.shape[0])
        before = imitation_loss(student, obs, labels, w)
        student = with_normalizer(student, obs, w)
        student, opt, _ = fit_student(student, opt, self.tx, obs, labels, obs.shape[0], k_fit,
                                      steps=self.cfg.fit_steps,
                                      batch_size=self.cfg.batch_size)  # fmt: skip
        after = imitation_loss(student, obs, labels, w)
        return student, opt, before, after

    def disagreement(self, student: Student, xs, us) -> float:
        """The mean squared gap, in box units, between the trajectories' actions and the
        policy's at their states."""
        obs = jax.vmap(self.task.observe)(xs[:, :-1].reshape(-1, xs.shape[-1]))
        return float(imitation_loss(student, obs, us.reshape(-1, us.shape[-1]),
                                    jnp.ones(obs.shape[0])))  # fmt: skip

    def iterate(self, state: GPSState) -> tuple[GPSState, dict]:
        """One C-step, the samples and one S-step; returns the new state and the metrics row."""
        key, k_s = jax.random.split(state.key)
        t0 = time.perf_counter()
        xs, us, plain = jax.block_until_ready(
            self.c_step(state.student, state.x0, state.us, state.eta)
        )
        c_s = time.perf_counter() - t0
        gap_before = self.disagreement(state.student, xs, us)
        t1 = time.perf_counter()
        student, opt, before, after = jax.block_until_ready(
            self.s_step(state.student, state.opt, xs, us, state.eta, k_s)
        )
        fit_s = time.perf_counter() - t1
        m, n = self.cfg.conditions, self.cfg.samples + 1
        eta = jnp.minimum(state.eta * self.cfg.eta_factor, self.cfg.eta_max)
        new = GPSState(student, opt, state.x0, us, eta.astype(jnp.float32), key,
                       state.iteration + 1, state.solves + m,
                       state.labels + m * n * self.horizon)  # fmt: skip
        obs = jax.vmap(jax.vmap(self.task.observe))(xs)
        rew = jax.vmap(jax.vmap(self.task.reward))(obs[:, :-1], us, obs[:, 1:])
        row = {"episode": int(new.iteration), "eta": float(state.eta),
               "solves": int(new.solves), "labels": int(new.labels),
               "trajectory_cost": float(jnp.mean(plain)),
               "trajectory_return": float(jnp.mean(jnp.sum(rew, axis=1))),
               "disagreement_before": gap_before,
               "disagreement_after": self.disagreement(student, xs, us),
               "loss_before": float(before), "loss_after": float(after), "c_step_s": c_s,
               "fit_s": fit_s}  # fmt: skip
        return new, row

    def evaluate(self, student: Student, key: PRNGKey, episodes: int) -> np.ndarray:
        """Returns ``[episodes]`` of the policy on the task (the same start states as
        ``Distill.evaluate`` with the same key)."""
        return evaluate_student(self.task, student, key, episodes)


__all__ = ["GPS", "GPSConfig", "GPSState"]
