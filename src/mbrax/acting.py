"""The acting loop: an actor (policy, planner, controller) run on a task, one episode or many.

Every algorithm collects its data here. An :class:`Actor` is a pair of pure functions:

- ``init(key, obs[D]) -> actor_state``: called at every reset, with the first observation, so the
  state can hold a warm start, a belief (state estimators) or a latent state (world models);
- ``act(actor_state, key, obs[D], task_state) -> (action[A], actor_state, extras)``: one step.
  ``task_state`` is the task's :class:`~mbrax.tasks.base.TaskState` on a pure-JAX task (for the
  actors that see the true state: the oracle planner, state-feedback controllers), ``None`` on a
  Gymnasium task. ``extras`` is any pytree the caller wants recorded per step (planner info, a
  safety filter's flags), ``()`` when nothing.

On a pure-JAX task (:func:`episode`) a whole episode is one ``lax.scan`` of ``spec.episode_len``
steps: shapes stay static, so the steps after a termination still run but are masked out
(``Episode.valid``), and the data a caller keeps (:meth:`Episode.kept`) ends at the terminal
transition. ``terminated`` (the MDP ended: no bootstrap) is kept apart from ``truncated`` (the
time limit cut it: bootstrap). :func:`episode` is ``vmap``-able over keys, each episode with its
own termination. :func:`run_steps` runs ``B`` environments for a fixed number of steps, each
resetting on its own at its termination or truncation, as off-policy learners want.

On a Gymnasium task (:func:`gym_episode`) the episode is a Python loop over one jitted actor
step, stopped at the first termination or truncation.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mbrax.tasks.base import Task, TaskState
from mbrax.types import Array, PRNGKey, PyTree, Transition


class Actor(NamedTuple):
    """A policy, planner or controller as two pure functions (see the module docstring)."""

    init: Callable[[PRNGKey, Array], PyTree]
    act: Callable[[PyTree, PRNGKey, Array, Any], tuple[Array, PyTree, PyTree]]


def actor(act: Callable, init: Callable | None = None) -> Actor:
    """An :class:`Actor` from its step; ``init`` defaults to an empty state."""
    return Actor(init=init if init is not None else (lambda key, obs: ()), act=act)


def uniform_actor(low, high) -> Actor:
    """Actions drawn uniformly within ``[low, high]`` (the seed episodes of model learning),
    float32 whatever the x64 setting."""
    low = jnp.asarray(low, jnp.float32)
    high = jnp.asarray(high, jnp.float32)

    def act(state, key, obs, task_state):
        a = jax.random.uniform(key, low.shape, jnp.float32, minval=low, maxval=high)
        return a, state, ()

    return actor(act)


def sequence_actor(actions: Array) -> Actor:
    """Replays ``actions[T, A]`` open loop (excitation signals for identification)."""

    def act(t, key, obs, task_state):
        return actions[t], t + 1, ()

    return actor(act, lambda key, obs: jnp.zeros((), jnp.int32))


class Episode(NamedTuple):
    """One episode of a pure-JAX task (leading axis ``T = spec.episode_len``, or ``[B, T]``)."""

    transitions: Transition  # fields [T, ...]
    valid: Array  # [T] bool: no termination before this step (the terminal step is valid)
    x: Array  # [T + 1, S] the task's physical state before each step and after the last
    extras: PyTree  # what the actor returned per step, [T, ...]

    @property
    def ret(self) -> Array:
        """The episode's return: rewards up to and including the terminal step."""
        return jnp.sum(self.transitions.reward * self.valid, axis=-1)

    @property
    def length(self) -> Array:
        return jnp.sum(self.valid, axis=-1)

    def kept(self) -> Transition:
        """The valid transitions only, as numpy arrays (one episode, outside ``jit``)."""
        n = int(np.sum(np.asarray(self.valid)))
        return jax.tree.map(lambda a: np.asarray(a)[:n], self.transitions)


