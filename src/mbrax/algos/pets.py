"""PETS: probabilistic ensembles with trajectory sampling (Chua et al. 2018).

The loop: a few episodes of uniformly random actions, then repeat: fit the ensemble on all the
data so far, run one MPC episode that replans at every step through the model, add the
episode's transitions (data aggregation: the model improves where the controller goes). The
members' disagreement joins the objective with ``ExplorationConfig`` (``mbrax.exploration``).

On a pure-JAX task a whole MPC episode is one compiled ``lax.scan``; on a Gymnasium env the
planner is one jitted call per step. Model params are arguments, so nothing recompiles after the
first episode. ``model="oracle"`` plans through the task's true dynamics: the reference.

Safety (``SafetyConfig(filter="cbf")``, pure-JAX tasks with constraints): the planner's first
action passes through a discrete-time CBF filter on the task's barrier, through the ensemble
with the margin ``kappa * std`` over the members (the true dynamics for the oracle), inside the
compiled episode. Tasks with constraints report, as safe-control-gym does, ``violations``,
``failed``, ``min_h``, ``filter_active`` and ``infeasible`` (slack needed or condition missed).
The planner ranks by ``return - violation_penalty * violations``. ``ModelConfig.recalibrate``
recalibrates the ensemble's variance after every fit, on the last episode.

Tasks with an alive bonus (``ALIVE_BONUS``): ``seed_steps`` makes the random seed phase go on
from new resets until it holds that many steps (a random episode of InvertedPendulum lasts
5-10), and ``support_cost`` takes off the return the planner ranks the distance of imagined
states out of the box of the data seen (every plan that keeps the pole up over the horizon
earns the same); on InvertedPendulum-v5 the cart still drifts into a rail end. It does so
with a perfect model too (``benchmarks/pendulum_oracle.py``: the default planner through
MuJoCo's own dynamics): within a 25-step horizon the alive bonus says nothing of where the cart
is or how fast it goes, so the fix lies beyond the model (a longer horizon, or a learned value
closing it, as MBPO's critic does), not in it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mbrax import acting
from mbrax.acting import Actor, NonFiniteObservation, actor, uniform_actor  # noqa: F401
from mbrax.algos import pets_act
from mbrax.algos.pets_config import (  # noqa: F401
    DEFAULT_ENSEMBLE,
    DEFAULT_FITTING,
    MODELS,
    PETSConfig,
)
from mbrax.data.buffer import (
    ReplayBuffer,
    buffer_add,
    buffer_init,
    episode_transitions,
    valid_mask,
)
from mbrax.estimation import acting as belief
from mbrax.models.base import one_step_error
from mbrax.models.build import build_model
from mbrax.models.ensemble import EnsembleParams, fit_recalibration
from mbrax.models.fit import FitResult, fit
from mbrax.planners.config import PlannerConfig, build_planner  # noqa: F401
from mbrax.rollout import data_support, model_objective, oracle_objective
from mbrax.safety.barriers import task_barrier
from mbrax.safety.config import SafetyConfig, safety_metrics  # noqa: F401
from mbrax.tasks.base import Task
from mbrax.types import Array, PyTree, TaskSpec, Transition

# the fewest transitions of an episode a recalibration is fitted on (fewer: the last one is kept)
MIN_RECALIBRATION = 20


class PETSState(NamedTuple):
    """Everything a PETS run carries from one iteration to the next. The optimiser and
    planner states are rebuilt at every fit and every episode, so this is the whole state."""

    params: PyTree  # the model's, with the member axis first
    elites: Array  # [K] int32: the members the planner propagates
    buffer: ReplayBuffer
    key: Array  # the run's PRNG key
    episode: Array  # int32: episodes done
    policy: PyTree = None  # the planner's policy (pets_act.PolicyPrior), None without one


class EpisodeResult(NamedTuple):
    transitions: Transition  # fields [T, ...] (numpy)
    ret: float
    plan_ms: float  # mean wall time per step of the episode (planning dominates it)
    wall_s: float
    safety: dict | None = None  # safety metrics (constraints), the share of policy plans


class PETS:
    """A PETS run on one task. Methods are the loop's steps; :meth:`run` does the whole loop.

    Every piece of state the loop carries is explicit: ``params``, ``elites``, ``buffer``,
    ``key`` and the metrics rows, so a caller (the CLI, a test) can inspect and save it.
    """

    def __init__(self, task, cfg: PETSConfig, *, seed: int = 0):
        self.task = task
        self.cfg = cfg
        self.spec: TaskSpec = task.spec
        self.is_jax = isinstance(task, Task)
        spec = self.spec
        self.planner = build_planner(pets_act.planner_config(cfg), spec)
        key, k_init = jax.random.split(jax.random.PRNGKey(seed))
        policy = pets_act.policy_init(jax.random.fold_in(k_init, 1), spec, cfg)
        self.model, params = build_model(task, cfg.model, cfg.ensemble, k_init,
                                         gp_points=cfg.gp_points,
                                         physics_params=cfg.physics_params)  # fmt: skip
        capacity = cfg.episodes * spec.episode_len + cfg.seed_steps
        buffer = buffer_init(capacity, spec.obs_dim, spec.act_dim)
        self.state = PETSState(params, jnp.arange(cfg.members_used, dtype=jnp.int32), buffer,
                               key, jnp.zeros((), jnp.int32), policy)  # fmt: skip
        self.last_fit: FitResult | None = None
        self.frames: list | None = None  # set to a list to record Gymnasium render() frames
        constraints = getattr(task, "constraints", None)
        self.safe = cfg.safety.filter != "none"
        self.barrier = None
        if self.safe:
            if not self.is_jax or constraints is None:
                raise ValueError(
                    f"--safety {cfg.safety.filter} needs a pure-JAX task with constraints; "
                    f"'{spec.name}' has none (try wall, cartpole-track or car-obstacles)"
                )
            self.barrier = task_barrier(task)
        self._compiled: dict[str, Callable] = {}
        self.estimator = belief.build_estimator(task, cfg.estimator,
                                         particles=cfg.estimator_particles)  # fmt: skip

    # -- pieces ------------------------------------------------------------------------------

    def _objective(self, params, members, obs, true_x=None, support=None, bonus=None):
        task, cfg = self.task, self.cfg
        constraints = getattr(task, "constraints", None)
        if cfg.model == "oracle":
            return oracle_objective(task.dynamics, task.observe, true_x, reward_fn=task.reward,
                                    terminated_fn=task.terminated,
                                    constraints_fn=constraints)  # fmt: skip
        return model_objective(self.model, params, obs, reward_fn=task.reward,
                               terminated_fn=task.terminated, constraints_fn=constraints,
                               method=cfg.propagation, particles=cfg.n_particles,
                               members=members, assignment=cfg.assignment,
                               sample=True if cfg.deterministic_noise else None,
                               support=support, support_margin=cfg.support_margin,
                               support_cost=cfg.support_cost or 0.0, bonus=bonus,
                               bonus_kind=cfg.exploration.kind)  # fmt: skip

    def support(self):
        """The box of the data so far ``[2, D]`` (``support_cost``), else None."""
        if self.cfg.support_cost is None or self.cfg.model == "oracle":
            return None
        d = self.buffer.data
        return data_support(d.obs, d.next_obs, valid_mask(self.buffer))

    def _filter(self, params, members, obs, x, u_nom, cov=None):  # see pets_act.safe_action
        return pets_act.safe_action(self, params, members, obs, x, u_nom, cov)

    def actor(self, params, members, random_actions: bool, support=None, bonus=None,
              policy=None) -> Actor:  # fmt: skip
        """The acting policy of an episode: uniform random actions, or MPC through the model
        (then the safety filter). Its extras are the filter's (active, infeasible) flags, then
        with a ``policy`` the plan's share owed to it (``PlanInfo.policy_weight``: 1 or 0 when
        the plan is one candidate); with an estimator, it acts on the belief's
        mean and its extras are (those, the estimate)."""
        act = self._actor(params, members, random_actions, support, bonus, policy)
        est = self.estimator
        return act if est is None else belief.estimating_actor(act, est, self.task)

    def _actor(self, params, members, random_actions: bool, support=None, bonus=None,
               policy=None) -> Actor:  # fmt: skip
        planner, spec, safe = self.planner, self.spec, self.safe
        none = jnp.zeros((), bool)
        if random_actions:
            rand = uniform_actor(spec.act_low, spec.act_high)
            if not safe:
                return rand

            def act_random(state, key, obs, task_state):
                a, state, _ = rand.act(state, key, obs, task_state)
                return a, state, (none, none)

            return actor(act_random)

        def act(pstate, key, obs, task_state, estimate=None):
            x = None if task_state is None else task_state.x
            objective = self._objective(params, members, obs, x, support, bonus)
            extra = None if policy is None else pets_act.candidates(self, params, members, key,
                                                                     obs, x, policy)  # fmt: skip
            seq, pstate, plan_info = planner.plan(pstate, key, obs, objective, **(
                {} if policy is None else {"extra": extra}))  # fmt: skip
            action = seq[0]
            chosen = () if policy is None else (plan_info.policy_weight,)
            if not safe:
                return action, pstate, chosen
            cov = () if estimate is None else (estimate.cov,)
            action, info = self._filter(params, members, obs, x, action, *cov)
            return action, pstate, (info.active, ~info.feasible, *chosen)

        # with an estimator the filter reads the belief (its covariance tightens the barrier)
        make = belief.BeliefActor if safe and self.estimator is not None else actor
        return make(act=act, init=lambda key, obs: planner.init())

    def _jax_episode_fn(self, random_actions: bool):
        """A compiled ``(params, members, key, episode_id) -> Episode`` of the pure-JAX task."""
        name = f"episode_random={random_actions}"
        if name not in self._compiled:

            @jax.jit
            def run(params, members, key, episode_id, support, policy=None):
                bonus = self.cfg.bonus_weight(episode_id)  # traced: a decay does not recompile
                act = self.actor(params, members, random_actions, support, bonus, policy)
                return acting.episode(self.task, act, key, episode_id=episode_id)

            self._compiled[name] = run
        return self._compiled[name]

    def _gym_act_fn(self):
        if "plan" not in self._compiled:

            @jax.jit
            def act(params, members, pstate, key, obs, support, bonus, policy):
                act = self.actor(params, members, False, support, bonus, policy)
                a, pstate, _ = act.act(pstate, key, obs, None)
                return a, pstate

            self._compiled["plan"] = act
        return self._compiled["plan"]

    def collect(self, random_actions: bool) -> EpisodeResult:
        """Run one real episode (random actions, or MPC through the current model). A random
        one goes on from new resets until it holds ``cfg.seed_steps`` steps; its return is the
        mean over its resets (its safety metrics those of the first)."""
        t0 = time.perf_counter()
        parts = [self._collect_one(random_actions)]
        while random_actions and sum(p[0].obs.shape[0] for p in parts) < self.cfg.seed_steps:
            parts.append(self._collect_one(random_actions))
        trs = jax.tree.map(lambda *xs: np.concatenate(xs), *(p[0] for p in parts))
        ret = float(np.mean([np.sum(p[0].reward) for p in parts]))
        wall = time.perf_counter() - t0
        steps = trs.obs.shape[0]
        return EpisodeResult(trs, ret, 1e3 * wall / max(steps, 1), wall, parts[0][1])

    def _collect_one(self, random_actions: bool):
        self.key, k_ep = jax.random.split(self.key)
        safety = None
        if self.is_jax:
            run = self._jax_episode_fn(random_actions)
            ep = run(self.params, self.elites, k_ep, jnp.int32(self.episode), self.support(),
                     None if random_actions else self.state.policy)  # fmt: skip
            trs = self._keep_finite(acting.check_finite, ep.kept(), self.episode)
            extras = ep.extras
            if self.estimator is not None:  # the model learns from the estimates
                smooth, means = self.cfg.estimates == "smoothed", extras[1].mean
                extras, trs = extras[0], belief.estimated_transitions(self.task, trs, means, smooth)
            if self.task.constraints is not None:  # a task with constraints reports them
                n = trs.obs.shape[0]
                if self.safe:
                    active, infeasible = (np.asarray(a)[:n] for a in extras[:2])
                else:
                    active = infeasible = np.zeros(n, bool)
                safety = safety_metrics(self._true_h_min(ep.x[1 : n + 1]), active, infeasible)
            if self.state.policy is not None and not random_actions:  # the plans it gave
                chosen = np.asarray(extras[-1])[: trs.obs.shape[0]]
                safety = {**(safety or {}), "policy_plans": float(np.mean(chosen))}
        else:
            trs = self._keep_finite(self._gym_episode, k_ep, random_actions)
        return trs, safety

    def _true_h_min(self, xs):
        """min_k h_k of the noise-free observations of states xs[T, S] (a violation is h < 0)."""
        task = self.task
        h = jax.vmap(lambda x: task.constraints(task.observe(x)))(jnp.asarray(xs))
        return np.asarray(jnp.min(h, axis=-1))

    def _keep_finite(self, fn, *args):
        """``fn(*args)``; on a non-finite observation the steps before it go into the buffer."""
        try:
            return fn(*args)
        except acting.NonFiniteObservation as err:
            if err.partial is not None and err.partial.obs.shape[0]:
                self.add(err.partial)
            raise

    def _gym_episode(self, key, random_actions) -> Transition:
        env, spec = self.task, self.spec
        if random_actions:
            rng = np.random.default_rng(int(jax.random.randint(key, (), 0, 2**31 - 1)))
            low, high = np.asarray(spec.act_low), np.asarray(spec.act_high)
            act = lambda s, k, obs: (rng.uniform(low, high).astype(np.float32), s)
            state = None
        else:
            plan, support = self._gym_act_fn(), self.support()
            bonus = self.cfg.bonus_weight(self.episode)
            act = lambda s, k, obs: plan(self.params, self.elites, s, k, jnp.asarray(obs),
                                         support, bonus, self.state.policy)  # fmt: skip
            state = self.planner.init()
        on_step = None
        if self.frames is not None:
            on_step = lambda: self.frames.append(env.env.render())
        trs, _ = acting.gym_episode(env, act, state, key, episode_id=self.episode,
                                    on_step=on_step)  # fmt: skip
        return trs

    def evaluate(self, episodes: int) -> list[EpisodeResult]:
        """Run ``episodes`` MPC episodes with the current model, learning nothing."""
        return [self.collect(random_actions=False) for _ in range(episodes)]

    # The loop's state is one value, ``self.state`` (a PETSState); these are views of it.
    params = property(lambda self: self.state.params, lambda self, v: self._set(params=v))
    elites = property(lambda self: self.state.elites, lambda self, v: self._set(elites=v))
    buffer = property(lambda self: self.state.buffer, lambda self, v: self._set(buffer=v))
    key = property(lambda self: self.state.key, lambda self, v: self._set(key=v))
    episode = property(lambda self: int(self.state.episode),
                       lambda self, v: self._set(episode=jnp.asarray(v, jnp.int32)))  # fmt: skip

    def _set(self, **fields) -> None:
        self.state = self.state._replace(**fields)

    def iterate(self, state: PETSState) -> tuple[PETSState, dict]:
        """One iteration of the loop as a function of the state: fit, collect, add. The state
        passed in is a value and is left as it was; returns the new one and the metrics row."""
        self.state = state
        row = self.run_episode()
        return self.state, row

    def add(self, trs: Transition) -> None:
        self.buffer = buffer_add(self.buffer, jax.tree.map(jnp.asarray, trs))

    def set_model(self, params: EnsembleParams, elites) -> None:
        """Plan with these params from now on, through the members ``elites``."""
        self.params = params
        self.elites = jnp.asarray(np.sort(np.asarray(elites)), jnp.int32)

    def fit_model(self) -> FitResult:
        """Fit the model on all the data so far (the ensemble, or the GP's hyperparameters and
        posterior); a physics model is identified beforehand and not refit here."""
        self.key, k_fit = jax.random.split(self.key)
        if self.cfg.model == "gp":
            res = self._fit_gp(k_fit)
        else:
            params, res = fit(self.model, self.params, self.buffer, k_fit, self.cfg.fitting)
            self.set_model(self._recalibrated(params, res.elites), res.elites)
        self.last_fit = res
        return res

    def _recalibrated(self, params: EnsembleParams, elites) -> EnsembleParams:
        """``params`` with the recalibration of their predictive distribution fitted on the last
        episode (the next one measures it); as they are without one."""
        if self.cfg.ensemble.recalibrate == "none":
            return params
        last = episode_transitions(self.buffer, self.episode - 1)
        if last.obs.shape[0] < MIN_RECALIBRATION:  # too short: keep the one it has
            return params
        return params.replace(cal=fit_recalibration(self.model, params, elites, last))

    def _fit_gp(self, key) -> FitResult:
        n = int(self.buffer.size)
        d = jax.tree.map(lambda a: np.asarray(a)[:n], self.buffer.data)
        seed = int(jax.random.randint(key, (), 0, 2**31 - 1))
        init = self.params if self.last_fit is not None else None  # the last fit's
        params, _ = self.model.fit(d.obs, d.action, d.next_obs, seed=seed, init=init)
        self.set_model(params, [0])
        mse = one_step_error(self.model, params, d)  # on all the data (the GP saw a subset)
        return FitResult(np.asarray([mse]), np.asarray([0]), 0, mse, not np.isfinite(mse))

    def run_episode(self) -> dict:
        """One iteration of the loop: fit (after the seed episodes), collect, add. Returns the
        metrics row of the episode."""
        t0 = time.perf_counter()
        # seed episodes for the models that learn (the oracle and physics plan from the first)
        learned = self.cfg.model in ("ensemble", "gp")
        random_actions = learned and self.episode < self.cfg.seed_episodes
        fit_s, loss, epochs, diverged = 0.0, float("nan"), 0, False
        # with no data yet (no seed episodes, a model given to start from) plan with it as it is
        if not random_actions and learned and int(self.buffer.size) > 0:
            t_fit = time.perf_counter()
            res = self.fit_model()
            fit_s, loss, epochs = time.perf_counter() - t_fit, res.elite_mse, res.epochs
            diverged = res.diverged
        if self.state.policy is not None and not random_actions:  # it imitates what was planned
            self.key, k_pol = jax.random.split(self.key)
            first = self.cfg.seed_episodes if learned else 0
            self._set(policy=pets_act.fit_policy(self.state.policy, self.buffer, k_pol,
                                                 self.cfg.policy_steps, first))  # fmt: skip
        ep = self.collect(random_actions)
        self.add(ep.transitions)
        self.episode += 1
        return {
            "episode": self.episode,
            "env_steps": int(self.buffer.size),
            "return": ep.ret,
            "model_holdout_loss": loss,
            "plan_ms": float("nan") if random_actions else ep.plan_ms,
            "fit_s": fit_s,
            "fit_epochs": epochs,
            "fit_diverged": diverged,
            "episode_s": time.perf_counter() - t0,
            **(ep.safety or {}),
        }
