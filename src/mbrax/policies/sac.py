"""Soft actor-critic (Haarnoja et al. 2018, "Soft Actor-Critic Algorithms and Applications") as
pure functions over Equinox modules, compiled end to end on a pure-JAX task.

* :class:`SACConfig`: the hyperparameters, with the paper's defaults where it gives them.
* :class:`SACState`: everything that changes, as one pytree value: the actor, the twin critics
  and their targets, ``log_alpha``, the three optax (Adam) states, the replay buffer, a key and
  the step counters.
* :class:`SAC` holds the task and the config (static) and the pure functions over the state:
  ``update(state, batch) -> (state, metrics)`` is one gradient step of the critics, the actor
  and the temperature, then Polyak averaging of the target critics; ``update_many(state)`` is the
  jitted ``lax.scan`` of the updates that follow each step of the environments (minibatches
  drawn from the buffer inside); ``train_chunk(state, envs) -> (state, envs, metrics)`` is one
  jitted program of ``chunk_steps`` steps of the ``n_envs`` environments
  (:func:`mbrax.acting.run_steps`, auto-reset), each followed by adding its transitions to the
  buffer and the updates. Calling it again does not recompile.
* On a Python-stepped task (a Gymnasium or DMC one, ``tasks.make_gym_task``) ``gym_chunk(state,
  stepper) -> (state, metrics)`` is the same ``chunk_steps`` steps with the same metrics, the
  environment held by ``stepper = sac.stepper(env, state)`` (:class:`mbrax.acting.GymStepper`):
  per env step one jitted act, the environment's step in Python (``terminated`` as it reports,
  ``truncated`` at the time limit, a new episode after either), then one jitted call that adds
  the transition to the buffer and runs the updates (the state donated; fixed shapes, so
  nothing recompiles). The state stays one pytree, but the environment is not in it: a state
  restored from a checkpoint continues in a new episode.
* :func:`evaluate`: returns of the deterministic (mean) actor, episodes under ``vmap``; on a
  Python-stepped task :func:`gym_evaluate`, one episode after another in the instance given
  (give it one of its own, not the training environment).

The critic target is ``r + discount (1 - terminated) (min_j Q'_j(s', a') - alpha log pi(a'|s'))``
with ``a' ~ pi(.|s')``: a termination stops bootstrapping, a truncation (time limit) does not.
The temperature follows ``min_{log alpha} -log alpha E[log pi(a|s) + target_entropy]``.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mbrax import acting
from mbrax.data.buffer import (
    ReplayBuffer,
    buffer_add,
    buffer_init,
    next_episode,
    sample_transitions,
)
from mbrax.models.nn import MLP
from mbrax.policies import networks as nets
from mbrax.policies.sac_config import SACConfig
from mbrax.tasks.base import Task
from mbrax.types import Array, PRNGKey, Transition


class SACState(NamedTuple):
    """Everything SAC changes, as one pytree (checkpointed by key path)."""

    actor: MLP
    critic: MLP  # twin critics, a leading axis of 2 on every leaf
    target_critic: MLP
    log_alpha: Array  # float32 []
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    alpha_opt: optax.OptState
    buffer: ReplayBuffer
    key: PRNGKey
    env_steps: Array  # int32 []: transitions collected
    updates: Array  # int32 []: gradient updates done


def critic_target(reward, terminated, next_q, next_log_prob, alpha, discount) -> Array:
    """The soft Bellman target ``r + discount (1 - terminated) (next_q - alpha next_log_prob)``;
    ``next_q`` is the smaller target critic at ``(s', a')``, ``a' ~ pi(.|s')``."""
    soft_value = next_q - alpha * next_log_prob
    return reward + discount * jnp.where(terminated, 0.0, soft_value)


class SAC:
    """SAC on one pure-JAX task with one config: pure functions of :class:`SACState`."""

    def __init__(self, task: Task, config: SACConfig | None = None):
        self.task = task
        self.config = cfg = SACConfig() if config is None else config
        spec = task.spec
        self.low, self.high = spec.act_low, spec.act_high
        self.target_entropy = (
            -float(spec.act_dim) if cfg.target_entropy is None else float(cfg.target_entropy)
        )
        self.actor_tx = optax.adam(cfg.actor_lr)
        self.critic_tx = optax.adam(cfg.critic_lr)
        self.alpha_tx = optax.adam(cfg.alpha_lr)
        self.update_many = jax.jit(self._update_many)
        self.train_chunk = jax.jit(self._train_chunk)
        # a Python-stepped task (Gymnasium, DeepMind Control): one jitted call to act and one
        # to learn per env step (compiled on first use only)
        self.python_stepped = not isinstance(task, Task)
        if self.python_stepped and cfg.n_envs != 1:
            raise ValueError(f"a Python-stepped task ({spec.name}) steps one environment; got "
                             f"n_envs {cfg.n_envs}")  # fmt: skip
        self.gym_act = jax.jit(self._gym_act)
        self.gym_learn = jax.jit(self._gym_learn, donate_argnums=0)

    # -- state --------------------------------------------------------------------------------

    def init(self, key: PRNGKey) -> SACState:
        """A fresh state: new networks (targets equal to the critics), an empty buffer."""
        cfg, spec = self.config, self.task.spec
        k_actor, k_critic, key = jax.random.split(key, 3)
        d, a = spec.obs_dim, spec.act_dim
        actor = nets.actor_init(k_actor, d, a, cfg.hidden, cfg.activation)
        critic = nets.twin_critic_init(k_critic, d, a, cfg.hidden, cfg.activation)
        log_alpha = jnp.log(jnp.asarray(cfg.init_temperature, jnp.float32))
        zero = jnp.zeros((), jnp.int32)
        return SACState(
            actor=actor,
            critic=critic,
            target_critic=jax.tree.map(jnp.copy, critic),
            log_alpha=log_alpha,
            actor_opt=self.actor_tx.init(actor),
            critic_opt=self.critic_tx.init(critic),
            alpha_opt=self.alpha_tx.init(log_alpha),
            buffer=buffer_init(cfg.buffer_capacity, d, a),
            key=key,
            env_steps=zero,
            updates=zero,
        )

    def envs_init(self, key: PRNGKey) -> acting.EnvsState:
        """``n_envs`` freshly reset environments for :meth:`train_chunk`."""
        return acting.envs_init(self.task, acting.actor(self._act_fn(None, False)), key,
                                self.config.n_envs)  # fmt: skip

    # -- acting -------------------------------------------------------------------------------

    def sample(self, net: MLP, key: PRNGKey, obs: Array) -> tuple[Array, Array]:
        """A stochastic action ``a[A]`` at ``obs[D]`` and its log-density."""
        mean, log_std = nets.gaussian(net, obs, self.config.log_std_min, self.config.log_std_max)
        return nets.squashed_sample(key, mean, log_std, self.low, self.high)

    def _sample_batch(self, net, key, obs):
        keys = jax.random.split(key, obs.shape[0])
        return jax.vmap(self.sample, in_axes=(None, 0, 0))(net, keys, obs)

    def explore_actor(self, net: MLP, warm) -> acting.Actor:
        """The behaviour policy: uniform actions while ``warm`` (a traced bool), the stochastic
        actor ``net`` otherwise."""
        return acting.actor(self._act_fn(net, warm))

    def _act_fn(self, net, warm):
        """An actor step: uniform actions while ``warm``, the stochastic actor otherwise."""
        low = jnp.asarray(self.low, jnp.float32)
        high = jnp.asarray(self.high, jnp.float32)

        def act(astate, key, obs, task_state):
            k_rand, k_pi = jax.random.split(key)
            a = jax.random.uniform(k_rand, low.shape, jnp.float32, minval=low, maxval=high)
            if net is not None:
                a = jnp.where(warm, a, self.sample(net, k_pi, obs)[0])
            return a, astate, ()

        return act

    # -- learning -----------------------------------------------------------------------------

    def update(self, state: SACState, batch: Transition) -> tuple[SACState, dict]:
        """One gradient step on ``batch`` (leading axis N): critics, then the actor against
        the updated critics, then the temperature; the targets follow by Polyak averaging."""
        cfg = self.config
        lo, hi = self.low, self.high
        k_next, k_pi, key = jax.random.split(state.key, 3)
        alpha = jnp.exp(state.log_alpha)

        next_a, next_logp = self._sample_batch(state.actor, k_next, batch.next_obs)
        next_q = jnp.min(nets.twin_q(state.target_critic, batch.next_obs, next_a, lo, hi), 0)
        target = critic_target(batch.reward, batch.terminated, next_q, next_logp, alpha,
                               cfg.discount)  # fmt: skip
        target = jax.lax.stop_gradient(target)

        def critic_loss(critic):
            q = nets.twin_q(critic, batch.obs, batch.action, lo, hi)
            return 0.5 * jnp.mean(jnp.sum((q - target) ** 2, axis=0)), q

        (c_loss, q), grads = jax.value_and_grad(critic_loss, has_aux=True)(state.critic)
        upd, critic_opt = self.critic_tx.update(grads, state.critic_opt, state.critic)
        critic = optax.apply_updates(state.critic, upd)

        def actor_loss(net):
            a, logp = self._sample_batch(net, k_pi, batch.obs)
            q_pi = jnp.min(nets.twin_q(critic, batch.obs, a, lo, hi), axis=0)
            penalty = self.actor_penalty(state, net, batch.obs, q_pi)
            return jnp.mean(alpha * logp - q_pi) + penalty, logp

        (a_loss, logp), grads = jax.value_and_grad(actor_loss, has_aux=True)(state.actor)
        upd, actor_opt = self.actor_tx.update(grads, state.actor_opt, state.actor)
        actor = optax.apply_updates(state.actor, upd)

        gap = jax.lax.stop_gradient(jnp.mean(logp) + self.target_entropy)
        g_alpha = -gap  # d/d log_alpha of -log_alpha * (E[log pi] + target_entropy)
        upd, alpha_opt = self.alpha_tx.update(g_alpha, state.alpha_opt, state.log_alpha)
        log_alpha = optax.apply_updates(state.log_alpha, upd)

        target_critic = optax.incremental_update(critic, state.target_critic, cfg.tau)
        new = state._replace(
            actor=actor,
            critic=critic,
            target_critic=target_critic,
            log_alpha=log_alpha,
            actor_opt=actor_opt,
            critic_opt=critic_opt,
            alpha_opt=alpha_opt,
            key=key,
            updates=state.updates + 1,
        )
        metrics = {
            "critic_loss": c_loss,
            "actor_loss": a_loss,
            "alpha": alpha,
            "entropy": -jnp.mean(logp),
            "q": jnp.mean(q),
        }
        return new, metrics

    def actor_penalty(self, state: SACState, net: MLP, obs: Array, q_pi: Array) -> Array:
        """A term added to the actor's loss at ``obs[N, D]`` (``state``: the state before the
        update; ``q_pi[N]``: the critic's value of the actor's sampled actions); zero here.
        The hook of a learner that keeps the actor near a prior policy (fine-tuning an
        imitated one: ``algos.finetune``)."""
        return jnp.zeros((), jnp.float32)

    def updates(self, state: SACState, sample, n: int) -> tuple[SACState, dict]:
        """``n`` updates (a ``lax.scan``), each on the minibatch ``sample(key)`` (a
        ``Transition`` with a leading axis); metrics are their means. The hook for a learner
        that draws its own minibatches (MBPO mixes real and model data)."""

        def one(state, _):
            k_batch, key = jax.random.split(state.key)
            return self.update(state._replace(key=key), sample(k_batch))

        state, metrics = jax.lax.scan(one, state, None, length=n)
        return state, jax.tree.map(jnp.mean, metrics)

    def _update_many(self, state: SACState) -> tuple[SACState, dict]:
        """``updates_per_env_step`` updates, each on a minibatch drawn from the buffer;
        metrics are their means."""
        sample = lambda k: sample_transitions(state.buffer, k, self.config.batch_size)  # noqa: E731
        return self.updates(state, sample, self.config.updates_per_env_step)

    def _train_chunk(self, state: SACState, envs: acting.EnvsState):
        cfg = self.config
        start = max(cfg.warmup_steps, 1)

        def step(carry, _):
            state, envs = carry
            warm = state.env_steps < cfg.warmup_steps
            actor = acting.actor(self._act_fn(state.actor, warm))
            envs, trs, _ = acting.run_steps(self.task, actor, envs, 1)
            trs = jax.tree.map(lambda x: x[0], trs)  # [B, ...]
            state = state._replace(
                buffer=buffer_add(state.buffer, trs), env_steps=state.env_steps + cfg.n_envs
            )
            learn = state.env_steps >= start
            state, metrics = learn_if(learn, self._update_many, state)
            return (state, envs), (metrics, learn, jnp.mean(trs.reward))

        (state, envs), (metrics, learned, reward) = jax.lax.scan(
            step, (state, envs), None, length=cfg.chunk_steps
        )
        n = jnp.maximum(jnp.sum(learned), 1)
        out = {k: jnp.sum(jnp.where(learned, v, 0.0)) / n for k, v in metrics.items()}
        out.update(reward=jnp.mean(reward), env_steps=state.env_steps, updates=state.updates)
        return state, envs, out

    # -- a Python-stepped environment ----------------------------------------------------------

    def _gym_act(self, net: MLP, key: PRNGKey, step: Array, obs: Array, warm: Array) -> Array:
        """The behaviour policy's action at ``obs`` for env step ``step`` (its key folded in)."""
        return self._act_fn(net, warm)((), jax.random.fold_in(key, step), obs, None)[0]

    def _gym_learn(self, state: SACState, tr: Transition):
        """One transition (no leading axis) into the buffer, then the updates once the warm-up
        is in: ``(state, metrics, learned)``, the metrics zeros when it is not."""
        state = add_transition(state, tr)
        learn = state.env_steps >= max(self.config.warmup_steps, 1)
        state, metrics = learn_if(learn, self._update_many, state)
        return state, metrics, learn

    def stepper(self, env, state: SACState) -> acting.GymStepper:
        """The training loop's hold on the Python-stepped ``env``: :func:`mbrax.acting.gym_stepper`
        (a new episode, the one after the buffer's newest)."""
        return acting.gym_stepper(env, state.key, int(state.env_steps), next_episode(state.buffer))

    def gym_chunk(self, state: SACState, stepper: acting.GymStepper):
        """``chunk_steps`` steps of the Python-stepped environment held by ``stepper``
        (:meth:`stepper`), each one jitted act, the environment's step in Python, and one
        jitted call that adds the transition to the buffer and runs the updates: what
        :meth:`train_chunk` is on a pure-JAX task, with its metrics. Returns
        ``(state, metrics)``; ``state`` itself stays valid."""
        cfg = self.config
        warmup = cfg.warmup_steps

        def act(s, i, obs):
            return self.gym_act(s.actor, stepper.key, np.int32(i), obs, np.bool_(i < warmup))

        n = int(state.env_steps)
        state, out = acting.run_gym_steps(state, stepper, cfg.chunk_steps, n, act, self.gym_learn)
        stepper.at = n + cfg.chunk_steps
        out.update(env_steps=state.env_steps, updates=state.updates)
        return state, out


