"""MuZero's replay of whole real episodes (:class:`EpisodeReplay`) with the search's targets:
observations, action indices, rewards, the search's policy targets and root values, in a ring of
episodes that can grow; and the reward unit the networks learn in (:func:`reward_unit`)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mbrax import acting
from mbrax.types import Array


class EpisodeReplay(NamedTuple):
    """Whole real episodes in a ring of ``C`` (time axis ``T = episode_len``)."""

    obs: Array  # [C, T + 1, D]: before every step, and after the last
    action: Array  # [C, T] int32
    reward: Array  # [C, T]
    policy: Array  # [C, T, N]: the search's policy target
    value: Array  # [C, T]: the search's root value
    length: Array  # [C] int32: valid steps (through the terminal one)
    terminal: Array  # [C] bool: the episode ended by a termination
    count: Array  # int32 []: episodes added


def replay_init(capacity: int, t: int, obs_dim: int, n: int) -> EpisodeReplay:
    z = lambda *shape: jnp.zeros(shape, jnp.float32)
    return EpisodeReplay(z(capacity, t + 1, obs_dim), jnp.zeros((capacity, t), jnp.int32),
                         z(capacity, t), z(capacity, t, n), z(capacity, t),
                         jnp.zeros(capacity, jnp.int32), jnp.zeros(capacity, bool),
                         jnp.zeros((), jnp.int32))  # fmt: skip


def replay_grow(rep: EpisodeReplay, capacity: int) -> EpisodeReplay:
    """``rep`` in a larger ring, oldest episode first (nothing lost when it had not wrapped)."""
    old, n = rep.length.shape[0], int(min(int(rep.count), rep.length.shape[0]))
    order = (int(rep.count) - n + np.arange(n)) % old
    new = replay_init(capacity, rep.action.shape[1], rep.obs.shape[2], rep.policy.shape[2])
    fields = [getattr(new, f).at[:n].set(getattr(rep, f)[order]) for f in rep._fields[:-1]]
    return EpisodeReplay(*fields, count=jnp.asarray(n, jnp.int32))


def replay_add(rep: EpisodeReplay, ep: acting.Episode) -> EpisodeReplay:
    """Add one episode of :meth:`MuZero.episode_fn` (jit-able)."""
    i = rep.count % rep.length.shape[0]
    trs, (policy, value) = ep.transitions, ep.extras
    obs = jnp.concatenate([trs.obs, trs.next_obs[-1:]], axis=0)
    length = jnp.sum(ep.valid).astype(jnp.int32)
    terminal = jnp.any(trs.terminated & ep.valid)
    act = jnp.round(trs.action[:, 0]).astype(jnp.int32)
    put = lambda a, x: a.at[i].set(x)
    return EpisodeReplay(put(rep.obs, obs), put(rep.action, act), put(rep.reward, trs.reward),
                         put(rep.policy, policy), put(rep.value, value),
                         put(rep.length, length), put(rep.terminal, terminal),
                         rep.count + 1)  # fmt: skip


_replay_add = jax.jit(replay_add)


def reward_unit(rep: EpisodeReplay) -> Array:
    """The standard deviation of the rewards of the replay's valid steps; where the rewards are
    (nearly) constant, as CartPole's 1 a step, the standard deviation says nothing of their scale
    and their root mean square is the unit instead (at least 1e-4 either way)."""
    stored = jnp.arange(rep.length.shape[0]) < rep.count
    mask = (jnp.arange(rep.reward.shape[1])[None] < rep.length[:, None]) & stored[:, None]
    n = jnp.maximum(jnp.sum(mask), 1)
    mean = jnp.sum(rep.reward * mask) / n
    std = jnp.sqrt(jnp.sum(((rep.reward - mean) * mask) ** 2) / n)
    rms = jnp.sqrt(jnp.sum((rep.reward * mask) ** 2) / n)
    return jnp.maximum(jnp.where(std > 1e-3 * rms, std, rms), 1e-4)


__all__ = ["EpisodeReplay", "replay_add", "replay_grow", "replay_init", "reward_unit"]
