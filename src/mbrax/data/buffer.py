"""A fixed-capacity replay buffer of transitions, with a validity mask.

The buffer is a NamedTuple of arrays with a leading capacity axis ``C``; a ring overwrites the
oldest entries once full. Fixed shapes mean a model fit over a growing dataset compiles once.
Every transition keeps its episode id and the ``terminated``/``truncated`` flags, so
contiguous sequences can be sampled (for multi-step losses and, later, latent models).
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mbrax.data.files import save_npz
from mbrax.types import Array, PRNGKey, Transition


class ReplayBuffer(NamedTuple):
    data: Transition  # each field with leading axis [C]
    size: Array  # int32: number of valid entries (<= C)
    ptr: Array  # int32: where the next transition goes

    @property
    def capacity(self) -> int:
        return self.data.obs.shape[0]


def buffer_init(capacity: int, obs_dim: int, act_dim: int) -> ReplayBuffer:
    """An empty buffer for ``capacity`` transitions."""
    if capacity <= 0:
        raise ValueError(f"buffer capacity must be positive, got {capacity}")
    c = capacity
    data = Transition(
        obs=jnp.zeros((c, obs_dim), jnp.float32),
        action=jnp.zeros((c, act_dim), jnp.float32),
        reward=jnp.zeros((c,), jnp.float32),
        next_obs=jnp.zeros((c, obs_dim), jnp.float32),
        terminated=jnp.zeros((c,), bool),
        truncated=jnp.zeros((c,), bool),
        episode=jnp.full((c,), -1, jnp.int32),
    )
    return ReplayBuffer(data=data, size=jnp.zeros((), jnp.int32), ptr=jnp.zeros((), jnp.int32))


@jax.jit
def buffer_add(buf: ReplayBuffer, batch: Transition) -> ReplayBuffer:
    """Append a batch of transitions (leading axis [T], in time order)."""
    c = buf.data.obs.shape[0]
    t = batch.obs.shape[0]
    idx = (buf.ptr + jnp.arange(t)) % c
    data = jax.tree.map(lambda d, b: d.at[idx].set(b.astype(d.dtype)), buf.data, batch)
    return ReplayBuffer(
        data=data,
        size=jnp.minimum(buf.size + t, c).astype(jnp.int32),
        ptr=((buf.ptr + t) % c).astype(jnp.int32),
    )


def buffer_grow(buf: ReplayBuffer, capacity: int) -> ReplayBuffer:
    """The same transitions, oldest first, in a buffer of a larger ``capacity``."""
    if capacity < buf.capacity:
        raise ValueError(f"cannot shrink a buffer of {buf.capacity} to {capacity}")
    n = int(buf.size)
    order = (int(buf.ptr) - n + np.arange(n)) % buf.capacity
    new = buffer_init(capacity, buf.data.obs.shape[-1], buf.data.action.shape[-1])
    data = jax.tree.map(lambda d, old: d.at[:n].set(jnp.asarray(old)[order]), new.data, buf.data)
    return ReplayBuffer(data, jnp.asarray(n, jnp.int32), jnp.asarray(n % capacity, jnp.int32))


def valid_mask(buf: ReplayBuffer) -> Array:
    """[C] bool: which entries hold data."""
    return jnp.arange(buf.capacity) < buf.size


def sequence_starts(buf: ReplayBuffer, length: int) -> Array:
    """[C] bool: entries that begin a run of ``length`` transitions of one episode, in order,
    with no termination or truncation before the last of them."""
    c = buf.capacity
    d = buf.data
    i = jnp.arange(c)
    age = (i - (buf.ptr - buf.size)) % c  # 0 = oldest valid entry
    idx = (i[:, None] + jnp.arange(length)[None, :]) % c  # [C, length]
    in_order = age + length <= buf.size
    same_episode = jnp.all(d.episode[idx] == d.episode[:, None], axis=1)
    ended = (d.terminated | d.truncated)[idx[:, :-1]]
    return in_order & same_episode & ~jnp.any(ended, axis=1)


def episode_transitions(buf: ReplayBuffer, episode: int) -> Transition:
    """The valid transitions of episode ``episode`` (numpy, fields [T, ...], in time order)."""
    n, c = int(buf.size), buf.capacity
    order = (int(buf.ptr) - n + np.arange(n)) % c  # oldest first
    keep = order[np.asarray(buf.data.episode)[order] == episode]
    return jax.tree.map(lambda x: np.asarray(x)[keep], buf.data)


def next_episode(buf: ReplayBuffer) -> int:
    """The id after that of the newest transition's episode (0 for an empty buffer)."""
    if not int(buf.size):
        return 0
    return int(buf.data.episode[(int(buf.ptr) - 1) % buf.capacity]) + 1


def sample_transitions(buf: ReplayBuffer, key: PRNGKey, batch_size: int) -> Transition:
    """``batch_size`` transitions drawn uniformly (with replacement) from the valid entries."""
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buf.size, 1))
    # valid entries are [0, size) before the ring fills, and everything after.
    return jax.tree.map(lambda x: x[idx], buf.data)


def sample_sequences(buf: ReplayBuffer, key: PRNGKey, batch_size: int, length: int) -> Transition:
    """``batch_size`` sequences of ``length`` consecutive transitions of one episode.

    Returns a Transition whose fields have leading axes [batch_size, length]. Requires at least
    one valid start (check ``sequence_starts(buf, length).any()`` first).
    """
    starts = sequence_starts(buf, length)
    logits = jnp.where(starts, 0.0, -jnp.inf)
    s = jax.random.categorical(key, logits, shape=(batch_size,))
    idx = (s[:, None] + jnp.arange(length)[None, :]) % buf.capacity
    return jax.tree.map(lambda x: x[idx], buf.data)


def save_buffer(buf: ReplayBuffer, path: str | Path) -> None:
    """Write the buffer to ``path`` (.npz) atomically: a temporary file, then a rename."""
    arrays = {f"data_{k}": np.asarray(v) for k, v in buf.data._asdict().items()}
    arrays["size"] = np.asarray(buf.size)
    arrays["ptr"] = np.asarray(buf.ptr)
    save_npz(path, arrays)


def load_buffer(path: str | Path) -> ReplayBuffer:
    with np.load(path) as z:
        data = Transition(**{k: jnp.asarray(z[f"data_{k}"]) for k in Transition._fields})
        return ReplayBuffer(data=data, size=jnp.asarray(z["size"]), ptr=jnp.asarray(z["ptr"]))
