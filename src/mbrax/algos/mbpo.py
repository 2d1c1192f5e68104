"""MBPO (Janner et al. 2019, "When to trust your model: model-based policy optimization") on a
pure-JAX or a Gymnasium task: SAC trained mostly on short branched rollouts of a probabilistic
ensemble.

One iteration (:meth:`MBPO.iterate`) is ``model_train_freq`` (F) env steps. Before them, once
the ``init_steps`` random steps are in the real buffer and then every F steps, the ensemble is
refitted (warm-started, :func:`mbrax.models.fit.fit`) on all real data and
``rollout_batch_size`` (M) rollouts of length k are branched from real states drawn from the
real buffer (:meth:`MBPO.rollout`, one jitted ``lax.scan`` over ``max_length`` steps with the
steps past k masked, so a new k never recompiles). Every step draws a random elite member per
rollout (TS1), samples its aleatoric noise and acts with SAC's stochastic policy; a rollout
stops after a predicted termination (the task's ``terminated`` on the predicted observation, or
the learned head), its later steps masked. The valid transitions go into the model buffer, a
fixed-capacity ring sampled over its newest ``model_retain_epochs`` epochs of rollouts at the
current k. The F env steps are one jitted program (:meth:`MBPO.train_chunk`): each step of the
one environment (:func:`mbrax.acting.run_steps`) goes into the real buffer and is followed by G
SAC updates (:meth:`mbrax.policies.sac.SAC.updates`) on minibatches of ``n_real`` real and
``batch_size - n_real`` model transitions. k follows the schedule linear in the epoch
(``MBPOConfig.rollout_length``), epochs counted from the first fit.

On a Gymnasium or DMC task (``tasks.make_gym_task``: stepped in Python, its registry's JAX reward
and termination scoring the rollouts) the F env steps are :meth:`MBPO.gym_chunk` instead: per
step one jitted act, the environment's step in Python and one jitted call adding the transition
(``terminated``/``truncated`` as the environment reports them, a time limit not a termination)
to the real buffer and running the G updates; the refits and rollouts are unchanged, and the
evaluation runs in an environment instance of its own (``eval_task``). ``MBPOState.envs`` is
then None: the environment cannot be checkpointed, so a resumed run starts a new episode.

With ``act="plan"`` MBPO acts by MPC through its own ensemble instead of its actor, the SAC
actor proposing a share of the planner's population and the critic closing its returns
(:mod:`mbrax.algos.mbpo_plan`); the chunk's ``policy_plans`` is the policy's mean share of the
plans. Everything that changes is :class:`MBPOState`, one pytree value (checkpointed by key
path); with a planner, the environment's actor state is the planner's warm start.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mbrax import acting
from mbrax.algos.mbpo_config import PRESETS, MBPOConfig
from mbrax.algos.mbpo_plan import PlanActing
from mbrax.data.buffer import (
    ReplayBuffer,
    buffer_add,
    buffer_init,
    next_episode,
    sample_transitions,
)
from mbrax.models.build import build_model
from mbrax.models.ensemble import EnsembleParams
from mbrax.models.fit import FitResult, fit
from mbrax.policies.sac import SAC, SACState, add_transition, evaluate, gym_evaluate, learn_if
from mbrax.tasks.base import Task
from mbrax.types import Array, PRNGKey, Transition


class MBPOState(NamedTuple):
    """Everything MBPO changes, as one pytree (checkpointed by key path)."""

    sac: SACState  # actor, critics, optimisers, the real buffer, env_steps, updates
    params: EnsembleParams  # the ensemble (normalisers inside)
    elites: Array  # [K] int32: the members rollouts draw from
    model_buffer: ReplayBuffer  # branched rollouts (episode: the rollout's id)
    envs: acting.EnvsState | None  # the one environment between chunks (None: Python-stepped)
    key: PRNGKey
    refits: Array  # int32 []: model fits so far (each followed by a batch of rollouts)
    rollout_length: Array  # int32 []: k of the last batch of rollouts (0 before any)
    model_loss: Array  # float32 []: the last fit's holdout error of the elites (NaN before)


class Rollouts(NamedTuple):
    """A batch of branched rollouts: ``transitions`` fields ``[T, M, ...]`` (T = max_length),
    ``valid[T, M]``: step t < k and no predicted termination before it."""

    transitions: Transition
    valid: Array


def add_masked(buf: ReplayBuffer, batch: Transition, valid: Array) -> ReplayBuffer:
    """Append the ``valid`` transitions of ``batch`` (leading axis N, in order) to the ring;
    the others are dropped. Static shapes: N need not be the number kept."""
    c = buf.capacity
    rank = jnp.cumsum(valid.astype(jnp.int32)) - 1
    idx = jnp.where(valid, (buf.ptr + rank) % c, c)  # c: out of bounds, dropped
    data = jax.tree.map(lambda d, b: d.at[idx].set(b.astype(d.dtype), mode="drop"), buf.data,
                        batch)  # fmt: skip
    n = jnp.sum(valid).astype(jnp.int32)
    return ReplayBuffer(data, jnp.minimum(buf.size + n, c).astype(jnp.int32),
                        ((buf.ptr + n) % c).astype(jnp.int32))  # fmt: skip


def sample_newest(buf: ReplayBuffer, key: PRNGKey, n: int, window: Array) -> Transition:
    """``n`` transitions drawn uniformly from the newest ``min(window, size)`` entries."""
    keep = jnp.maximum(jnp.minimum(window, buf.size), 1)
    back = jax.random.randint(key, (n,), 0, keep)
    idx = (buf.ptr - 1 - back) % buf.capacity
    return jax.tree.map(lambda x: x[idx], buf.data)


class MBPO:
    """MBPO on one task with one config: pure functions of :class:`MBPOState`. A Python-stepped
    ``task`` (Gymnasium, DMC) is evaluated in ``eval_task``, by default a new instance of the
    same id (``make_gym_task(task.spec.name)``); pass one when the task was built with options."""

    def __init__(self, task, config: MBPOConfig | None = None, *, eval_task=None):
        self.task = task
        self.config = cfg = MBPOConfig() if config is None else config
        # a Gymnasium or DMC task: stepped in Python, its registered JAX reward and termination
        # score the branched rollouts; evaluated in an instance of its own
        self.python_stepped = not isinstance(task, Task)
        self.eval_task = None
        if self.python_stepped:
            if getattr(task, "reward", None) is None or getattr(task, "terminated", None) is None:
                raise ValueError(f"MBPO on {task.spec.name} needs its JAX reward and termination")
            if task.spec.num_actions is not None:
                raise ValueError(f"MBPO needs continuous actions; {task.spec.name} has "
                                 f"{task.spec.num_actions} discrete ones")  # fmt: skip
            if cfg.act == "plan":
                raise ValueError("act plan needs a built-in pure-JAX task; "
                                 f"{task.spec.name} is stepped in Python")  # fmt: skip
            if eval_task is None:
                from mbrax.tasks import make_gym_task

                eval_task = make_gym_task(task.spec.name)
            self.eval_task = eval_task
        self._stepper = None
        self.sac = SAC(task, cfg.sac)
        self.model, _ = build_model(task, "ensemble", cfg.ensemble, jax.random.PRNGKey(0))
        self.n_elites = (cfg.ensemble.members if cfg.fitting.elites is None
                         else min(cfg.fitting.elites, cfg.ensemble.members))  # fmt: skip
        self.plan = PlanActing(self) if cfg.act == "plan" else None
        self.rollout = jax.jit(self._rollout)
        self.train_chunk = jax.jit(self._train_chunk)
        self.gym_learn = jax.jit(self._gym_learn, donate_argnums=0)

    # -- state --------------------------------------------------------------------------------

    def init(self, key: PRNGKey) -> MBPOState:
        """A fresh state: new networks and ensemble, empty buffers, a reset environment."""
        cfg, spec = self.config, self.task.spec
        k_sac, k_model, k_envs, key = jax.random.split(key, 4)
        sac = self.sac.init(k_sac)
        if self.python_stepped:  # the environment lives outside the state (gym_chunk)
            envs = None
        else:
            envs = self.sac.envs_init(k_envs) if self.plan is None else self.plan.envs_init(k_envs)
        return MBPOState(
            sac=sac,
            params=self.model.init(k_model),
            elites=jnp.arange(self.n_elites, dtype=jnp.int32),
            model_buffer=buffer_init(cfg.model_capacity, spec.obs_dim, spec.act_dim),
            envs=envs,
            key=key,
            refits=jnp.zeros((), jnp.int32),
            rollout_length=jnp.zeros((), jnp.int32),
            model_loss=jnp.full((), jnp.nan, jnp.float32),
        )

    def epoch(self, env_steps: int) -> int:
        """The schedule's epoch at ``env_steps``: whole epochs since the first fit."""
        return max(env_steps - self.config.init_steps, 0) // self.config.epoch_length

    # -- model --------------------------------------------------------------------------------

    def fit_model(self, state: MBPOState) -> tuple[MBPOState, FitResult]:
        """Refit the ensemble, warm-started, on every real transition; new elites."""
        key, k_fit = jax.random.split(state.key)
        params, res = fit(self.model, state.params, state.sac.buffer, k_fit, self.config.fitting)
        elites = jnp.asarray(np.sort(np.asarray(res.elites)), jnp.int32)
        state = state._replace(params=params, elites=elites, key=key, refits=state.refits + 1,
                               model_loss=jnp.float32(res.elite_mse))  # fmt: skip
        return state, res

    def branch(self, params, elites, actor, key: PRNGKey, start: Array, k: Array) -> Rollouts:
        """``M = start.shape[0]`` rollouts of at most ``k`` steps from ``start[M, D]``: a random
        elite per rollout and step, its noise sampled, SAC's stochastic actions."""
        cfg, task, model = self.config, self.task, self.model
        sub = jax.tree.map(lambda x: x[elites], params)  # [K, ...]
        m = start.shape[0]

        def step(carry, t):
            obs, alive, key = carry
            key, k_act, k_member, k_noise = jax.random.split(key, 4)
            acts, _ = jax.vmap(self.sac.sample, in_axes=(None, 0, 0))(
                actor, jax.random.split(k_act, m), obs
            )
            noise = jax.random.split(k_noise, m)
            pred = jax.vmap(lambda p: jax.vmap(lambda o, a, kk: model.predict(p, o, a, key=kk))(
                obs, acts, noise))(sub)  # fmt: skip  # fields [K, M, ...]
            which = jax.random.randint(k_member, (m,), 0, elites.shape[0])
            pick = lambda x: x[which, jnp.arange(m)]  # noqa: E731
            nxt = pick(pred.mean)
            if model.has_reward:
                reward = pick(pred.reward)
            else:
                reward = jax.vmap(task.reward)(obs, acts, nxt)
            if cfg.termination == "model":
                term = pick(pred.term_logit) > 0
            else:
                term = jax.vmap(task.terminated)(nxt)
            valid = alive & (t < k)
            tr = Transition(obs, acts, reward, nxt, term, jnp.zeros((m,), bool),
                            jnp.zeros((m,), jnp.int32))  # fmt: skip
            return (nxt, valid & ~term, key), (tr, valid)

        carry = (start, jnp.ones((m,), bool), key)
        _, (trs, valid) = jax.lax.scan(step, carry, jnp.arange(cfg.max_length))
        return Rollouts(trs, valid)

    def _rollout(self, state: MBPOState, k: Array) -> tuple[MBPOState, Rollouts]:
        """M rollouts of length ``k`` from real start states into the model buffer."""
        cfg = self.config
        key, k_start, k_branch = jax.random.split(state.key, 3)
        start = sample_transitions(state.sac.buffer, k_start, cfg.rollout_batch_size).obs
        out = self.branch(state.params, state.elites, state.sac.actor, k_branch, start, k)
        m = cfg.rollout_batch_size
        # the rollout's id: the b-th of the batch after fit number `refits` (counted from 1)
        ids = (state.refits - 1) * m + jnp.arange(m, dtype=jnp.int32)
        trs = out.transitions._replace(episode=jnp.broadcast_to(ids, out.valid.shape))
        flat = jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), trs)  # time-major
        buf = add_masked(state.model_buffer, flat, out.valid.reshape(-1))
        state = state._replace(model_buffer=buf, key=key, rollout_length=k.astype(jnp.int32))
        return state, out

    # -- policy -------------------------------------------------------------------------------

    def sample_batch(self, state: MBPOState, key: PRNGKey) -> Transition:
        """A SAC minibatch: ``n_real`` real transitions first, then model transitions from the
        newest retained window of the model buffer."""
        cfg = self.config
        k_real, k_model = jax.random.split(key)
        real = sample_transitions(state.sac.buffer, k_real, cfg.n_real)
        window = cfg.model_retain_epochs * cfg.rollouts_per_epoch * state.rollout_length
        fake = sample_newest(state.model_buffer, k_model, cfg.sac.batch_size - cfg.n_real,
                             window)  # fmt: skip
        return jax.tree.map(lambda a, b: jnp.concatenate([a, b.astype(a.dtype)]), real, fake)

    def _learn_when_ready(self, state: MBPOState):
        """The G SAC updates, once there are model rollouts to learn from (zeros for metrics
        before): ``(state, metrics, learned)``. Traced inside the compiled step of either path."""
        cfg, sac = self.config, self.sac

        def learn(state):
            sample = lambda k: self.sample_batch(state, k)  # noqa: E731
            s, metrics = sac.updates(state.sac, sample, cfg.updates_per_step)
            return state._replace(sac=s), metrics

        on = state.model_buffer.size > 0
        state, metrics = learn_if(on, learn, state)
        return state, metrics, on

    def _train_chunk(self, state: MBPOState) -> tuple[MBPOState, dict]:
        cfg, sac = self.config, self.sac

        def step(state, _):
            s = state.sac
            warm = s.env_steps < cfg.init_steps
            if self.plan is None:
                actor = sac.explore_actor(s.actor, warm)
            else:
                actor = self.plan.actor(state, warm)
            envs, trs, share = acting.run_steps(self.task, actor, state.envs, 1)
            trs = jax.tree.map(lambda x: x[0], trs)  # [1, ...]: the one environment
            share = jnp.nan if self.plan is None else share[0, 0]
            s = s._replace(buffer=buffer_add(s.buffer, trs), env_steps=s.env_steps + 1)
            state = state._replace(sac=s, envs=envs)
            state, metrics, on = self._learn_when_ready(state)
            return state, (metrics, on, jnp.mean(trs.reward), share, ~warm)

        state, (metrics, learned, reward, share, planned) = jax.lax.scan(
            step, state, None, length=cfg.model_train_freq)  # fmt: skip
        n = jnp.maximum(jnp.sum(learned), 1)
        out = {k: jnp.sum(jnp.where(learned, v, 0.0)) / n for k, v in metrics.items()}
        n_planned = jnp.sum(planned)
        counted = (self.plan is not None and self.plan.n_policy > 0) & (n_planned > 0)
        plans = jnp.sum(jnp.where(planned, share, 0.0)) / jnp.maximum(n_planned, 1)
        out.update(reward=jnp.mean(reward), env_steps=state.sac.env_steps,
                   updates=state.sac.updates, learned=jnp.sum(learned),
                   policy_plans=jnp.where(counted, plans, jnp.nan))  # fmt: skip
        return state, out

    # -- a Python-stepped environment ----------------------------------------------------------

    def _gym_learn(self, state: MBPOState, tr: Transition):
        """One real transition (no leading axis) into the real buffer, then the G updates once
        there are model rollouts: ``(state, metrics, learned)``."""
        return self._learn_when_ready(state._replace(sac=add_transition(state.sac, tr)))

    def gym_chunk(self, state: MBPOState) -> tuple[MBPOState, dict]:
        """F steps of the Python-stepped environment: per step one jitted act (random until
        ``init_steps``, then SAC's stochastic actor), the environment's step in Python and one
        jitted call adding the transition to the real buffer and running the G updates; the
        metrics of :meth:`train_chunk`. The environment is held on this object between calls
        (:func:`mbrax.acting.gym_stepper`): a state that does not continue its last
        chunk (a resumed run) starts a new episode."""
        cfg, sac = self.config, self.sac
        n = int(state.sac.env_steps)
        if self._stepper is None or self._stepper.at != n:
            self._stepper = acting.gym_stepper(
                self.task, state.key, n, next_episode(state.sac.buffer)
            )
        stepper, init = self._stepper, cfg.init_steps

        def act(st, i, obs):
            return sac.gym_act(st.sac.actor, stepper.key, np.int32(i), obs, np.bool_(i < init))

        state, out = acting.run_gym_steps(
            state, stepper, cfg.model_train_freq, n, act, self.gym_learn
        )
        stepper.at = n + cfg.model_train_freq
        out.update(env_steps=state.sac.env_steps, updates=state.sac.updates,
                   policy_plans=np.nan)  # fmt: skip
        return state, out

    # -- the loop -----------------------------------------------------------------------------

    def iterate(self, state: MBPOState) -> tuple[MBPOState, dict]:
        """F env steps: first the refit and the rollouts when they are due (at ``init_steps``
        and every F steps after), then the chunk. Metrics: the chunk's means and the fit's."""
        cfg = self.config
        steps = int(state.sac.env_steps)
        fit_info = {}
        if steps >= cfg.init_steps and (steps - cfg.init_steps) % cfg.model_train_freq == 0:
            state, res = self.fit_model(state)
            k = cfg.rollout_length(self.epoch(steps))
            state, _ = self.rollout(state, jnp.int32(k))
            fit_info = {"fit_epochs": res.epochs, "model_loss": res.elite_mse}
        chunk = self.gym_chunk if self.python_stepped else self.train_chunk
        state, metrics = chunk(state)
        return state, {**jax.device_get(metrics), **fit_info}

    def evaluate(self, state: MBPOState, key: PRNGKey, episodes: int) -> Array:
        """Returns ``[episodes]`` of the deterministic (mean) policy, or with ``act="plan"`` of
        MPC through the state's ensemble (the agent as it acts)."""
        if self.plan is not None:
            return self.plan.evaluate(state, key, int(episodes))
        if self.python_stepped:  # an environment of its own, not the training one mid-episode
            return gym_evaluate(state.sac.actor, self.eval_task, key, episodes)
        return evaluate(state.sac, self.task, key, episodes)


__all__ = ["MBPO", "PRESETS", "MBPOConfig", "MBPOState", "Rollouts", "add_masked",
           "sample_newest"]  # fmt: skip
