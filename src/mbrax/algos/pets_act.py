"""How PETS acts, the pieces kept out of ``pets.py``: the policy that seeds the planner's
population, and the safety filter of one step.

**MPC with a policy** (``PETSConfig.policy_share``; LOOP, Sikchi et al. 2021, and TD-MPC2,
Hansen et al. 2024, seed their planners' populations with a policy's samples). A deterministic
student (``policies.imitation.Student``) imitates the actions PETS executed in its planned
episodes (behaviour cloning on the buffer, refitted after every model fit). At every step, ``M =
round(policy_share * population)`` candidates follow the student under Gaussian noise (std
``policy_noise`` in half-widths of the action box) closed loop through the model's mean (or the
true dynamics for the oracle), and their actions join the sampled candidates
(``plan(..., extra=...)``); the sampled population shrinks by ``M``, so the planner evaluates
as many candidates as without the policy in its first iteration (iCEM evaluates the extra
candidates again in each later one, on top of its decayed population). Whether the executed
plan is one of the policy's candidates is recorded per step (with ``execute='best'`` the plan
is the best candidate evaluated, a policy candidate or a sampled one).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mbrax.policies.imitation import (
    Student,
    fit_student,
    size_bucket,
    student_init,
    with_normalizer,
)
from mbrax.policy_rollout import oracle_policy_candidates, policy_candidates
from mbrax.safety.belief import belief_margin_filter, belief_model_filter
from mbrax.safety.learned import ensemble_cbf_filter, ensemble_next_barrier, model_filter
from mbrax.types import Array, PyTree, TaskSpec

POLICY_LR = 1e-3  # Adam's learning rate of the behaviour cloning
POLICY_BATCH = 256


class PolicyPrior(NamedTuple):
    """The student and its optimiser state (part of ``PETSState``, so checkpoints hold it)."""

    student: Student
    opt_state: PyTree


def policy_count(cfg) -> int:
    """``M``, the policy's candidates per planner iteration (0 without a policy)."""
    return int(round(cfg.policy_share * cfg.planner.population)) if cfg.policy_share else 0


def planner_config(cfg):
    """The planner's config with its sampled population shrunk by the policy's candidates."""
    m = policy_count(cfg)
    if m == 0:
        return cfg.planner
    p = cfg.planner
    if m >= p.population:
        raise ValueError(f"policy share {cfg.policy_share} leaves no sampled candidates of the "
                         f"population {p.population}")  # fmt: skip
    return dataclasses.replace(p, population=p.population - m,
                               elites=min(p.elites, p.population - m))  # fmt: skip


def policy_init(key, spec: TaskSpec, cfg) -> PolicyPrior | None:
    if policy_count(cfg) == 0:
        return None
    student = student_init(key, spec, hidden=cfg.policy_hidden)
    return PolicyPrior(student, optax.adam(POLICY_LR).init(student))


@functools.partial(jax.jit, static_argnames=("steps",))
def _fit(prior: PolicyPrior, obs, actions, size, key, steps: int) -> PolicyPrior:
    weights = (jnp.arange(obs.shape[0]) < size).astype(jnp.float32)
    student = with_normalizer(prior.student, obs, weights)
    student, opt_state, _ = fit_student(student, prior.opt_state, optax.adam(POLICY_LR), obs,
                                        actions, size, key, steps=steps,
                                        batch_size=POLICY_BATCH)  # fmt: skip
    return PolicyPrior(student, opt_state)


def fit_policy(prior: PolicyPrior, buffer, key, steps: int, first_episode: int) -> PolicyPrior:
    """``prior`` after ``steps`` Adam steps of behaviour cloning on the buffer's transitions of
    episodes ``>= first_episode`` (the planned ones: its observations and the actions taken),
    padded to a power of two so the fit compiles once per size bucket."""
    d, n = buffer.data, int(buffer.size)
    keep = np.flatnonzero((np.arange(buffer.capacity) < n)
                          & (np.asarray(d.episode) >= first_episode))  # fmt: skip
    if keep.size == 0:
        return prior
    pad = size_bucket(keep.size)
    idx = np.concatenate([keep, np.full(pad - keep.size, keep[0])])
    obs, act = jnp.asarray(np.asarray(d.obs)[idx]), jnp.asarray(np.asarray(d.action)[idx])
    return _fit(prior, obs, act, jnp.asarray(keep.size), key, steps)