def learn_if(pred: Array, update, state):
    """``update(state) -> (state, metrics)`` where the traced ``pred`` holds, else ``state`` as
    it is and metrics of zeros of the same shapes (one ``lax.cond``)."""
    shapes = jax.eval_shape(update, state)[1]
    zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
    return jax.lax.cond(pred, update, lambda s: (s, zeros), state)


def add_transition(state: SACState, tr: Transition) -> SACState:
    """``state`` with one transition (no leading axis, as a Python-stepped env gives it) added
    to its buffer and its env steps counted."""
    batch = jax.tree.map(lambda x: jnp.asarray(x)[None], tr)
    return state._replace(buffer=buffer_add(state.buffer, batch), env_steps=state.env_steps + 1)


def deterministic_actor(net: MLP, task: Task) -> acting.Actor:
    """The mean actor ``c + s tanh(mean(obs))`` as an :class:`mbrax.acting.Actor`."""
    a_dim = task.spec.act_dim

    def act(astate, key, obs, task_state):
        mean = net(obs)[:a_dim]
        return nets.squashed_mode(mean, task.spec.act_low, task.spec.act_high), astate, ()

    return acting.actor(act)


@functools.partial(jax.jit, static_argnames=("task", "episodes"))
def _evaluate(net: MLP, task: Task, key: PRNGKey, episodes: int) -> Array:
    keys = jax.random.split(key, episodes)
    eps = jax.vmap(lambda k: acting.episode(task, deterministic_actor(net, task), k))(keys)
    return eps.ret


