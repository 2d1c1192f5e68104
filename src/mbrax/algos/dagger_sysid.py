"""Data aggregation for system identification (DAgger for sysid; Ross & Bagnell 2012).

A learned model is only as good as the data it was fitted on. Identified once from exploration
data (random actions), a misspecified model class (here a small MLP on the observation) is
accurate where the exploration went, and arbitrarily wrong where it did not; a controller that
plans through it drives the system exactly there. Ross & Bagnell's remedy is the DAgger loop:

    D <- exploration data;  fit M on D
    for i = 1..K:  run the controller (MPC on M, plus exploration noise) on the real system,
                   D <- D + its transitions;  refit M on D   (the next episode replans on it)

so the model is refitted on the state distribution the controller itself induces.

The comparison, :func:`run_one_shot` against :func:`run_dagger`, gives both the same budget of
real transitions: one-shot fits once on ``explore_steps + K * episode_len`` random-action
transitions, DAgger starts from ``explore_steps`` of them and adds its K controller episodes.
Both final models are then scored by the return of noise-free evaluation episodes with the
same seeds and by their one-step prediction error along the controller's path (the evaluation
trajectories). The controller is CEM-MPC through the model (``rollout.model_objective``) with
the task's known reward; one episode is one jitted ``lax.scan`` with the model params as an
argument, so refitting does not recompile.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from mbrax import acting
from mbrax.acting import actor
from mbrax.data.buffer import buffer_add, buffer_init
from mbrax.models.base import one_step_error
from mbrax.models.ensemble import EnsembleParams, ModelConfig, make_model, member
from mbrax.models.fit import FitConfig, fit
from mbrax.planners import make_planner
from mbrax.rollout import model_objective
from mbrax.tasks import pendulum_swingup
from mbrax.tasks.base import Task
from mbrax.tasks.pendulum import pendulum_reward
from mbrax.types import Transition


@dataclass(frozen=True)
class DaggerConfig:
    """One DAgger-for-sysid experiment (pendulum swing-up, small MLP, CEM-MPC)."""

    episode_len: int = 150  # steps per episode (dt = 0.05 s)
    explore_steps: int = 300  # random-action transitions both methods start from
    iterations: int = 4  # K: DAgger episodes (one-shot gets K * episode_len more exploration)
    eval_episodes: int = 2  # noise-free evaluation episodes of each final model
    hidden: tuple[int, ...] = (32, 32)  # the (small, misspecified) MLP
    horizon: int = 20  # CEM planning horizon
    population: int = 200
    elites: int = 20
    cem_iterations: int = 4
    action_noise: float = 0.1  # std of the Gaussian noise on the DAgger episodes' actions
    learning_rate: float = 3e-3
    batch_size: int = 64
    max_epochs: int = 60
    patience: int = 8
    seed: int = 0

    def __post_init__(self):
        positive = ("episode_len", "explore_steps", "iterations", "eval_episodes", "horizon",
                    "population", "elites", "cem_iterations", "batch_size",
                    "max_epochs")  # fmt: skip
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.action_noise < 0:
            raise ValueError(f"action_noise must be >= 0, got {self.action_noise}")

    @property
    def budget(self) -> int:
        """Real transitions each method's final model is fitted on."""
        return self.explore_steps + self.iterations * self.episode_len


def planning_reward(obs, action, next_obs):
    """What the MPC maximises: the pendulum's reward plus the tip height ``-cos theta'``.

    The task's reward alone is too flat near hanging down for a short-horizon planner (CEM with
    the true simulator stays at the bottom); the height term makes pumping pay within the
    horizon. Returns are always reported in the task's own reward."""
    return pendulum_reward(obs, action, next_obs) - next_obs[1]


def make_task(cfg: DaggerConfig) -> Task:
    return pendulum_swingup(episode_len=cfg.episode_len)


