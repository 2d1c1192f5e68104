"""ME-TRPO (Kurutach et al. 2018, "Model-Ensemble Trust-Region Policy Optimization") on a
pure-JAX task: a stochastic policy optimised on whole fictitious trajectories through an
ensemble of dynamics models, with PPO's clipped objective in place of TRPO's trust region.

One outer iteration (:meth:`METRPO.iterate`):

1. ``episodes_per_iter`` real episodes of the current stochastic policy
   (:func:`mbrax.acting.episode` under ``vmap``, one jitted call) go into the real buffer;
   their first observations into a ring of real start states.
2. The ensemble is refitted, warm-started, on all real data (:func:`mbrax.models.fit.fit`:
   every member on its own bootstrap resample, early stopping on a holdout).
3. The policy phase (:meth:`METRPO.policy_phase`, one jitted ``lax.while_loop``): blocks of
   ``validate_every`` policy iterations (a ``lax.scan``), each a batch of ``rollouts``
   fictitious trajectories of ``horizon`` steps from real start states, every step predicted by
   a member drawn at random for each trajectory (:func:`random_member_step`: the batch is
   shuffled and shared out evenly among the K members, so a trajectory's member is uniform and
   independent from step to step), then GAE (Schulman et al. 2016) on a learned value baseline
   and ``ppo_epochs`` passes of minibatch updates of the clipped objective
   (:func:`ppo_clip_objective`) and the value regression. After each block the policy is
   validated on every member separately (:meth:`METRPO.validate`: the mean return of
   ``validation_rollouts`` trajectories through that member alone, the same start states and
   noise at every validation of the phase), and the stopping rule (:func:`stop_rule_update`)
   compares each member's return with the previous validation's: a validation at which fewer
   than ``improvement_threshold`` of the members improved counts against the policy, one at
   which enough did resets the count, and ``patience`` in a row end the phase. The phase also
   ends after ``max_policy_iters`` iterations. The policy of the last iteration is kept.

The policy: a diagonal Gaussian over pre-squash actions ``u`` (mean from a tanh MLP, a learned
state-independent log standard deviation), squashed as ``a = c + s tanh(u)`` into the task's
action bounds. PPO's probability ratio is that of the pre-squash densities (the squash's
Jacobian does not depend on the policy and cancels). A fictitious trajectory stops after a
predicted termination (the task's ``terminated`` on the predicted observation, or the learned
head); its end at the horizon is the end of its episode (no bootstrap).

Everything that changes is :class:`METRPOState`, one pytree value (checkpointed by key path).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mbrax import acting
from mbrax.algos.metrpo_config import METRPOConfig
from mbrax.algos.metrpo_parts import (
    GaussianPolicy,
    Imagined,
    StopRule,
    add_valid,
    gae,
    gaussian_entropy,
    gaussian_log_prob,
    masked_mean,
    members_needed,
    one_member_step,
    policy_init,
    ppo_clip_objective,
    random_member_step,
    squash,
    stop_index,
    stop_rule_init,
    stop_rule_update,
)
from mbrax.data.buffer import ReplayBuffer, buffer_init
from mbrax.models.build import build_model
from mbrax.models.ensemble import EnsembleParams
from mbrax.models.fit import FitResult, fit
from mbrax.models.nn import MLP, mlp
from mbrax.tasks.base import Task
from mbrax.types import Array, PRNGKey


class METRPOState(NamedTuple):
    """Everything ME-TRPO changes, as one pytree (checkpointed by key path)."""

    policy: GaussianPolicy
    value: MLP  # the baseline, obs[D] -> [1]
    policy_opt: optax.OptState
    value_opt: optax.OptState
    params: EnsembleParams  # the ensemble (normalisers inside)
    buffer: ReplayBuffer  # all real transitions
    starts: Array  # [C, D] a ring of real start states (first observations)
    n_starts: Array  # int32 []: start states added so far
    key: PRNGKey
    env_steps: Array  # int32 []
    episodes: Array  # int32 []: real episodes collected
    iterations: Array  # int32 []: outer iterations done
    policy_iters: Array  # int32 []: policy iterations done, all outer iterations together
    model_loss: Array  # float32 []: the last fit's holdout error (NaN before)


class METRPO:
    """ME-TRPO on one pure-JAX task with one config: pure functions of :class:`METRPOState`."""

    def __init__(self, task: Task, config: METRPOConfig | None = None):
        if not isinstance(task, Task):
            raise ValueError("ME-TRPO needs a built-in pure-JAX task")
        self.task = task
        self.config = cfg = METRPOConfig() if config is None else config
        if task.spec.num_actions is not None:
            raise ValueError("ME-TRPO's Gaussian policy needs continuous actions")
        self.model, _ = build_model(task, "ensemble", cfg.ensemble, jax.random.PRNGKey(0))
        self.horizon = task.spec.episode_len if cfg.horizon is None else cfg.horizon
        self.policy_tx = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm),
                                     optax.adam(cfg.policy_lr))  # fmt: skip
        self.value_tx = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm),
                                    optax.adam(cfg.value_lr))  # fmt: skip
        self.collect = jax.jit(self._collect)
        self.policy_phase = jax.jit(self._policy_phase)
        self._evaluate = jax.jit(self._evaluate_fn, static_argnums=2)

    # -- state --------------------------------------------------------------------------------

    def init(self, key: PRNGKey) -> METRPOState:
        """A fresh state: new networks and ensemble, empty buffers."""
        cfg, spec = self.config, self.task.spec
        k_pi, k_v, k_model, key = jax.random.split(key, 4)
        policy = policy_init(k_pi, spec.obs_dim, spec.act_dim, cfg.policy_hidden,
                             cfg.init_log_std)  # fmt: skip
        value = mlp(k_v, (spec.obs_dim, *cfg.value_hidden, 1), "tanh")
        zero = jnp.zeros((), jnp.int32)
        return METRPOState(
            policy=policy,
            value=value,
            policy_opt=self.policy_tx.init(policy),
            value_opt=self.value_tx.init(value),
            params=self.model.init(k_model),
            buffer=buffer_init(cfg.buffer_capacity, spec.obs_dim, spec.act_dim),
            starts=jnp.zeros((cfg.start_capacity, spec.obs_dim), jnp.float32),
            n_starts=zero,
            key=key,
            env_steps=zero,
            episodes=zero,
            iterations=zero,
            policy_iters=zero,
            model_loss=jnp.full((), jnp.nan, jnp.float32),
        )

    # -- acting -------------------------------------------------------------------------------

    def sample_action(self, policy: GaussianPolicy, key: PRNGKey, obs: Array):
        """``(u, action, log_prob)`` for one observation, from the stochastic policy."""
        mean = policy.net(obs)
        u = mean + jnp.exp(policy.log_std) * jax.random.normal(key, mean.shape, mean.dtype)
        spec = self.task.spec
        logp = gaussian_log_prob(u, mean, policy.log_std)
        return u, squash(u, spec.act_low, spec.act_high), logp

    def mode(self, policy: GaussianPolicy, obs: Array) -> Array:
        """The deterministic action ``c + s tanh(mean)`` (evaluation)."""
        spec = self.task.spec
        return squash(policy.net(obs), spec.act_low, spec.act_high)

    def _actor(self, policy: GaussianPolicy, deterministic: bool) -> acting.Actor:
        def act(astate, key, obs, task_state):
            if deterministic:
                return self.mode(policy, obs), astate, ()
            return self.sample_action(policy, key, obs)[1], astate, ()

        return acting.actor(act)

    def _collect(self, state: METRPOState) -> tuple[METRPOState, dict]:
        """``episodes_per_iter`` real episodes of the stochastic policy into the buffers."""
        cfg = self.config
        n = cfg.episodes_per_iter
        key, k_eps = jax.random.split(state.key)
        actor = self._actor(state.policy, False)
        ids = state.episodes + jnp.arange(n, dtype=jnp.int32)
        eps = jax.vmap(lambda k, i: acting.episode(self.task, actor, k, episode_id=i))(
            jax.random.split(k_eps, n), ids)  # fmt: skip
        flat = jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), eps.transitions)
        buf = add_valid(state.buffer, flat, eps.valid.reshape(-1))
        c, skip = cfg.start_capacity, max(n - cfg.start_capacity, 0)
        # more episodes than slots: only the last c starts are kept, so no two share a slot
        slots = (state.n_starts + skip + jnp.arange(n - skip)) % c
        starts = state.starts.at[slots].set(eps.transitions.obs[skip:, 0])
        steps = jnp.sum(eps.valid).astype(jnp.int32)
        state = state._replace(buffer=buf, starts=starts, n_starts=state.n_starts + n, key=key,
                               env_steps=state.env_steps + steps,
                               episodes=state.episodes + n)  # fmt: skip
        return state, {"train_return": jnp.mean(eps.ret), "collected": steps}

    def sample_starts(self, state: METRPOState, key: PRNGKey, n: int) -> Array:
        """``n`` real start states drawn uniformly from those kept."""
        have = jnp.maximum(jnp.minimum(state.n_starts, self.config.start_capacity), 1)
        return state.starts[jax.random.randint(key, (n,), 0, have)]

    # -- fictitious trajectories --------------------------------------------------------------

    def imagine(self, params, policy: GaussianPolicy, key: PRNGKey, start: Array,
                step_fn=None) -> Imagined:  # fmt: skip
        """Fictitious trajectories of ``horizon`` steps from ``start[B, D]`` under the
        stochastic policy; each step through a random member (:func:`random_member_step`,
        ``B`` a multiple of K), or through ``step_fn(key, obs, act) -> (pred, member)``."""
        task, model = self.task, self.model
        if step_fn is None:
            step_fn = lambda k, o, a: random_member_step(model, params, k, o, a)  # noqa: E731
        b = start.shape[0]

        def step(carry, k):
            obs, alive = carry
            k_act, k_model = jax.random.split(k)
            u, act, logp = jax.vmap(self.sample_action, in_axes=(None, 0, 0))(
                policy, jax.random.split(k_act, b), obs)  # fmt: skip
            pred, member = step_fn(k_model, obs, act)
            nxt = pred.mean
            reward = pred.reward if model.has_reward else jax.vmap(task.reward)(obs, act, nxt)
            if model.has_termination:
                term = pred.term_logit > 0
            else:
                term = jax.vmap(task.terminated)(nxt)
            out = Imagined(obs, u, act, logp, reward, nxt, term, alive, member)
            return (nxt, alive & ~term), out

        carry = (start, jnp.ones((b,), bool))
        _, traj = jax.lax.scan(step, carry, jax.random.split(key, self.horizon))
        return traj

    def validate(self, params, policy: GaussianPolicy, key: PRNGKey, start: Array) -> Array:
        """Each member's estimated return ``[K]``: the mean over ``start[B, D]`` of the
        (undiscounted) return of trajectories through that member alone."""

        def one(p):
            traj = self.imagine(params, policy, key, start, one_member_step(self.model, p))
            return jnp.mean(jnp.sum(traj.reward * traj.valid, axis=0))

        return jax.vmap(one)(params)

    # -- the policy update --------------------------------------------------------------------

    def _losses(self, policy, value, batch, clip):
        obs, u, old_logp, adv, ret, w = batch
        mean = jax.vmap(policy.net)(obs)
        logp = gaussian_log_prob(u, mean, policy.log_std)
        objective = ppo_clip_objective(logp, old_logp, adv, clip, w)
        entropy = gaussian_entropy(policy.log_std)
        v = jax.vmap(value)(obs)[:, 0]
        value_loss = masked_mean((v - ret) ** 2, w)
        kl = masked_mean(old_logp - logp, w)
        clipped = masked_mean((jnp.abs(jnp.exp(logp - old_logp) - 1.0) > clip).astype(jnp.float32),
                              w)  # fmt: skip
        policy_loss = -objective - self.config.entropy_coef * entropy
        return policy_loss, value_loss, {"kl": kl, "clip_frac": clipped, "entropy": entropy}

    def policy_iteration(self, params, starts_state: METRPOState, train, key: PRNGKey):
        """One policy iteration: a batch of fictitious trajectories through random members,
        GAE, ``ppo_epochs`` passes of minibatch updates. ``train`` is
        ``(policy, value, policy_opt, value_opt)``."""
        cfg = self.config
        policy, value, popt, vopt = train
        k_start, k_traj, k_epochs = jax.random.split(key, 3)
        start = self.sample_starts(starts_state, k_start, cfg.rollouts)
        traj = self.imagine(params, policy, k_traj, start)
        t = self.horizon
        v = jax.vmap(jax.vmap(value))(traj.obs)[..., 0]
        v_next = jax.vmap(jax.vmap(value))(traj.next_obs)[..., 0]
        last = (jnp.arange(t) == t - 1)[:, None]
        cont = (~traj.terminated & ~last).astype(jnp.float32)
        adv, ret = gae(traj.reward, v, v_next, cont, cfg.discount, cfg.gae_lambda)
        w = traj.valid.astype(jnp.float32)
        mu = masked_mean(adv, w)
        sd = jnp.sqrt(masked_mean((adv - mu) ** 2, w)) + 1e-8
        adv = (adv - mu) / sd
        flat = lambda x: x.reshape(t * cfg.rollouts, *x.shape[2:])  # noqa: E731
        data = tuple(map(flat, (traj.obs, traj.u, traj.log_prob, adv, ret, w)))
        n = t * cfg.rollouts
        size = n // cfg.minibatches

        def minibatch(carry, idx):
            policy, value, popt, vopt = carry
            batch = tuple(x[idx] for x in data)

            def pl(p):
                loss, _, info = self._losses(p, value, batch, cfg.clip)
                return loss, info

            def vl(vv):
                return self._losses(policy, vv, batch, cfg.clip)[1]

            (p_loss, info), g_p = jax.value_and_grad(pl, has_aux=True)(policy)
            v_loss, g_v = jax.value_and_grad(vl)(value)
            up, popt = self.policy_tx.update(g_p, popt, policy)
            uv, vopt = self.value_tx.update(g_v, vopt, value)
            policy, value = optax.apply_updates(policy, up), optax.apply_updates(value, uv)
            return (policy, value, popt, vopt), {"policy_loss": p_loss, "value_loss": v_loss,
                                                 **info}  # fmt: skip

        def epoch(carry, k):
            idx = jax.random.permutation(k, n)[: size * cfg.minibatches]
            return jax.lax.scan(minibatch, carry, idx.reshape(cfg.minibatches, size))

        train, metrics = jax.lax.scan(epoch, (policy, value, popt, vopt),
                                      jax.random.split(k_epochs, cfg.ppo_epochs))  # fmt: skip
        metrics = jax.tree.map(jnp.mean, metrics)
        metrics["imagined_return"] = jnp.mean(jnp.sum(traj.reward * traj.valid, axis=0))
        return train, metrics

    def _policy_phase(self, state: METRPOState) -> tuple[METRPOState, dict]:
        """Policy iterations in blocks of ``validate_every``, each block followed by a
        validation on every member, until the stopping rule or ``max_policy_iters``."""
        cfg = self.config
        params = state.params
        key, k_vstart, k_val, k_loop = jax.random.split(state.key, 4)
        v_start = self.sample_starts(state, k_vstart, cfg.validation_rollouts)
        validate = lambda pol: self.validate(params, pol, k_val, v_start)  # noqa: E731
        rule = stop_rule_init(validate(state.policy))
        train = (state.policy, state.value, state.policy_opt, state.value_opt)
        shapes = jax.eval_shape(lambda: self.policy_iteration(params, state, train, k_loop)[1])
        zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
        nv = cfg.max_validations
        ratios = jnp.full((nv,), jnp.nan, jnp.float32)
        member_returns = jnp.full((nv + 1, params_members(params)), jnp.nan,
                                  jnp.float32).at[0].set(rule.prev)  # fmt: skip

        def cond(c):
            _, rule, n, *_ = c
            return ~rule.stopped & (n < nv)

        def body(c):
            train, rule, n, key, ratios, member_returns, _ = c
            key, k_block = jax.random.split(key)
            train, metrics = jax.lax.scan(
                lambda tr, k: self.policy_iteration(params, state, tr, k), train,
                jax.random.split(k_block, cfg.validate_every))  # fmt: skip
            returns = validate(train[0])
            rule, ratio = stop_rule_update(rule, returns, cfg.improvement_threshold,
                                           cfg.patience)  # fmt: skip
            last = jax.tree.map(lambda x: x[-1], metrics)
            return (train, rule, n + 1, key, ratios.at[n].set(ratio),
                    member_returns.at[n + 1].set(returns), last)  # fmt: skip

        init = (train, rule, jnp.zeros((), jnp.int32), k_loop, ratios, member_returns, zeros)
        train, rule, n, _, ratios, member_returns, last = jax.lax.while_loop(cond, body, init)
        policy, value, popt, vopt = train
        iters = n * cfg.validate_every
        state = state._replace(policy=policy, value=value, policy_opt=popt, value_opt=vopt,
                               key=key, policy_iters=state.policy_iters + iters)  # fmt: skip
        info = {**last, "policy_iters": iters, "validations": n, "stopped": rule.stopped,
                "improve_ratio": ratios[jnp.maximum(n - 1, 0)], "ratios": ratios,
                "member_returns": member_returns,
                "validated_return": jnp.mean(member_returns[n])}  # fmt: skip
        return state, info

    # -- model --------------------------------------------------------------------------------

    def fit_model(self, state: METRPOState) -> tuple[METRPOState, FitResult]:
        """Refit the ensemble, warm-started, on every real transition."""
        key, k_fit = jax.random.split(state.key)
        params, res = fit(self.model, state.params, state.buffer, k_fit, self.config.fitting)
        loss = float(np.mean(np.asarray(res.holdout_mse)))
        return state._replace(params=params, key=key, model_loss=jnp.float32(loss)), res

    # -- the loop -----------------------------------------------------------------------------

    def iterate(self, state: METRPOState) -> tuple[METRPOState, dict]:
        """One outer iteration: collect, refit, the policy phase. Metrics: the collection's,
        the fit's and the policy phase's (``ratios`` and ``member_returns`` per validation)."""
        state, collected = self.collect(state)
        state, res = self.fit_model(state)
        state, phase = self.policy_phase(state)
        state = state._replace(iterations=state.iterations + 1)
        out = {**jax.device_get(collected), **jax.device_get(phase),
               "fit_epochs": res.epochs, "model_loss": float(state.model_loss)}  # fmt: skip
        return state, out

    def _evaluate_fn(self, policy, key, episodes):
        actor = self._actor(policy, True)
        eps = jax.vmap(lambda k: acting.episode(self.task, actor, k))(
            jax.random.split(key, episodes))  # fmt: skip
        return eps.ret

    def evaluate(self, state: METRPOState, key: PRNGKey, episodes: int) -> Array:
        """Returns ``[episodes]`` of the deterministic (mean) policy."""
        return self._evaluate(state.policy, key, episodes)


def params_members(params) -> int:
    return jax.tree.leaves(params)[0].shape[0]


__all__ = ["METRPO", "GaussianPolicy", "Imagined", "METRPOConfig", "METRPOState", "StopRule",
           "add_valid", "gae", "gaussian_log_prob", "members_needed", "one_member_step",
           "policy_init", "ppo_clip_objective", "random_member_step", "stop_index",
           "stop_rule_init", "stop_rule_update"]  # fmt: skip
