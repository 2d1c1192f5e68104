"""Control on the estimate: an actor that carries a belief in the acting loop's actor state.

:func:`estimating_actor` wraps any :class:`mbrax.acting.Actor`: at every step it folds the
measurement ``y_t`` (and the action it took last) into the belief, then lets the inner actor act
on the belief's mean, given to it as the observation ``observe(mean)`` and, for the actors that
read the true state (the oracle planner, iLQR), as the task state's ``x``. The belief's mean,
covariance and finite flag are recorded per step (:class:`Estimate`). An inner actor that needs
the whole belief (a safety filter that tightens by its covariance) is a :class:`BeliefActor`:
its ``act`` takes the :class:`Estimate` as a fifth argument; every plain
:class:`mbrax.acting.Actor` works as it is. :func:`task_system` is the
system of a partially observed task: its measurement, noises and angles, with the task's own
physics or any model of the contract.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from mbrax.acting import Actor
from mbrax.estimation.estimator import Estimator
from mbrax.estimation.gaussian import gaussian, rts_smooth
from mbrax.estimation.system import System, from_function, from_model
from mbrax.models.base import Model
from mbrax.tasks.base import Task
from mbrax.types import Array, PyTree

# added to the process noise variance per step when a task has none: float32 integration
# error and a particle filter's diversity both want a floor
Q_FLOOR = 1e-8
# the particle filter's roughening of resampled copies on a task (estimation.particle.roughen):
# over the floor alone the cart-pole's cloud collapsed onto wrong velocities (angle RMSE 1.3 rad
# under iLQR-MPC, benchmarks/estimation_control.py); 0.1 gives the EKF's RMSE
PF_ROUGHENING = 0.1


class BeliefState(NamedTuple):
    belief: PyTree
    inner: PyTree  # the inner actor's state
    u_prev: Array  # [A] the last action taken (clipped to the bounds)
    started: Array  # bool []: a step was taken (the belief is then predicted first)


class Estimate(NamedTuple):
    mean: Array  # [S]
    cov: Array  # [S, S]
    ok: Array  # bool []


class BeliefActor(NamedTuple):
    """An actor inside :func:`estimating_actor` that reads the belief: ``init(key, obs)`` as an
    :class:`mbrax.acting.Actor`'s, ``act(actor_state, key, obs, task_state, estimate)`` with the
    step's :class:`Estimate` (``obs`` and ``task_state.x`` from its mean, as for any actor)."""

    init: Callable
    act: Callable


def task_system(task: Task, model: Model | None = None, Q=None) -> System:
    """The system of ``task`` observed through its ``measurement`` (``tasks.make(...,
    obs="positions")``): ``h = g``, ``R = obs_noise^2 I``, the state's angles. The process is the
    task's own physics (``model`` None; params unused) with ``Q = (process_noise^2 dt + Q_FLOOR)
    I`` (or ``Q``), or ``model`` over the task's observations (through ``observe`` and
    ``state_from_obs``), its predicted variance the process noise unless ``Q`` is given."""
    meas = task.measurement
    if meas is None:
        raise ValueError(f"'{task.spec.name}' is fully observed; an estimator needs a "
                         "measurement (obs='positions')")  # fmt: skip
    if not task.obs_noise > 0.0:
        raise ValueError("an estimator needs measurement noise (obs_noise > 0): its "
                         "covariance R is obs_noise^2 I")  # fmt: skip
    s = int(task.prior and len(task.prior[0]) or jax.eval_shape(
        task.reset, jax.random.PRNGKey(0))[0].x.shape[0])  # fmt: skip
    R = task.obs_noise**2
    kw = dict(R=R, state_dim=s, angles=task.angles, y_angles=meas.angles)
    if model is None:
        q = task.process_noise**2 * task.spec.dt + Q_FLOOR if Q is None else Q
        return from_function(task.dynamics, meas.g, Q=q, **kw)
    if task.state_from_obs is None:
        raise ValueError(f"'{task.spec.name}' cannot recover its state from an observation")
    return from_model(model, meas.g, Q=Q, to_obs=task.observe, from_obs=task.state_from_obs,
                      **kw)  # fmt: skip


def task_prior(task: Task) -> tuple[Array, Array]:
    """The mean and covariance of the reset's physical state (``task.prior``)."""
    if task.prior is None:
        raise ValueError(f"'{task.spec.name}' declares no prior of its initial state")
    mean, std = (jnp.asarray(v, jnp.float32) for v in task.prior)
    return mean, jnp.diag(std**2)