def make(cfg: DaggerConfig, task: Task | None = None):
    """The task, the model family, the fit config and the jitted functions of the experiment.

    Returns ``(task, model, fit_cfg, explore, episode)`` with
    ``explore(key, n_episodes) -> Transition[n_episodes * T]`` (uniform random actions) and
    ``episode(params, key, noise) -> (return, Transition[T])`` (CEM-MPC on the model).
    """
    task = make_task(cfg) if task is None else task
    spec = task.spec
    model = make_model(
        ModelConfig(kind="deterministic", members=1, hidden=tuple(cfg.hidden)),
        spec.obs_dim,
        spec.act_dim,
    )
    fit_cfg = FitConfig(learning_rate=cfg.learning_rate, batch_size=cfg.batch_size,
                        max_epochs=cfg.max_epochs, patience=cfg.patience, bootstrap=False,
                        weight_decay=1e-5)  # fmt: skip
    planner = make_planner("cem", horizon=cfg.horizon, low=spec.act_low, high=spec.act_high,
                           population=cfg.population, elites=cfg.elites,
                           iterations=cfg.cem_iterations)  # fmt: skip
    low, high = jnp.asarray(spec.act_low), jnp.asarray(spec.act_high)
    t_len = spec.episode_len

    def _one_random(key):
        k_ep, k_act = jax.random.split(key)
        acts = jax.random.uniform(k_act, (t_len, spec.act_dim), minval=low, maxval=high)
        return acting.episode(task, acting.sequence_actor(acts), k_ep).transitions

    @jax.jit
    def _explore(keys):
        trs = jax.tree.map(lambda x: x.reshape((-1, *x.shape[2:])), jax.vmap(_one_random)(keys))
        return trs._replace(episode=jnp.repeat(jnp.arange(keys.shape[0], dtype=jnp.int32), t_len))

    def explore(key, n_episodes: int) -> Transition:
        return _explore(jax.random.split(key, n_episodes))

    @jax.jit
    def episode(params: EnsembleParams, key, noise):
        p = member(params, 0)
        one = jax.tree.map(lambda x: x[None], p)

        def act(ps, k, obs, ts):
            k_plan, k_noise = jax.random.split(k)
            objective = model_objective(
                model, one, obs, reward_fn=planning_reward, method="mean", particles=1
            )
            plan, ps, _ = planner.plan(ps, k_plan, obs, objective)
            a = plan[0] + noise * jax.random.normal(k_noise, plan[0].shape)
            return jnp.clip(a, low, high), ps, ()

        ep = acting.episode(task, actor(act, lambda k, obs: planner.init()), key)
        return ep.ret, ep.transitions

    return task, model, fit_cfg, explore, episode


def _concat(batches: list[Transition]) -> Transition:
    return jax.tree.map(lambda *xs: jnp.concatenate(xs), *batches)


def _fit(model, params, buf, key, fit_cfg):
    params, res = fit(model, params, buf, key, fit_cfg)
    return params, float(res.elite_mse), res.epochs


def _evaluate(episode, model, params, key, n: int):
    """Noise-free evaluation episodes: returns, their transitions and the model's error there."""
    rets, batches = [], []
    for k in jax.random.split(key, n):
        r, tr = episode(params, k, 0.0)
        rets.append(float(r))
        batches.append(tr)
    path = _concat(batches)
    return rets, path, one_step_error(model, params, path)


@functools.lru_cache(maxsize=4)
def _made(cfg: DaggerConfig):
    """:func:`make` once per config, so both methods of :func:`compare` share its compiled
    episode and exploration functions."""
    return make(cfg)


def _setup(cfg: DaggerConfig):
    task, model, fit_cfg, explore, episode = _made(cfg)
    key = jax.random.PRNGKey(cfg.seed)
    k_init, k_explore, k_eval, k_loop = jax.random.split(key, 4)
    params0 = model.init(k_init)
    buf = buffer_init(cfg.budget, task.spec.obs_dim, task.spec.act_dim)
    return task, model, fit_cfg, explore, episode, params0, buf, k_explore, k_eval, k_loop


