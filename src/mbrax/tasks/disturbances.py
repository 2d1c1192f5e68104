"""Disturbances of a task, as safe-control-gym tests its controllers: impulses, steps and white
noise on the observations, the actions or the dynamics.

``disturbed(task, Disturbance(...), ...)`` returns a :class:`~mbrax.tasks.base.Task` with the
same contract whose ``step`` (and ``reset``, for the observation channel) adds the
disturbances; its ``dynamics``, ``observe``, ``reward``, ``constraints`` and ``barrier`` stay
the nominal ones, so an oracle planner or a safety filter that models the task does not know
about them. The step counter and the noise key are the task state's own ``t`` and ``key``
(``TaskState``), so a disturbed task stays pure, jit- and vmap-able, and works inside
``mbrax.acting.episode``; the noise of a step is drawn from ``fold_in(state.key, ...)``, which
leaves the task's own noise stream as it was and makes the disturbance reproducible from the
episode's key.

A disturbance of step ``t`` (``t = state.t``, the transition from ``x_t`` to ``x_{t+1}``) is

* ``impulse``: ``magnitude`` at ``t == t0``, zero otherwise (one kick);
* ``step``: ``magnitude`` for every ``t >= t0`` (a constant offset, e.g. a constant push);
* ``noise``: ``magnitude * N(0, I)`` for every ``t >= t0`` (white noise of std ``magnitude``);

on the dimensions ``dims`` (all when None) of one channel:

* ``dynamics``: added to the next physical state ``x_{t+1}`` (on velocities it is a push, a
  force times dt over the mass); the observation, reward and termination of the step are those
  of the disturbed state;
* ``action``: added to the applied action, which stays within the actuator's bounds: the
  command is clipped, the disturbance added, and the sum clipped again;
* ``observation``: added to what the controller observes (the reward, termination and
  constraints still see the true state). The observation ``o_t`` carries the disturbance of
  index ``t``: the reset's ``o_0`` that of 0, the observation a step returns that of
  ``t + 1``.

``magnitude`` is a scalar or one value per dim, and may be a traced array (sweep it with
``jax.vmap``); ``kind``, ``channel`` and ``dims`` are static.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from mbrax.tasks.base import Task, TaskState
from mbrax.types import Array

KINDS = ("none", "impulse", "step", "noise")
CHANNELS = ("dynamics", "action", "observation")


class Disturbance(NamedTuple):
    """One disturbance: its ``kind`` (none, impulse, step, noise), ``channel`` (dynamics, action,
    observation), ``magnitude`` (kick or offset size; noise std), first step ``t0`` and the
    ``dims`` of the channel it acts on (None: all). See the module docstring."""

    kind: str = "none"
    channel: str = "dynamics"
    magnitude: float | Array = 0.0
    t0: int | Array = 0
    dims: tuple[int, ...] | None = None


def _check(d: Disturbance) -> None:
    if d.kind not in KINDS:
        raise ValueError(f"unknown disturbance kind '{d.kind}'; choose one of {', '.join(KINDS)}")
    if d.channel not in CHANNELS:
        raise ValueError(
            f"unknown disturbance channel '{d.channel}'; choose one of {', '.join(CHANNELS)}"
        )


def _value(d: Disturbance, t: Array, key: Array, size: int, salt: int) -> Array:
    """The disturbance of step (or observation index) ``t`` on a channel of ``size`` dims."""
    dims = tuple(range(size)) if d.dims is None else tuple(d.dims)
    if any(not -size <= i < size for i in dims):
        raise ValueError(f"disturbance dims {dims} out of range for a channel of {size} dims")
    mag = jnp.broadcast_to(jnp.asarray(d.magnitude, jnp.float32), (len(dims),))
    if d.kind == "impulse":
        w = jnp.where(t == d.t0, mag, 0.0)
    elif d.kind == "step":
        w = jnp.where(t >= d.t0, mag, 0.0)
    else:  # noise
        z = jax.random.normal(jax.random.fold_in(key, salt), (len(dims),))
        w = jnp.where(t >= d.t0, mag * z, 0.0)
    return jnp.zeros((size,), jnp.float32).at[jnp.asarray(dims)].set(w)


def _sum(ds, channel: str, t: Array, key: Array, size: int, dtype) -> Array:
    """The sum of the disturbances on ``channel`` (each noise with its own stream)."""
    total = jnp.zeros((size,), dtype)
    for i, d in enumerate(ds):
        if d.channel == channel:
            # a stream per disturbance and channel use (o_0 at reset is drawn from another key)
            total = total + _value(d, t, key, size, 1000 + i).astype(dtype)
    return total


def disturbed(task: Task, *disturbances: Disturbance) -> Task:
    """``task`` with ``disturbances`` added to its ``step`` (see the module docstring).

    With no disturbance, or only ``kind='none'`` ones, the task itself is returned unchanged.
    """
    ds = tuple(d for d in disturbances if d is not None)
    for d in ds:
        _check(d)
    ds = tuple(d for d in ds if d.kind != "none")
    if not ds:
        return task
    has = {c: any(d.channel == c for d in ds) for c in CHANNELS}
    spec = task.spec
    low = jnp.asarray(spec.act_low, jnp.float32)
    high = jnp.asarray(spec.act_high, jnp.float32)
    inner_reset, inner_step, observe = task.reset, task.step, task.observe

    def obs_key(key: Array) -> Array:
        return jax.random.fold_in(key, 0x0B5)

    def reset(key):
        state, obs = inner_reset(key)
        if has["observation"]:
            w = _sum(ds, "observation", state.t, obs_key(state.key), obs.shape[-1], obs.dtype)
            obs = obs + w
        return state, obs

    def step(state: TaskState, action: Array):
        key = jax.random.fold_in(state.key, 0xD15)  # this step's disturbance key
        if has["action"]:
            a = jnp.clip(action, low, high)
            w = _sum(ds, "action", state.t, jax.random.fold_in(key, 1), a.shape[-1], a.dtype)
            action = jnp.clip(a + w, low, high)
        state2, obs2, r, done = inner_step(state, action)
        if has["dynamics"]:
            x_in = state2.x
            w = _sum(ds, "dynamics", state.t, jax.random.fold_in(key, 2), x_in.shape[-1],
                     x_in.dtype)  # fmt: skip
            x2 = x_in + w
            clean = observe(x2)
            # the task's own observation noise is kept: obs2 - observe(x_in)
            obs2 = clean + (obs2 - observe(x_in))
            r = task.reward(observe(state.x), jnp.clip(action, low, high), clean)
            done = task.terminated(clean)
            state2 = state2._replace(x=x2)
        if has["observation"]:
            w = _sum(ds, "observation", state2.t, obs_key(state2.key), obs2.shape[-1],
                     obs2.dtype)  # fmt: skip
            obs2 = obs2 + w
        return state2, obs2, r, done

    return task._replace(reset=reset, step=step)


def parse_disturbance(text: str) -> Disturbance:
    """A disturbance from ``kind:channel:magnitude[:t0[:dim,dim...]]``, e.g.
    ``step:dynamics:0.01:20:1`` (a push of 0.01 on state dim 1 from step 20 on)."""
    parts = text.split(":")
    if len(parts) < 3 or len(parts) > 5:
        raise ValueError(f"disturbance '{text}': expected kind:channel:magnitude[:t0[:dim,dim...]]")
    t0 = int(parts[3]) if len(parts) > 3 and parts[3] else 0
    dims = tuple(int(i) for i in parts[4].split(",")) if len(parts) > 4 else None
    d = Disturbance(parts[0], parts[1], float(parts[2]), t0, dims)
    _check(d)
    return d
