"""MBPO acting by MPC through its own ensemble (``MBPOConfig.act = "plan"``), the pieces kept
out of ``mbpo.py``.

At every real step a sampling planner (``MBPOConfig.planner``) ranks action sequences by their
return through the ensemble's elites (TS-inf, one particle per elite, the task's reward or the
learned head, termination as the rollouts have it), closed with the SAC critic's
``Q(s_(H-1), a_(H-1))`` discounted by ``sac.discount`` when ``plan_value`` (as LOOP, Sikchi et
al. 2021, closes its planner with its SAC critic). With ``policy_share`` a share of the
population follows the SAC actor closed loop through the ensemble's mean, its
reparameterisation noise scaled by ``policy_noise`` (:mod:`mbrax.policy_prior`), and the
sampled population shrinks by as many. The policy's share of each plan is the planner's
``PlanInfo.policy_weight``: for CEM / iCEM executing the best candidate, 1 when the executed
sequence is one of the actor's candidates (for iCEM also an elite kept from one), for MPPI its
weight on the actor's candidates in the last iteration. The actor, the
critic, the ensemble and its elites are arguments of the compiled chunk (they come with the
state), so a new policy compiles nothing.
SAC learns as in MBPO, from the real transitions the planner collects and the branched
rollouts; the uniform steps before ``init_steps`` stay uniform.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from mbrax import acting
from mbrax import policy_prior as prior
from mbrax.planners.config import build_planner
from mbrax.policies import networks as nets
from mbrax.rollout import model_objective
from mbrax.types import Array, PRNGKey


class PlanActing:
    """The planner of one MBPO instance and its acting pieces (pure functions of the state)."""

    def __init__(self, mbpo):
        cfg, spec = mbpo.config, mbpo.task.spec
        self.mbpo, self.cfg = mbpo, cfg
        self.n_policy = prior.policy_count(cfg.policy_share, cfg.planner.population)
        self.planner_cfg = prior.sampled_planner(cfg.planner, cfg.policy_share)
        self.planner = build_planner(self.planner_cfg, spec)
        self.low, self.high = spec.act_low, spec.act_high
        self.evaluate = jax.jit(self._evaluate, static_argnums=2)

    def q_value(self, critic, obs: Array, action: Array) -> Array:
        """The smaller of SAC's twin critics at one ``obs[D]``, ``action[A]``."""
        return jnp.min(nets.twin_q(critic, obs[None], action[None], self.low, self.high))

    def sac_policy(self, actor, obs: Array, noise: Array) -> Array:
        """SAC's squashed Gaussian at ``obs`` with its standard-normal noise ``noise[A]``."""
        sac = self.cfg.sac
        mean, log_std = nets.gaussian(actor, obs, sac.log_std_min, sac.log_std_max)
        return nets.squashed_mode(mean + jnp.exp(log_std) * noise, self.low, self.high)

    def objective(self, params, elites, critic, obs: Array):
        """The planner's objective at ``obs``: the ensemble's TS-inf return, closed by ``Q``."""
        mbpo, cfg = self.mbpo, self.cfg
        task, model = mbpo.task, mbpo.model
        kw = {}
        if cfg.plan_value:
            kw = dict(terminal_value=self.q_value, value_params=critic, value_kind="q",
                      discount=cfg.sac.discount)  # fmt: skip
        return model_objective(model, params, obs,
                               reward_fn=None if model.has_reward else task.reward,
                               terminated_fn=task.terminated if cfg.termination == "task" else None,
                               method="tsinf", particles=elites.shape[0], members=elites,
                               **kw)  # fmt: skip

    def candidates(self, params, elites, actor, key: PRNGKey, obs: Array) -> Array:
        """The SAC actor's ``[M, H, A]`` candidates from ``obs`` along the ensemble's mean."""
        shape = (self.n_policy, self.cfg.planner.horizon, self.mbpo.task.spec.act_dim)
        return prior.model_candidates(self.mbpo.model, params, key, obs, self.sac_policy, actor,
                                      shape, self.cfg.policy_noise, members=elites)  # fmt: skip

    def plan_step(self, params, elites, sac, pstate, key: PRNGKey, obs: Array):
        """``(action[A], planner state, the policy's share of the plan)`` (NaN share without a
        policy)."""
        objective = self.objective(params, elites, sac.critic, obs)
        if not self.n_policy:
            seq, pstate, _ = self.planner.plan(pstate, key, obs, objective)
            return seq[0], pstate, jnp.full((), jnp.nan, jnp.float32)
        extra = self.candidates(params, elites, sac.actor, key, obs)
        seq, pstate, info = self.planner.plan(pstate, key, obs, objective, extra=extra)
        return seq[0], pstate, jnp.asarray(info.policy_weight, jnp.float32)

    def actor(self, state, warm) -> acting.Actor:
        """The behaviour of the chunk: uniform actions while ``warm`` (a traced bool), MPC
        through ``state``'s ensemble otherwise; extras: the policy's share of the plan."""
        low = jnp.asarray(self.low, jnp.float32)
        high = jnp.asarray(self.high, jnp.float32)
        nan = jnp.full((), jnp.nan, jnp.float32)

        def act(pstate, key, obs, task_state):
            def uniform(_):
                a = jax.random.uniform(key, low.shape, jnp.float32, minval=low, maxval=high)
                return a, pstate, nan

            def planned(_):
                return self.plan_step(state.params, state.elites, state.sac, pstate, key, obs)

            return jax.lax.cond(warm, uniform, planned, None)

        return acting.actor(act, init=lambda key, obs: self.planner.init())

    def envs_init(self, key: PRNGKey) -> acting.EnvsState:
        """The one environment, reset, its actor state the planner's first warm start."""
        init_only = acting.actor(lambda *a: None, init=lambda key, obs: self.planner.init())
        return acting.envs_init(self.mbpo.task, init_only, key, 1)

    def _evaluate(self, state, key: PRNGKey, episodes: int) -> Array:
        """Returns ``[episodes]`` of MPC through ``state`` (the agent as it acts), episode ``i``
        from ``jax.random.split(key, episodes)[i]`` as the actor's evaluation."""
        run = functools.partial(acting.episode, self.mbpo.task, self.actor(state, False))
        return jax.vmap(lambda k: run(k).ret)(jax.random.split(key, episodes))


__all__ = ["PlanActing"]