def episode(
    task: Task,
    actor: Actor,
    key: PRNGKey,
    *,
    episode_id: Array | int = 0,
    length: int | None = None,
    x0: Array | None = None,
) -> Episode:
    """One episode of ``task`` under ``actor`` as one ``lax.scan`` (jit- and vmap-able).

    ``length`` defaults to the task's episode length (the last step is then ``truncated``);
    ``x0`` overrides the reset's physical state (the first observation is then the noise-free
    one).
    """
    ep_len = task.spec.episode_len if length is None else int(length)
    k_reset, k_steps = jax.random.split(key)
    k_actor = jax.random.fold_in(key, 1)
    state, obs = task.reset(k_reset)
    if x0 is not None:
        state = state._replace(x=jnp.asarray(x0, state.x.dtype))
        obs = task.observe(state.x)
    episode_id = jnp.asarray(episode_id, jnp.int32)

    def step(carry, k):
        state, obs, astate, alive = carry
        action, astate, extras = actor.act(astate, k, obs, state)
        state2, obs2, r, term = task.step(state, action)
        trunc = state2.t >= ep_len
        tr = Transition(obs, action, r, obs2, term, trunc, episode_id)
        return (state2, obs2, astate, alive & ~term), (tr, alive, state2.x, extras)

    carry = (state, obs, actor.init(k_actor, obs), jnp.ones((), bool))
    _, (trs, valid, xs, extras) = jax.lax.scan(step, carry, jax.random.split(k_steps, ep_len))
    x = jnp.concatenate([state.x[None], xs], axis=0)
    return Episode(trs, valid, x, extras)


class EnvsState(NamedTuple):
    """``B`` environments between calls of :func:`run_steps` (every field has a leading B)."""

    task: TaskState
    obs: Array  # [B, D]
    actor: PyTree
    episode: Array  # [B] int32: each environment's episode id (unique across environments)
    key: PRNGKey  # [B, 2]


def envs_init(task: Task, actor: Actor, key: PRNGKey, n_envs: int) -> EnvsState:
    """``n_envs`` environments, freshly reset."""
    keys = jax.random.split(key, n_envs)

    def one(k):
        k_reset, k_actor, k_next = jax.random.split(k, 3)
        state, obs = task.reset(k_reset)
        return state, obs, actor.init(k_actor, obs), k_next

    state, obs, astate, keys = jax.vmap(one)(keys)
    return EnvsState(state, obs, astate, jnp.arange(n_envs, dtype=jnp.int32), keys)


def run_steps(
    task: Task, actor: Actor, envs: EnvsState, steps: int
) -> tuple[EnvsState, Transition, PyTree]:
    """``steps`` steps of every environment: returns the new state, ``Transition[steps, B]``
    and the actor's extras ``[steps, B, ...]``.

    An environment that terminates or reaches its time limit resets at once (its transition
    keeps the true final ``next_obs``; the next starts from the new episode's first
    observation, with a new episode id). Every transition is real, so all of them may go into a
    buffer.
    """
    ep_len = task.spec.episode_len
    n_envs = envs.obs.shape[0]

    def one(state, obs, astate, ep, key):
        key, k_act, k_reset, k_init = jax.random.split(key, 4)
        action, astate2, extras = actor.act(astate, k_act, obs, state)
        state2, obs2, r, term = task.step(state, action)
        trunc = state2.t >= ep_len
        tr = Transition(obs, action, r, obs2, term, trunc, ep)
        done = term | trunc
        rstate, robs = task.reset(k_reset)
        rastate = actor.init(k_init, robs)
        pick = lambda new, old: jax.tree.map(lambda a, b: jnp.where(done, a, b), new, old)
        state3 = pick(rstate, state2)
        obs3 = jnp.where(done, robs, obs2)
        astate3 = pick(rastate, astate2)
        ep3 = jnp.where(done, ep + n_envs, ep)
        return (state3, obs3, astate3, ep3, key), (tr, extras)

    def body(envs, _):
        out, rec = jax.vmap(one)(envs.task, envs.obs, envs.actor, envs.episode, envs.key)
        return EnvsState(*out), rec

    envs, (trs, extras) = jax.lax.scan(body, envs, None, length=steps)
    return envs, trs, extras


