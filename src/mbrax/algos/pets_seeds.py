"""PETS over S seeds in one program per phase (``mbrax train pets --seeds 0-7``).

The state is a :class:`~mbrax.algos.pets.PETSState` with a leading seed axis ``[S, ...]`` on
every leaf, seed ``s``'s slice what ``PETS(task, cfg, seed=seeds[s]).state`` holds at the same
episode: the same keys, initial params and buffers (:func:`stack`, :func:`unstack`). One
iteration of all seeds is one vmapped, jitted episode of the pure-JAX task (the planner's params
and state carry the seed axis), and one batched fit (:func:`mbrax.models.fit_batched.fit_batched`:
the epochs vmapped, the host loop running until every seed has stopped, a stopped seed frozen).
Each seed's keys are split exactly as its single-seed run splits them, so a seed's numbers are
its own run's up to the round-off of the batched reductions, which PETS then amplifies over the
episodes (the planner ranks candidates whose scores can differ by that much).

What needs more than one program for all seeds is refused in one line (:func:`check`): Gymnasium
tasks (stepped in Python), the GP model (fitted by scipy), recalibration, a state estimator and
a policy prior (host-side work per episode of sizes that differ by seed).
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from mbrax import acting
from mbrax.algos.pets import PETS, PETSConfig, PETSState
from mbrax.data.buffer import buffer_add, valid_mask
from mbrax.models.fit_batched import fit_batched
from mbrax.rollout import data_support, noise_batch
from mbrax.safety.config import safety_metrics
from mbrax.tasks.base import Task


def stack(states: list) -> PETSState:
    """States of one structure stacked along a new leading seed axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *states)


def unstack(state: PETSState, s: int) -> PETSState:
    """Seed ``s``'s slice of a stacked state."""
    return jax.tree.map(lambda x: x[s], state)


def check(task, cfg: PETSConfig) -> None:
    """One-line ValueError for what the batched run cannot do as one program for all seeds."""
    name = getattr(getattr(task, "spec", None), "name", "the task")
    if not isinstance(task, Task):
        raise ValueError(f"--seeds needs a pure-JAX task (its episodes vmapped over the seeds); "
                         f"'{name}' is a Gymnasium task: run one seed at a time")  # fmt: skip
    why = {
        "--model gp": cfg.model == "gp",
        "--ensemble.recalibrate": cfg.ensemble.recalibrate != "none",
        "--estimator": cfg.estimator != "none",
        "--policy-share": cfg.policy_share > 0,
    }
    bad = [k for k, v in why.items() if v]
    if bad:
        raise ValueError(f"--seeds cannot run {bad[0]} in one program for all seeds (it fits or "
                         "filters on the host, per seed): run one seed at a time")  # fmt: skip


_split = jax.jit(jax.vmap(lambda k: tuple(jax.random.split(k))))