def policy_fn(student: Student, obs: Array, noise: Array) -> Array:
    """The student's action plus ``noise`` (in half-widths of the action box)."""
    return student(obs) + student.scale * noise


def candidates(pets, params, members, key, obs, x, prior: PolicyPrior) -> Array:
    """The policy's ``[M, H, A]`` candidates from ``obs`` (through the model's mean) or from the
    true state ``x`` (the oracle)."""
    cfg, spec = pets.cfg, pets.spec
    k_noise, k_roll = jax.random.split(jax.random.fold_in(key, 7))
    shape = (policy_count(cfg), cfg.planner.horizon, spec.act_dim)
    noise = cfg.policy_noise * jax.random.normal(k_noise, shape)
    if cfg.model == "oracle":
        task = pets.task
        return oracle_policy_candidates(task.dynamics, task.observe, x, policy_fn, prior.student,
                                        noise)  # fmt: skip
    return policy_candidates(pets.model, params, k_roll, obs, policy_fn, prior.student, noise,
                             members=members)  # fmt: skip


def from_policy(seq: Array, extra: Array, low, high) -> Array:
    """Whether the plan ``seq[H, A]`` is one of the (clipped) policy candidates ``extra``."""
    extra = jnp.clip(extra, jnp.asarray(low), jnp.asarray(high))
    return jnp.any(jnp.all(jnp.abs(extra - seq[None]) <= 1e-6, axis=(1, 2)))


def evaluate_many(pets, keys: Array):
    """``len(keys)`` MPC episodes of a pure-JAX task with the current model, in one compiled
    program (the episode vmapped over the keys): an ``acting.Episode`` with a leading ``[B]``
    axis on every field. Nothing is learned or added to the buffer."""
    if not pets.is_jax:
        raise ValueError(f"evaluate_many needs a pure-JAX task; '{pets.spec.name}' is not one")
    run = pets._compiled.get("episodes_vmapped")
    if run is None:
        axes = (None, None, 0, None, None, None)
        run = pets._compiled["episodes_vmapped"] = jax.jit(jax.vmap(pets._jax_episode_fn(False),
                                                                    in_axes=axes))  # fmt: skip
    return run(pets.params, pets.elites, keys, jnp.int32(pets.episode), pets.support(),
               pets.state.policy)  # fmt: skip


def safe_action(pets, params, members, obs, x, u_nom, cov=None):
    """The safe action for ``u_nom`` and the filter's info (inside the compiled episode);
    with an estimator's covariance ``cov`` the filter on the belief (``x`` its mean)."""
    task, spec, s, barrier = pets.task, pets.spec, pets.cfg.safety, pets.barrier
    kw = dict(low=spec.act_low, high=spec.act_high, gamma=s.gamma, offset=s.offset)
    on_x, oracle = (lambda z: barrier(task.observe(z))), pets.cfg.model == "oracle"
    if cov is not None and oracle:
        q, dist = task.process_noise**2 * spec.dt, s.disturbance
        flt = belief_model_filter(task.dynamics, barrier=on_x, cov=cov, process_cov=q,
                                  disturbance=dist, confidence=s.confidence, **kw)  # fmt: skip
    elif cov is not None:
        nb = ensemble_next_barrier(pets.model, params, barrier=barrier, members=members,
                                   disturbance=s.disturbance)  # fmt: skip
        flt = belief_margin_filter(lambda z, u: nb(task.observe(z), u), barrier=on_x, cov=cov,
                                   confidence=s.confidence, **kw)  # fmt: skip
    elif oracle:
        flt = model_filter(task.dynamics, barrier=on_x, disturbance=s.disturbance, **kw)
    else:
        flt = ensemble_cbf_filter(pets.model, params, barrier=barrier, members=members,
                                  kappa=s.kappa, disturbance=s.disturbance, **kw)  # fmt: skip
    u, _, info = flt.filter(flt.init(), x if oracle or cov is not None else obs, u_nom)
    return u, info


__all__ = ["PolicyPrior", "candidates", "evaluate_many", "fit_policy", "from_policy",
           "planner_config",
           "policy_count", "policy_fn", "policy_init", "safe_action"]  # fmt: skip
