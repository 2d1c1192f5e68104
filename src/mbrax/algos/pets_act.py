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
candidates again in each later one, on top of its decayed population). The share of each
executed plan owed to the policy, the planner's ``PlanInfo.policy_weight``, is recorded per
step (with ``execute='best'`` the plan is the best candidate evaluated, a policy candidate or a
sampled one: 1 or 0; MPPI's is its weight on the policy's candidates). The pieces other
algorithms share (the student, its fit, the candidates) are :mod:`mbrax.policy_prior`'s; these
are PETS's views of them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mbrax import policy_prior
from mbrax.policy_prior import PolicyPrior
from mbrax.rollout import noise_batch
from mbrax.safety.belief import belief_margin_filter, belief_model_filter
from mbrax.safety.learned import ensemble_cbf_filter, ensemble_next_barrier, model_filter
from mbrax.types import Array, TaskSpec

policy_fn = policy_prior.student_policy  # the student's action plus noise (half-widths)


def policy_count(cfg) -> int:
    """``M``, the policy's candidates per planner iteration (0 without a policy)."""
    return policy_prior.policy_count(cfg.policy_share, cfg.planner.population)


def planner_config(cfg):
    """The planner's config with its sampled population shrunk by the policy's candidates."""
    return policy_prior.sampled_planner(cfg.planner, cfg.policy_share)


def policy_init(key, spec: TaskSpec, cfg) -> PolicyPrior | None:
    if policy_count(cfg) == 0:
        return None
    return policy_prior.prior_init(key, spec, hidden=cfg.policy_hidden)


def fit_policy(prior: PolicyPrior, buffer, key, steps: int, first_episode: int) -> PolicyPrior:
    """``prior`` cloned on the planned episodes' actions (:func:`mbrax.policy_prior.fit_prior`)."""
    return policy_prior.fit_prior(prior, buffer, key, steps, first_episode)


def candidates(pets, params, members, key, obs, x, prior: PolicyPrior) -> Array:
    """The policy's ``[M, H, A]`` candidates from ``obs`` (through the model's mean) or from the
    true state ``x`` (the oracle)."""
    cfg, spec = pets.cfg, pets.spec
    shape = (policy_count(cfg), cfg.planner.horizon, spec.act_dim)
    if cfg.model == "oracle":
        task = pets.task
        return policy_prior.oracle_candidates(task.dynamics, task.observe, x, key, policy_fn,
                                              prior.student, shape, cfg.policy_noise)  # fmt: skip
    return policy_prior.model_candidates(pets.model, params, key, obs, policy_fn, prior.student,
                                         shape, cfg.policy_noise, members=members)  # fmt: skip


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
    with noise_batch(keys.shape[0]):  # the B episodes' rollout noise counts together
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


__all__ = ["PolicyPrior", "candidates", "evaluate_many", "fit_policy", "planner_config",
           "policy_count", "policy_fn", "policy_init", "safe_action"]  # fmt: skip
