"""MPC with a policy: a share of a sampling planner's population follows a learned policy,
closed loop through the model, at equal total population (LOOP, Sikchi et al. 2021; TD-MPC2,
Hansen et al. 2024). What PETS, MPQ and MBPO's planning actor share.

- **The population**: ``M = round(share * population)`` candidates come from the policy and the
  sampled population shrinks by ``M`` (:func:`policy_count`, :func:`sampled_planner`), so the
  planner evaluates as many candidates as without the policy (iCEM's later iterations, whose
  sampled populations decay, evaluate the policy's candidates again).
- **The candidates**: ``M`` noise sequences ``[M, H, A']``, each turned into actions by
  ``policy(pi_params, obs, noise_t)`` along the model's mean (or the true dynamics), handed to
  the planner as ``plan(..., extra=...)`` (:func:`model_candidates`, :func:`oracle_candidates`,
  on :mod:`mbrax.policy_rollout`). The policy's parameters are arguments of the compiled call.
- **A policy that imitates the planner** (:class:`PolicyPrior`): a deterministic
  ``policies.imitation.Student`` behaviour-cloned on the actions executed in the planned
  episodes (:func:`fit_prior`), with Gaussian noise in half-widths of the action box
  (:func:`student_policy`). PETS and MPQ use it; MBPO proposes with its SAC actor instead.
- **Which plans were the policy's**: the planners report it themselves, as
  ``PlanInfo.policy_weight``: for CEM / iCEM executing the best candidate 1 when it was one of
  the policy's (for iCEM also an elite kept from one), for MPPI its weight on the policy's
  candidates in its last iteration.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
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
from mbrax.types import Array, PRNGKey, PyTree, TaskSpec

POLICY_LR = 1e-3  # Adam's learning rate of the behaviour cloning
POLICY_BATCH = 256


class PolicyPrior(NamedTuple):
    """The student and its optimiser state (part of an algorithm's state: checkpoints hold it)."""

    student: Student
    opt_state: PyTree


def policy_count(share: float, population: int) -> int:
    """``M``, the policy's candidates per planner iteration (0 without a policy)."""
    return int(round(share * population)) if share else 0


def check_share(share: float, population: int, planner: str) -> None:
    """Refuse a share outside ``[0, 1)``, one that rounds to no candidate or leaves no sampled
    one, or a planner that takes no extra candidates, in one line."""
    if not 0.0 <= share < 1.0:
        raise ValueError(f"policy share must be in [0, 1), got {share}")
    if not share:
        return
    if planner == "random":
        raise ValueError("a policy's candidates need a sampling planner (cem, icem, mppi)")
    m = policy_count(share, population)
    if m == 0:
        raise ValueError(f"policy share {share} gives no candidate of the population {population}")
    if m >= population:
        raise ValueError(f"policy share {share} leaves no sampled candidates of the population "
                         f"{population}")  # fmt: skip


def sampled_planner(planner_cfg, share: float):
    """The planner's config (a ``PlannerConfig``) with its sampled population shrunk by the
    policy's candidates."""
    m = policy_count(share, planner_cfg.population)
    if m == 0:
        return planner_cfg
    p = planner_cfg
    if m >= p.population:
        raise ValueError(f"policy share {share} leaves no sampled candidates of the population "
                         f"{p.population}")  # fmt: skip
    return dataclasses.replace(p, population=p.population - m,
                               elites=min(p.elites, p.population - m))  # fmt: skip


# -- the student ------------------------------------------------------------------------------


def prior_init(key: PRNGKey, spec: TaskSpec, hidden=(64, 64)) -> PolicyPrior:
    student = student_init(key, spec, hidden=hidden)
    return PolicyPrior(student, optax.adam(POLICY_LR).init(student))


@functools.partial(jax.jit, static_argnames=("steps",))
def _fit(prior: PolicyPrior, obs, actions, size, key, steps: int) -> PolicyPrior:
    weights = (jnp.arange(obs.shape[0]) < size).astype(jnp.float32)
    student = with_normalizer(prior.student, obs, weights)
    student, opt_state, _ = fit_student(student, prior.opt_state, optax.adam(POLICY_LR), obs,
                                        actions, size, key, steps=steps,
                                        batch_size=POLICY_BATCH)  # fmt: skip
    return PolicyPrior(student, opt_state)


def fit_prior(prior: PolicyPrior, buffer, key: PRNGKey, steps: int,
              first_episode: int) -> PolicyPrior:  # fmt: skip
    """``prior`` after ``steps`` Adam steps of behaviour cloning on the buffer's transitions of
    episodes ``>= first_episode`` (the planned ones: its observations and the actions taken),
    padded to a power of two so the fit compiles once per size bucket. Only the episode ids
    come to the host (the rows' count sets the bucket); the rows are gathered where they are."""
    d, n = buffer.data, int(buffer.size)
    keep = np.flatnonzero((np.arange(buffer.capacity) < n)
                          & (np.asarray(d.episode) >= first_episode))  # fmt: skip
    if keep.size == 0:
        return prior
    pad = size_bucket(keep.size)
    idx = jnp.asarray(np.concatenate([keep, np.full(pad - keep.size, keep[0])]), jnp.int32)
    obs, act = d.obs[idx], d.action[idx]
    return _fit(prior, obs, act, jnp.asarray(keep.size), key, steps)


def student_policy(student: Student, obs: Array, noise: Array) -> Array:
    """The student's action plus ``noise`` (in half-widths of the action box)."""
    return student(obs) + student.scale * noise


# -- the candidates ---------------------------------------------------------------------------


def _noise(key: PRNGKey, shape: tuple[int, int, int], noise_std: float):
    k_noise, k_roll = jax.random.split(jax.random.fold_in(key, 7))
    return noise_std * jax.random.normal(k_noise, shape), k_roll


def model_candidates(model, params, key: PRNGKey, obs: Array, policy: Callable,
                     policy_params: PyTree, shape: tuple[int, int, int], noise_std: float,
                     members: Array | None = None) -> Array:  # fmt: skip
    """The policy's ``[M, H, A]`` candidates from ``obs`` along the model's mean, ``shape =
    (M, H, A')`` its noise's, std ``noise_std``, drawn from ``key`` (folded, so the planner
    may take the same key)."""
    noise, k_roll = _noise(key, shape, noise_std)
    return policy_candidates(model, params, k_roll, obs, policy, policy_params, noise,
                             members=members)  # fmt: skip


def oracle_candidates(dynamics: Callable, observe: Callable, x: Array, key: PRNGKey,
                      policy: Callable, policy_params: PyTree, shape: tuple[int, int, int],
                      noise_std: float) -> Array:  # fmt: skip
    """The policy's ``[M, H, A]`` candidates along the true dynamics from the true state ``x``."""
    noise, _ = _noise(key, shape, noise_std)
    return oracle_policy_candidates(dynamics, observe, x, policy, policy_params, noise)


__all__ = ["POLICY_BATCH", "POLICY_LR", "PolicyPrior", "check_share", "fit_prior",
           "model_candidates", "oracle_candidates", "policy_count",
           "prior_init", "sampled_planner", "student_policy"]  # fmt: skip