class NonFiniteObservation(RuntimeError):
    """The environment returned a NaN or infinite observation. ``partial`` holds the episode's
    transitions before it (numpy, possibly empty), so a caller can keep them."""

    def __init__(self, message: str, partial: Transition | None = None):
        super().__init__(message)
        self.partial = partial


def first_non_finite(trs: Transition) -> int | None:
    """The first step whose ``next_obs`` is not finite, or None."""
    bad = ~np.all(np.isfinite(np.asarray(trs.next_obs)), axis=-1)
    return int(np.argmax(bad)) if bad.any() else None


def check_finite(trs: Transition, episode_id: int) -> Transition:
    """``trs`` unchanged, or :class:`NonFiniteObservation` carrying the steps before the first
    non-finite observation."""
    t = first_non_finite(trs)
    if t is not None:
        raise NonFiniteObservation(
            f"non-finite observation from the environment in episode {episode_id} at step {t}",
            jax.tree.map(lambda a: np.asarray(a)[:t], trs),
        )
    return trs


def gym_episode(
    env,
    act: Callable,
    actor_state: PyTree,
    key: PRNGKey,
    *,
    episode_id: int = 0,
    on_step: Callable[[], None] | None = None,
) -> tuple[Transition, PyTree]:
    """One episode of a Gymnasium-backed task (``mbrax.tasks.GymTask``) as a Python loop.

    ``act(actor_state, key, obs) -> (action, actor_state)`` is one jitted actor step (or any
    callable). Stops at the first termination or truncation (the time limit); ``on_step`` runs
    after every step (rendering). Returns the transitions (numpy) and the final actor state;
    raises :class:`NonFiniteObservation` (with the steps before) on a NaN observation.
    """
    seed = int(jax.random.randint(key, (), 0, 2**31 - 1))
    obs = env.reset(seed=seed)
    rows = []
    for t in range(env.spec.episode_len):
        key, k = jax.random.split(key)
        action, actor_state = act(actor_state, k, obs)
        action = np.asarray(action, np.float32)
        obs2, r, term, trunc = env.step(action)
        if on_step is not None:
            on_step()
        trunc = bool(trunc) or t == env.spec.episode_len - 1
        if not np.all(np.isfinite(obs2)):
            raise NonFiniteObservation(
                f"non-finite observation from the environment in episode {episode_id} at step {t}",
                _stack(rows, episode_id, env.spec) if rows else None,
            )
        rows.append((obs, action, r, obs2, term, trunc))
        obs = obs2
        if term or trunc:
            break
    return _stack(rows, episode_id, env.spec), actor_state


class GymStepper:
    """One Python-stepped environment (a ``GymTask`` or ``DMCTask``) carried between the calls
    of a training loop that steps it once per agent step.

    ``observe()`` is the observation to act on (starting an episode when none is running);
    ``step(action)`` steps the environment and returns the transition (numpy, no leading axis):
    ``terminated`` as the environment reports it, ``truncated`` at its time limit (or after
    ``spec.episode_len`` steps), and on either the episode ends, the next ``observe()``
    starting a new one with the next episode id. Episodes are seeded from ``seed``. It is not a
    pytree: a checkpoint cannot hold the environment, so a resumed run starts a new episode.
    """

    def __init__(self, env, seed: int, episode: int = 0):
        self.env, self.spec = env, env.spec
        self.rng = np.random.default_rng(seed)
        self.episode = int(episode)  # the id of the running (or next) episode
        self.obs: np.ndarray | None = None
        self.t = 0
        self.key = None  # the acting key of the run that holds it (gym_stepper)
        self.at = 0  # the run's env steps when the stepper was last handed back

    def observe(self) -> np.ndarray:
        if self.obs is None:
            self.obs = np.asarray(self.env.reset(seed=int(self.rng.integers(0, 2**31 - 1))),
                                  np.float32)  # fmt: skip
            self.t = 0
        return self.obs

    def step(self, action) -> Transition:
        obs = self.observe()
        action = np.asarray(action, np.float32).reshape(self.spec.act_dim)
        obs2, r, term, trunc = self.env.step(action)
        self.t += 1
        trunc = bool(trunc) or self.t >= self.spec.episode_len
        obs2 = np.asarray(obs2, np.float32)
        if not np.all(np.isfinite(obs2)):
            raise NonFiniteObservation(f"non-finite observation from the environment in "
                                       f"episode {self.episode} at step {self.t - 1}")  # fmt: skip
        tr = Transition(obs, action, np.float32(r), obs2, np.bool_(term), np.bool_(trunc),
                        np.int32(self.episode))  # fmt: skip
        if term or trunc:
            self.obs, self.episode = None, self.episode + 1
        else:
            self.obs = obs2
        return tr


