"""MPQ(lambda) (Bhardwaj, Choudhury and Boots, ICLR 2021, "Blending MPC & Value Function
Approximation for Efficient Reinforcement Learning") on a pure-JAX task.

MPPI plans through the learned ensemble (or the true dynamics, ``model='oracle'``) and ranks its
samples by the blended estimate of :mod:`mbrax.mpq_objective`: the H-step model estimates of
every length, each closed by the learned Q, weighted as TD(lambda)'s forward view. lambda
follows the paper's decay, ``lambda_t = lambda_0 / (1 + kappa sqrt(t))`` over the MPC episodes
``t`` (floored at ``lam_min``): early on the model carries the estimate, later the value.

The Q function (twin critics, the smaller one used) learns from the real transitions only, by
fitted Q iteration on targets the planner computes. The target of a transition ``(s, a, r,
s')`` is ``r + gamma (1 - terminated) V(s')`` with ``V(s')`` MPPI's soft value at ``s'``, the
free energy ``beta log mean_k exp(Q^lambda(s', a^k) / beta)`` of ``target_samples`` samples
``a^k`` drawn around the warm start MPPI had at ``s'`` (kept beside the transition), scored by
the current lambda's blend through ``target_members`` random elites (the true dynamics for the
oracle); ``beta`` is MPPI's temperature. After every episode, ``q_rounds`` rounds each draw
``q_targets`` transitions from the whole buffer, compute their targets under the critics of the
round's start (the target network of the round), and take ``q_updates`` Adam steps on them.

The loop (:meth:`MPQ.iterate`): the seed episodes of uniformly random actions, then repeat: fit
the ensemble on all the data (warm-started), the Q rounds, one MPC episode (one compiled
``lax.scan``), its transitions and warm starts into the buffer. Everything that changes is
:class:`MPQState`, one pytree value; model and critic params, lambda and the keys are arguments
of the compiled functions, so nothing recompiles after the first episode.

MPC with a policy (``MPQConfig.policy_share``, :mod:`mbrax.policy_prior`): ``M =
round(policy_share * population)`` of MPPI's candidates in every iteration follow a student
behaviour-cloned on the actions executed in the planned episodes (refitted before every MPC
episode), under Gaussian noise, closed loop through the model's mean (the true dynamics for the
oracle); MPPI samples ``M`` fewer, so the population is the same. ``policy_plans`` is the mean
over the episode's steps of MPPI's weight on the policy's candidates in its last iteration (its
plan is a weighted mean, never one candidate), MPPI's ``PlanInfo.policy_weight``.
The student's params are an argument of the compiled episode like the critics'.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mbrax import acting
from mbrax import policy_prior as prior
from mbrax.algos.mpq_config import MPQConfig
from mbrax.data.buffer import ReplayBuffer, buffer_add, buffer_grow, buffer_init
from mbrax.models.build import build_model
from mbrax.models.fit import fit
from mbrax.models.nn import MLP
from mbrax.mpq_objective import blended_model_objective, blended_oracle_objective, soft_value
from mbrax.planners.config import build_planner
from mbrax.policies import networks as nets
from mbrax.tasks.base import Task
from mbrax.types import Array, PRNGKey, PyTree, Transition


class MPQState(NamedTuple):
    """Everything an MPQ run carries from one episode to the next (checkpointed by key path)."""

    params: PyTree  # the ensemble's, member axis first (unused by the oracle)
    elites: Array  # [K] int32: the members the planner propagates
    critic: MLP  # twin critics, a leading axis of 2 on every leaf
    critic_opt: optax.OptState
    buffer: ReplayBuffer  # the real transitions
    plans: Array  # [C, H, A]: MPPI's warm start at each transition's next_obs
    key: PRNGKey
    episode: Array  # int32 []: episodes done
    updates: Array  # int32 []: Q gradient steps done
    policy: PyTree = None  # the planner's policy (policy_prior.PolicyPrior), None without one


def lam_schedule(lam0: float, decay: float, t: int, lam_min: float = 0.0) -> float:
    """The paper's lambda after ``t`` MPC episodes: ``max(lam_min, lam0 / (1 + decay sqrt t))``."""
    return max(lam_min, lam0 / (1.0 + decay * math.sqrt(max(t, 0))))