@jax.jit
def _mean_action(net: MLP, obs: Array, low: Array, high: Array) -> Array:
    return nets.squashed_mode(net(obs)[: low.shape[0]], low, high)


def gym_evaluate(net: MLP, env, key: PRNGKey, episodes: int) -> np.ndarray:
    """Returns ``[episodes]`` (numpy) of the deterministic actor ``net`` on the Python-stepped
    ``env`` (:func:`mbrax.acting.gym_episode`, episode ``i`` seeded from
    ``jax.random.split(key, episodes)[i]``, so the same key starts the same episodes)."""
    low = np.asarray(env.spec.act_low, np.float32)
    high = np.asarray(env.spec.act_high, np.float32)

    def act(astate, k, obs):
        return _mean_action(net, obs, low, high), astate

    rets = []
    for i, k in enumerate(jax.random.split(key, int(episodes))):
        trs, _ = acting.gym_episode(env, act, (), k, episode_id=i)
        rets.append(float(np.sum(trs.reward, dtype=np.float64)))
    return np.asarray(rets)


def evaluate(state: SACState, task: Task, key: PRNGKey, episodes: int) -> Array:
    """Returns ``[episodes]`` of the deterministic actor: episode ``i`` is
    ``acting.episode(task, actor, jax.random.split(key, episodes)[i])``, so another actor run
    with the same keys starts from the same states. On a Python-stepped task (Gymnasium, DMC)
    :func:`gym_evaluate`: give it an instance of its own, not the training environment."""
    if not isinstance(task, Task):
        return gym_evaluate(state.actor, task, key, episodes)
    return _evaluate(state.actor, task, key, int(episodes))


__all__ = ["SAC", "SACConfig", "SACState", "add_transition", "critic_target",
           "deterministic_actor", "evaluate", "gym_evaluate", "learn_if"]  # fmt: skip