def gym_stepper(env, key: PRNGKey, env_steps: int, episode: int) -> GymStepper:
    """A :class:`GymStepper` on ``env`` for a run at ``env_steps`` whose state holds ``key``: a
    new episode (the environment cannot be checkpointed, so a resumed run starts one) with the
    id ``episode`` (the one after the run's newest: ``data.buffer.next_episode``), its resets
    seeded and its acting key (``stepper.key``) drawn from ``key`` and ``env_steps``."""
    k = jax.random.fold_in(key, env_steps)
    k_seed, k_act = jax.random.split(k)
    stepper = GymStepper(env, int(jax.random.randint(k_seed, (), 0, 2**31 - 1)), episode)
    stepper.key, stepper.at = k_act, env_steps  # the acting key: step i's is fold_in(key, i)
    return stepper


def run_gym_steps(state, stepper: GymStepper, steps: int, env_steps: int, act, learn):
    """``steps`` steps of ``stepper``'s environment from env step ``env_steps``: per step
    ``act(state, i, obs) -> action`` (one jitted call), the environment stepped in Python,
    then ``learn(state, transition) -> (state, metrics, learned)`` (one jitted call, ``state``
    donated). Returns the state and, like a compiled chunk, the metrics' means over the steps
    that learned (zeros when none did) and the mean reward. The input state is copied first, so
    it stays valid (and no leaf aliases another under donation)."""
    state = jax.tree.map(jnp.copy, state)
    sums, learned, rewards = None, 0, []
    for i in range(steps):
        action = act(state, env_steps + i, stepper.observe())
        tr = stepper.step(np.asarray(action))
        rewards.append(float(tr.reward))
        state, metrics, on = learn(state, tr)
        metrics, on = jax.device_get((metrics, on))
        if sums is None:
            sums = dict.fromkeys(metrics, 0.0)
        if on:
            learned += 1
            for k, v in metrics.items():
                sums[k] += float(v)
    out = {k: v / max(learned, 1) for k, v in (sums or {}).items()}
    out.update(reward=float(np.mean(rewards)) if rewards else 0.0, learned=learned)
    return state, out


def _stack(rows, episode_id, spec) -> Transition:
    col = lambda i, dtype: np.asarray([r[i] for r in rows], dtype)
    return Transition(
        obs=col(0, np.float32).reshape(len(rows), spec.obs_dim),
        action=col(1, np.float32).reshape(len(rows), spec.act_dim),
        reward=col(2, np.float32),
        next_obs=col(3, np.float32).reshape(len(rows), spec.obs_dim),
        terminated=col(4, bool),
        truncated=col(5, bool),
        episode=np.full((len(rows),), episode_id, np.int32),
    )


__all__ = [
    "Actor",
    "EnvsState",
    "Episode",
    "GymStepper",
    "NonFiniteObservation",
    "actor",
    "check_finite",
    "envs_init",
    "episode",
    "first_non_finite",
    "gym_episode",
    "gym_stepper",
    "run_gym_steps",
    "run_steps",
    "sequence_actor",
    "uniform_actor",
]