class MPQ:
    """An MPQ(lambda) run on one pure-JAX task. Methods are the loop's steps; the state is
    ``self.state`` (an :class:`MPQState`), :meth:`iterate` the loop as a function of it."""

    def __init__(self, task: Task, cfg: MPQConfig | None = None, *, seed: int = 0):
        if not isinstance(task, Task):
            raise ValueError(f"MPQ runs on the built-in pure-JAX tasks; '{task.spec.name}' is a "
                             "Gymnasium task")  # fmt: skip
        cfg = MPQConfig() if cfg is None else cfg
        self.task, self.cfg = task, cfg
        if cfg.model == "oracle" and task.state_from_obs is None:
            raise ValueError(f"model oracle needs a task whose observation gives its state; "
                             f"'{task.spec.name}' has none")  # fmt: skip
        self.spec = spec = task.spec
        self.n_policy = prior.policy_count(cfg.policy_share, cfg.planner.population)
        # with a policy, MPPI samples n_policy fewer (the same population in all)
        self.planner_cfg = prior.sampled_planner(cfg.planner, cfg.policy_share)
        self.planner = build_planner(self.planner_cfg, spec)
        self.low, self.high = spec.act_low, spec.act_high
        self.critic_tx = optax.adam(cfg.q_lr)
        key, k_model, k_critic = jax.random.split(jax.random.PRNGKey(seed), 3)
        self.model, params = build_model(task, "ensemble", cfg.ensemble, k_model)
        critic = self.new_critic(k_critic)
        capacity = cfg.episodes * spec.episode_len
        h, a = cfg.planner.horizon, spec.act_dim
        self.state = MPQState(
            params=params,
            elites=jnp.arange(cfg.members_used, dtype=jnp.int32),
            critic=critic,
            critic_opt=self.critic_tx.init(critic),
            buffer=buffer_init(capacity, spec.obs_dim, a),
            plans=jnp.zeros((capacity, h, a), jnp.float32),
            key=key,
            episode=jnp.zeros((), jnp.int32),
            updates=jnp.zeros((), jnp.int32),
            policy=prior.prior_init(jax.random.fold_in(jax.random.PRNGKey(seed), 11), spec,
                                    cfg.policy_hidden) if self.n_policy else None,
        )  # fmt: skip
        self._compiled: dict[str, Callable] = {}
        self.update_many = jax.jit(self._update_many)

    def new_critic(self, key: PRNGKey) -> MLP:
        """Fresh twin critics for this task and config."""
        spec = self.spec
        return nets.twin_critic_init(key, spec.obs_dim, spec.act_dim, self.cfg.q_hidden, "relu")

    # -- the blended objective ----------------------------------------------------------------

    def q_value(self, critic: MLP, obs: Array, action: Array) -> Array:
        """``Q(s, a)``: the smaller of the twin critics at one ``obs[D]``, ``action[A]``."""
        return jnp.min(nets.twin_q(critic, obs[None], action[None], self.low, self.high))

    def objective(self, params, members, critic, lam, obs, x=None, *, particles=None,
                  method=None):  # fmt: skip
        """MPPI's objective at ``obs`` (true state ``x`` for the oracle): ``Q^lambda`` of each
        candidate through the model's ``members`` (or the true dynamics) and ``critic``."""
        task, cfg = self.task, self.cfg
        kw = dict(q_fn=self.q_value, q_params=critic, lam=lam, reward_fn=task.reward,
                  terminated_fn=task.terminated, discount=cfg.discount)  # fmt: skip
        if cfg.model == "oracle":
            return blended_oracle_objective(task.dynamics, task.observe, x, **kw)
        return blended_model_objective(self.model, params, obs, members=members,
                                       method=method or cfg.propagation,
                                       particles=particles or cfg.n_particles, **kw)  # fmt: skip

    def soft_target_value(self, params, members, critic, lam, key, next_obs, warm) -> Array:
        """``V(s')``: the free energy of ``target_samples`` MPPI samples around the warm start
        ``warm[H, A]`` at ``next_obs``, scored by ``Q^lambda`` with ``critic``."""
        cfg, pc = self.cfg, self.cfg.planner
        k_noise, k_obj = jax.random.split(key)
        lo, hi = jnp.asarray(self.low), jnp.asarray(self.high)
        noise = jax.random.normal(k_noise, (cfg.target_samples, *warm.shape), jnp.float32)
        samples = jnp.clip(warm + pc.noise_std * noise, lo, hi)
        x = self.task.state_from_obs(next_obs) if cfg.model == "oracle" else None
        objective = self.objective(params, members, critic, lam, next_obs, x,
                                   particles=members.shape[0], method="tsinf")  # fmt: skip
        scores, _ = objective(k_obj, samples)
        return soft_value(scores, pc.temperature)

    # -- Q learning ---------------------------------------------------------------------------

    def targets(self, critic, buffer, plans, params, elites, lam, key):
        """``q_targets`` transitions drawn from the real buffer and their targets
        ``r + gamma (1 - terminated) V(s')`` under ``critic`` (:meth:`soft_target_value`)."""
        cfg = self.cfg
        k_idx, k_mem, k_tgt = jax.random.split(key, 3)
        idx = jax.random.randint(k_idx, (cfg.q_targets,), 0, jnp.maximum(buffer.size, 1))
        batch: Transition = jax.tree.map(lambda x: x[idx], buffer.data)
        members = jax.random.permutation(k_mem, elites)[: cfg.target_members]
        keys = jax.random.split(k_tgt, cfg.q_targets)
        v = jax.vmap(self.soft_target_value, (None, None, None, None, 0, 0, 0))(
            params, members, critic, lam, keys, batch.next_obs, plans[idx]
        )
        return batch, batch.reward + cfg.discount * jnp.where(batch.terminated, 0.0, v)

    def q_round(self, critic, opt, data, key):
        """One round of fitted Q iteration: targets under the round's critic, then
        ``q_updates`` Adam steps on minibatches of them."""
        cfg = self.cfg
        k_tgt, k_steps = jax.random.split(key)
        batch, y = self.targets(critic, *data, k_tgt)
        y = jax.lax.stop_gradient(y)

        def step(carry, k):
            critic, opt = carry
            j = jax.random.randint(k, (cfg.q_batch,), 0, cfg.q_targets)
            obs, act, yj = batch.obs[j], batch.action[j], y[j]

            def loss_fn(c):
                q = nets.twin_q(c, obs, act, self.low, self.high)
                return 0.5 * jnp.mean(jnp.sum((q - yj) ** 2, axis=0)), q

            (loss, q), grads = jax.value_and_grad(loss_fn, has_aux=True)(critic)
            upd, opt = self.critic_tx.update(grads, opt, critic)
            return (optax.apply_updates(critic, upd), opt), (loss, jnp.mean(jnp.min(q, 0)))

        keys = jax.random.split(k_steps, cfg.q_updates)
        (critic, opt), (loss, q) = jax.lax.scan(step, (critic, opt), keys)
        return critic, opt, (loss[-1], q[-1], jnp.mean(y))

    def _update_many(self, critic, opt, buffer, plans, params, elites, lam, key):
        data = (buffer, plans, params, elites, lam)

        def one(carry, k):
            critic, opt, m = self.q_round(*carry, data, k)
            return (critic, opt), m

        keys = jax.random.split(key, self.cfg.q_rounds)
        (critic, opt), (loss, q, y) = jax.lax.scan(one, (critic, opt), keys)
        return critic, opt, {"q_loss": loss[-1], "q_mean": q[-1], "target_mean": y[-1]}

    def update_q(self, lam: float) -> dict:
        """``q_rounds`` rounds of Q learning (one compiled ``lax.scan``), the planner's
        targets; the metrics are the last round's (its last step's loss and mean Q)."""
        s = self.state
        k, key = jax.random.split(s.key)
        critic, opt, m = self.update_many(s.critic, s.critic_opt, s.buffer, s.plans, s.params,
                                          s.elites, jnp.float32(lam), k)  # fmt: skip
        steps = self.cfg.q_rounds * self.cfg.q_updates
        self.state = s._replace(critic=critic, critic_opt=opt, key=key, updates=s.updates + steps)
        return {k: float(v) for k, v in jax.device_get(m).items()}

    # -- acting -------------------------------------------------------------------------------

    def policy_candidates(self, params, members, key, obs, x, student) -> Array:
        """The student's ``[M, H, A]`` candidates from ``obs`` through the model's mean (from
        the true state ``x`` for the oracle)."""
        cfg, task = self.cfg, self.task
        shape = (self.n_policy, cfg.planner.horizon, self.spec.act_dim)
        if cfg.model == "oracle":
            return prior.oracle_candidates(task.dynamics, task.observe, x, key,
                                           prior.student_policy, student, shape,
                                           cfg.policy_noise)  # fmt: skip
        return prior.model_candidates(self.model, params, key, obs, prior.student_policy, student,
                                      shape, cfg.policy_noise, members=members)  # fmt: skip

    def actor(self, params, elites, critic, lam, random_actions: bool,
              policy=None) -> acting.Actor:  # fmt: skip
        """The acting policy: uniform random actions, or MPPI on the blended objective (with a
        ``policy``, its candidates in the population). Its extras are the warm start MPPI holds
        for the next observation ``[H, A]`` and the policy's weight in the plan (NaN without)."""
        planner, spec = self.planner, self.spec
        nan = jnp.full((), jnp.nan, jnp.float32)
        if random_actions:
            rand = acting.uniform_actor(spec.act_low, spec.act_high)
            mid = planner.init().mean

            def act_random(state, key, obs, task_state):
                a, state, _ = rand.act(state, key, obs, task_state)
                return a, state, (mid, nan)

            return acting.actor(act_random)

        def act(pstate, key, obs, task_state):
            objective = self.objective(params, elites, critic, lam, obs, task_state.x)
            if policy is None:
                seq, pstate, _ = planner.plan(pstate, key, obs, objective)
                return seq[0], pstate, (pstate.mean, nan)
            extra = self.policy_candidates(params, elites, key, obs, task_state.x,
                                           policy.student)  # fmt: skip
            seq, pstate, info = planner.plan(pstate, key, obs, objective, extra=extra)
            return seq[0], pstate, (pstate.mean, info.policy_weight)

        return acting.actor(act, init=lambda key, obs: planner.init())

    def episode_fn(self, random_actions: bool) -> Callable:
        """A compiled ``(params, elites, critic, lam, key, episode_id, policy) -> Episode``."""
        name = f"episode_random={random_actions}"
        if name not in self._compiled:

            @jax.jit
            def run(params, elites, critic, lam, key, episode_id, policy=None):
                act = self.actor(params, elites, critic, lam, random_actions, policy)
                return acting.episode(self.task, act, key, episode_id=episode_id)

            self._compiled[name] = run
        return self._compiled[name]

    def collect(self, random_actions: bool, lam: float = 1.0) -> tuple[Transition, np.ndarray]:
        """One real episode: its valid transitions and warm starts (numpy)."""
        trs, plans, _ = self.collect_with_share(random_actions, lam)
        return trs, plans

    def collect_with_share(self, random_actions: bool, lam: float = 1.0):
        """:meth:`collect` and the policy's weight in each step's plan ``[T]`` (NaN without)."""
        s = self.state
        k, key = jax.random.split(s.key)
        self.state = s._replace(key=key)
        run = self.episode_fn(random_actions)
        ep = run(s.params, s.elites, s.critic, jnp.float32(lam), k, s.episode,
                 None if random_actions else s.policy)  # fmt: skip
        trs = ep.kept()
        n = trs.obs.shape[0]
        plans, share = (np.asarray(e)[:n] for e in ep.extras)
        return acting.check_finite(trs, int(s.episode)), plans, share

    def add(self, trs: Transition, plans) -> None:
        """Append transitions and their warm starts (the ring's indices, as ``buffer_add``)."""
        s = self.state
        idx = (s.buffer.ptr + jnp.arange(trs.obs.shape[0])) % s.buffer.capacity
        self.state = s._replace(buffer=buffer_add(s.buffer, jax.tree.map(jnp.asarray, trs)),
                                plans=s.plans.at[idx].set(jnp.asarray(plans)))  # fmt: skip

    def grow(self, state: MPQState, capacity: int) -> MPQState:
        """``state`` with its buffer and warm starts in a larger ``capacity``, oldest first."""
        buf, n = state.buffer, int(state.buffer.size)
        order = (int(buf.ptr) - n + np.arange(n)) % buf.capacity
        plans = jnp.zeros((capacity, *state.plans.shape[1:]), jnp.float32)
        plans = plans.at[:n].set(state.plans[order])
        return state._replace(buffer=buffer_grow(buf, capacity), plans=plans)

    # -- the loop -----------------------------------------------------------------------------

    @property
    def learned(self) -> bool:
        return self.cfg.model == "ensemble"

    def lam_at(self, episode: int) -> float:
        """lambda of episode ``episode`` (0-based) by the schedule, ``t`` its MPC episodes."""
        cfg = self.cfg
        t = episode - (cfg.seed_episodes if self.learned else 0)
        return lam_schedule(cfg.lam, cfg.lam_decay, t, cfg.lam_min)

    def fit_model(self):
        s = self.state
        k, key = jax.random.split(s.key)
        params, res = fit(self.model, s.params, s.buffer, k, self.cfg.fitting)
        elites = jnp.asarray(np.sort(np.asarray(res.elites)), jnp.int32)
        self.state = s._replace(params=params, elites=elites, key=key)
        return res

    def iterate(self, state: MPQState) -> tuple[MPQState, dict]:
        """One episode of the loop as a function of the state: fit, learn Q, collect, add."""
        self.state = state
        t0 = time.perf_counter()
        ep = int(state.episode)
        random_actions = self.learned and ep < self.cfg.seed_episodes
        lam = self.lam_at(ep)
        row = {"episode": ep + 1, "lam": float("nan") if random_actions else lam,
               "model_holdout_loss": float("nan"), "fit_s": 0.0, "fit_epochs": 0,
               "q_loss": float("nan"), "q_mean": float("nan"), "target_mean": float("nan"),
               "q_s": 0.0}  # fmt: skip
        has_data = int(state.buffer.size) > 0
        if not random_actions and self.learned and has_data:
            t = time.perf_counter()
            res = self.fit_model()
            row |= {"model_holdout_loss": res.elite_mse, "fit_s": time.perf_counter() - t,
                    "fit_epochs": res.epochs}  # fmt: skip
        if not random_actions and has_data and self.cfg.q_rounds:
            t = time.perf_counter()
            row |= self.update_q(lam)
            row["q_s"] = time.perf_counter() - t
        if self.state.policy is not None and not random_actions:  # it imitates what was planned
            s = self.state
            k, key = jax.random.split(s.key)
            first = self.cfg.seed_episodes if self.learned else 0
            self.state = s._replace(key=key, policy=prior.fit_prior(
                s.policy, s.buffer, k, self.cfg.policy_steps, first))  # fmt: skip
        t = time.perf_counter()
        trs, plans, share = self.collect_with_share(random_actions, lam)
        wall = time.perf_counter() - t
        self.add(trs, plans)
        self.state = self.state._replace(episode=self.state.episode + 1)
        steps = trs.obs.shape[0]
        row |= {"env_steps": int(self.state.buffer.size), "return": float(np.sum(trs.reward)),
                "plan_ms": float("nan") if random_actions else 1e3 * wall / max(steps, 1),
                "updates": int(self.state.updates),
                "episode_s": time.perf_counter() - t0}  # fmt: skip
        if self.n_policy:  # the policy's mean weight in the plans (NaN for a random episode)
            row["policy_plans"] = float("nan") if random_actions else float(np.mean(share))
        return self.state, row


__all__ = ["MPQ", "MPQConfig", "MPQState", "lam_schedule"]