class PETSSeeds:
    """S PETS runs of one task and config in lockstep. ``runs[s]`` is seed ``seeds[s]``'s
    single-seed :class:`PETS` (its initial state, its compiled pieces: they are shared, as the
    task and config are); ``state`` the stacked state; :meth:`iterate` one episode of all."""

    def __init__(self, task, cfg: PETSConfig, seeds, *, runs: list[PETS] | None = None):
        check(task, cfg)
        self.task, self.cfg, self.seeds = task, cfg, [int(s) for s in seeds]
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"--seeds needs distinct seeds, got {self.seeds}")
        self.runs = runs or [PETS(task, cfg, seed=s) for s in self.seeds]
        self.pets = self.runs[0]
        self.state = stack([r.state for r in self.runs])
        self._episode = {}  # random_actions -> the vmapped, jitted episode

    @property
    def names(self) -> list[str]:
        return [f"seed {s}" for s in self.seeds]

    def _run(self, random_actions: bool):
        if random_actions not in self._episode:
            one = self.pets._jax_episode_fn(random_actions)
            axes = (0, 0, 0, None, 0, None)  # params, members, key, episode id, support, policy
            self._episode[random_actions] = jax.jit(jax.vmap(one, in_axes=axes))
        return self._episode[random_actions]

    def support(self, state: PETSState):
        if self.cfg.support_cost is None or self.cfg.model == "oracle":
            return None
        b = state.buffer
        return jax.vmap(lambda d, m: data_support(d.obs, d.next_obs, m))(
            b.data, jax.vmap(valid_mask)(b)
        )

    def fit(self, state: PETSState) -> tuple[PETSState, list]:
        """Every seed's model fitted on its own data (one batched fit)."""
        key, k_fit = _split(state.key)
        params, results = fit_batched(self.pets.model, state.params, state.buffer, k_fit,
                                      self.cfg.fitting, names=self.names)  # fmt: skip
        elites = jnp.asarray(np.stack([np.sort(r.elites) for r in results]), jnp.int32)
        return state._replace(params=params, elites=elites, key=key), results

    def collect(self, state: PETSState, random_actions: bool):
        """One episode of every seed (a random one goes on from new resets until it holds
        ``seed_steps``, per seed: a seed that has them keeps its key as its own run does).
        Returns the state with the new keys and per seed (transitions, return, safety)."""
        n, episode = len(self.seeds), int(state.episode[0])
        parts: list[list] = [[] for _ in range(n)]
        need, key = np.ones(n, bool), state.key
        run, support = self._run(random_actions), self.support(state)
        while need.any():
            new_key, k_ep = _split(key)
            key = jnp.where(jnp.asarray(need)[:, None], new_key, key)
            with noise_batch(n):  # the seeds' rollout noise counts together
                ep = run(state.params, state.elites, k_ep, jnp.int32(episode), support, None)
            for s in np.flatnonzero(need):
                parts[s].append(self._one(jax.tree.map(lambda x, s=s: x[s], ep), s, episode))
            steps = np.array([sum(p[0].obs.shape[0] for p in ps) for ps in parts])
            need = (steps < self.cfg.seed_steps) if random_actions else np.zeros(n, bool)
        out = []
        for ps in parts:
            trs = jax.tree.map(lambda *xs: np.concatenate(xs), *(p[0] for p in ps))
            out.append((trs, float(np.mean([np.sum(p[0].reward) for p in ps])), ps[0][1]))
        return state._replace(key=key), out

    def _one(self, ep: acting.Episode, s: int, episode: int):
        """One seed's episode as its run keeps it: the valid transitions, the safety metrics."""
        try:
            trs = acting.check_finite(ep.kept(), episode)
        except acting.NonFiniteObservation as err:
            raise acting.NonFiniteObservation(f"{self.names[s]}: {err}", err.partial) from None
        safety = None
        if self.task.constraints is not None:
            k = trs.obs.shape[0]
            if self.pets.safe:
                active, infeasible = (np.asarray(a)[:k] for a in ep.extras[:2])
            else:
                active = infeasible = np.zeros(k, bool)
            safety = safety_metrics(self.pets._true_h_min(ep.x[1 : k + 1]), active, infeasible)
        return trs, safety

    def iterate(self, state: PETSState) -> tuple[PETSState, list[dict]]:
        """One iteration of every seed: fit (after the seed episodes), collect, add. Returns the
        new state and one metrics row per seed (its times are the batch's: all seeds at once)."""
        t0, cfg, n = time.perf_counter(), self.cfg, len(self.seeds)
        episode = int(state.episode[0])
        learned = cfg.model == "ensemble"
        random_actions = learned and episode < cfg.seed_episodes
        fit_s, results = 0.0, None
        if not random_actions and learned and int(np.max(state.buffer.size)) > 0:
            t_fit = time.perf_counter()
            state, results = self.fit(state)
            fit_s = time.perf_counter() - t_fit
        t_ep = time.perf_counter()
        state, eps = self.collect(state, random_actions)
        wall = time.perf_counter() - t_ep
        singles = [unstack(state, s) for s in range(n)]
        for s, (trs, _, _) in enumerate(eps):
            singles[s] = singles[s]._replace(
                buffer=buffer_add(singles[s].buffer, jax.tree.map(jnp.asarray, trs)),
                episode=singles[s].episode + 1,
            )
        state, rows = stack(singles), []
        for s, (trs, ret, safety) in enumerate(eps):
            res = None if results is None else results[s]
            rows.append({
                "episode": episode + 1,
                "env_steps": int(singles[s].buffer.size),
                "return": ret,
                "model_holdout_loss": float("nan") if res is None else res.elite_mse,
                "plan_ms": float("nan") if random_actions else
                1e3 * wall / max(trs.obs.shape[0], 1),
                "fit_s": fit_s,
                "fit_epochs": 0 if res is None else res.epochs,
                "fit_diverged": False if res is None else res.diverged,
                "episode_s": time.perf_counter() - t0,
                **(safety or {}),
            })  # fmt: skip
        self.state = state
        return state, rows


def parse_seeds(text: str) -> list[int]:
    """``0-7``, ``0,2,5`` or both (``0-3,8``) as a list of distinct non-negative seeds; a
    ValueError of one line otherwise."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            lo, _, hi = part.strip().partition("-")
            a, b = int(lo), int(hi) if hi else int(lo)
            if a < 0 or b < a:
                raise ValueError
            seeds.extend(range(a, b + 1))
    except ValueError:
        raise ValueError(f"--seeds takes a range or a list of non-negative seeds (0-7, 0,2,5), "
                         f"got '{text}'") from None  # fmt: skip
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds '{text}' names a seed twice")
    return seeds


__all__ = ["PETSSeeds", "check", "parse_seeds", "stack", "unstack"]