def estimating_actor(inner: Actor | BeliefActor, estimator: Estimator, task: Task,
                     params: PyTree = None,
                     prior: tuple[Array, Array] | None = None) -> Actor:  # fmt: skip
    """``inner`` acting on the belief ``estimator`` keeps of ``task``'s state (see the module
    docstring); ``params`` are the estimator's model's (None: the task's physics). Its extras
    are ``(inner's extras, Estimate)``."""
    mean0, cov0 = task_prior(task) if prior is None else prior
    low = jnp.asarray(task.spec.act_low, jnp.float32)
    high = jnp.asarray(task.spec.act_high, jnp.float32)

    def init(key, y):
        k_belief, k_inner = jax.random.split(key)
        b = estimator.init(k_belief, mean0, cov0)
        obs = task.observe(mean0)
        return BeliefState(b, inner.init(k_inner, obs), jnp.zeros_like(low),
                           jnp.zeros((), bool))  # fmt: skip

    def act(state, key, y, task_state):
        b = state.belief
        predicted = estimator.predict(b, state.u_prev, params)
        b = jax.tree.map(lambda p, q: jnp.where(state.started, p, q), predicted, b)
        b = estimator.correct(b, y, params)
        mean, cov = estimator.moments(b)
        ts = None if task_state is None else task_state._replace(x=mean.astype(task_state.x.dtype))
        est = Estimate(mean, cov, b.ok)
        belief = (est,) if isinstance(inner, BeliefActor) else ()
        action, inner_state, extras = inner.act(state.inner, key, task.observe(mean), ts, *belief)
        u = jnp.clip(action, low, high)
        new = BeliefState(b, inner_state, u, jnp.ones((), bool))
        return action, new, (extras, est)

    return Actor(init, act)


def build_estimator(
    task, kind: str, *, particles: int = 1000, roughening: float = PF_ROUGHENING
) -> Estimator | None:
    """The estimator ``kind`` of a partially observed pure-JAX task through its own physics
    (None for ``kind='none'``); ValueError, naming the fix, where the two do not go together.
    ``roughening``: the particle filter's (:data:`PF_ROUGHENING`)."""
    from mbrax.estimation.estimator import make_estimator

    measured = getattr(task, "measurement", None) is not None
    if kind == "none":
        if measured:
            raise ValueError(f"'{task.spec.name}' gives measurements (obs 'positions'), not its "
                             "state: choose an estimator (ekf, ukf or pf)")  # fmt: skip
        return None
    if not measured:
        raise ValueError(f"the estimator {kind} needs a partially observed pure-JAX task "
                         "(obs 'positions', with obs_noise > 0)")  # fmt: skip
    system = task_system(task)
    return make_estimator(
        kind, system, state_dim=len(task.prior[0]), particles=particles, roughening=roughening
    )


def estimated_transitions(task: Task, trs, means: Array, smoothed: bool = False):
    """The transitions of an episode (numpy) with the observations of its estimated states in
    place of the measurements: what a model learns from when only measurements are logged.

    Filtered (``smoothed`` False): ``observe(mean_t)`` and ``observe(mean_{t+1})`` of the
    estimator's means, ``T - 1`` transitions (the last has no estimate after it). Smoothed:
    the RTS smoother's means of all ``T + 1`` states (:func:`smoothed_states`), every
    transition kept; each state then draws on the measurements after it too (on cartpole-swingup
    from positions, about half the filtered RMSE). A smoother that diverged falls back to the
    filtered means, with a warning."""
    import numpy as np

    n = trs.obs.shape[0]
    if smoothed and n:
        states, ok = smoothed_states(task, trs)
        if ok:
            obs = np.asarray(jax.vmap(task.observe)(states))
            kept = jax.tree.map(np.asarray, trs)
            return kept._replace(obs=obs[:-1], next_obs=obs[1:])
        warnings.warn("the RTS smoother diverged on this episode; the model learns from the "
                      "filtered estimates", RuntimeWarning, stacklevel=2)  # fmt: skip
    obs = np.asarray(jax.vmap(task.observe)(jnp.asarray(means[:n])))
    kept = jax.tree.map(lambda a: np.asarray(a)[: max(n - 1, 0)], trs)
    return kept._replace(obs=obs[:-1], next_obs=obs[1:])


_SMOOTHERS: dict[int, tuple[Task, Callable]] = {}  # one compiled smoother per task


def smoothed_states(task: Task, trs) -> tuple[Array, bool]:
    """The RTS smoother's means ``[T + 1, S]`` of an episode's states from its measurements
    (``trs.obs``, then the last ``next_obs``) and its actions (clipped to the bounds, as
    applied), through the task's physics from its prior; and whether every step stayed
    finite."""
    entry = _SMOOTHERS.get(id(task))
    if entry is None or entry[0] is not task:
        system, (mean0, cov0) = task_system(task), task_prior(task)
        low, high = (jnp.asarray(b, jnp.float32) for b in (task.spec.act_low, task.spec.act_high))

        def run(ys, us):
            r = rts_smooth(system, gaussian(mean0, cov0), ys, jnp.clip(us, low, high), None)
            return r.mean, r.ok

        entry = _SMOOTHERS[id(task)] = (task, jax.jit(run))
    ys = jnp.concatenate([jnp.asarray(trs.obs), jnp.asarray(trs.next_obs)[-1:]])
    means, ok = entry[1](ys, jnp.asarray(trs.action))
    return means, bool(ok)


__all__ = ["BeliefActor", "BeliefState", "Estimate", "PF_ROUGHENING", "Q_FLOOR", "build_estimator",
           "estimated_transitions", "estimating_actor", "smoothed_states", "task_prior",
           "task_system"]  # fmt: skip