def _explore_steps(explore, key, steps: int, t_len: int) -> Transition:
    n_ep = -(-steps // t_len)
    data = explore(key, n_ep)
    return jax.tree.map(lambda x: x[:steps], data)


def run_one_shot(cfg: DaggerConfig) -> dict:
    """Fit once on ``cfg.budget`` random-action transitions; evaluate the CEM-MPC controller."""
    t0 = time.perf_counter()
    task, model, fit_cfg, explore, episode, params, buf, k_explore, k_eval, k_loop = _setup(cfg)
    # the first explore_steps transitions are the same as DAgger's (same key, same episodes)
    data = _explore_steps(explore, k_explore, cfg.budget, cfg.episode_len)
    buf = buffer_add(buf, data)
    params, holdout, epochs = _fit(model, params, buf, jax.random.fold_in(k_loop, 0), fit_cfg)
    rets, path, err = _evaluate(episode, model, params, k_eval, cfg.eval_episodes)
    return {"method": "one-shot", "transitions": int(buf.size), "eval_returns": rets,
            "eval_return": float(np.mean(rets)), "path_error": err,
            "explore_error": one_step_error(model, params, data), "holdout_mse": holdout,
            "fit_epochs": epochs, "params": params, "path": path,
            "seconds": time.perf_counter() - t0}  # fmt: skip


def run_dagger(cfg: DaggerConfig, *, progress=None) -> dict:
    """The DAgger loop: exploration data, then K rounds of (controller episode with action noise,
    aggregate, refit); the final model is evaluated like the one-shot one.

    ``progress(row)`` is called after every round with that round's figures.
    """
    t0 = time.perf_counter()
    task, model, fit_cfg, explore, episode, params, buf, k_explore, k_eval, k_loop = _setup(cfg)
    data = _explore_steps(explore, k_explore, cfg.explore_steps, cfg.episode_len)
    buf = buffer_add(buf, data)
    params, holdout, _ = _fit(model, params, buf, jax.random.fold_in(k_loop, 0), fit_cfg)
    rounds = []
    for i in range(1, cfg.iterations + 1):
        t_round = time.perf_counter()
        k_ep = jax.random.fold_in(k_loop, 1000 + i)
        ret, tr = episode(params, k_ep, cfg.action_noise)
        err_before = one_step_error(model, params, tr)  # error on the path it just drove
        tr = tr._replace(episode=tr.episode + i)
        buf = buffer_add(buf, tr)
        params, holdout, epochs = _fit(model, params, buf, jax.random.fold_in(k_loop, i), fit_cfg)
        row = {"round": i, "return": float(ret), "path_error_before_refit": err_before,
               "path_error_after_refit": one_step_error(model, params, tr),
               "holdout_mse": holdout, "fit_epochs": epochs, "transitions": int(buf.size),
               "seconds": time.perf_counter() - t_round}  # fmt: skip
        rounds.append(row)
        if progress is not None:
            progress(row)
    rets, path, err = _evaluate(episode, model, params, k_eval, cfg.eval_episodes)
    return {"method": "dagger", "transitions": int(buf.size), "eval_returns": rets,
            "eval_return": float(np.mean(rets)), "path_error": err, "rounds": rounds,
            "explore_error": one_step_error(model, params, data), "holdout_mse": holdout,
            "params": params, "path": path, "seconds": time.perf_counter() - t0}  # fmt: skip


def compare(cfg: DaggerConfig, *, progress=None) -> dict:
    """Both methods on ``cfg``, plus each final model's error on the other's evaluation path."""
    one = run_one_shot(cfg)
    dag = run_dagger(cfg, progress=progress)
    model = make_model(ModelConfig(kind="deterministic", members=1, hidden=tuple(cfg.hidden)),
                       one["path"].obs.shape[-1], one["path"].action.shape[-1])  # fmt: skip
    cross = {
        "one_shot_model_on_dagger_path": one_step_error(model, one["params"], dag["path"]),
        "dagger_model_on_one_shot_path": one_step_error(model, dag["params"], one["path"]),
    }
    strip = lambda d: {k: v for k, v in d.items() if k not in ("params", "path")}
    return {"one_shot": strip(one), "dagger": strip(dag), "cross": cross}


__all__ = ["DaggerConfig", "compare", "make", "one_step_error", "run_dagger", "run_one_shot"]
