"""What the agents on a latent world model (PlaNet, Dreamer) share: the observation a task gives,
the replay of its whole episodes, and the acting state that filters the model state.

The replay holds every episode of a run (``episodes * (T + 1)`` steps, :func:`replay_for`), so
it never wraps and an extended run grows it by copying (:func:`grow_replay`). An agent's actor
carries ``LatentActing(s, a_prev, first)`` and filters ``s_t = filter(s_(t-1), a_(t-1), o_t)``
before it acts (:func:`filtered`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from mbrax.data.sequence import SequenceBuffer, sequence_init
from mbrax.models.latent.rssm import RSSMConfig, initial_state
from mbrax.models.latent.world_model import WorldModel, filter_step
from mbrax.tasks.base import Task
from mbrax.tasks.repeat import action_repeat
from mbrax.types import Array


def observation_of(task: Task) -> tuple[tuple[int, ...], jnp.dtype]:
    """The shape and dtype of what ``task`` returns as its observation (a frame, a
    measurement or the state vector). ValueError, one line, for neither a vector nor a
    uint8 frame ``[H, W, C]``."""
    obs = jax.eval_shape(task.reset, jax.random.PRNGKey(0))[1]
    shape = tuple(obs.shape)
    if len(shape) not in (1, 3):
        raise ValueError(f"a world model observes vectors or frames [H, W, C], got {shape}")
    if len(shape) == 3 and obs.dtype != jnp.uint8:
        raise ValueError(f"frames must be uint8, got {obs.dtype}")
    return shape, (jnp.uint8 if len(shape) == 3 else jnp.float32)


def rssm_config(cfg, obs_shape: tuple[int, ...], act_dim: int) -> RSSMConfig:
    """The world model's config from an agent's config ``cfg`` (its fields latent, deter,
    stoch, classes, hidden, depth, min_std, free_nats, kl_balance, kl_scale)."""
    names = ("latent", "deter", "stoch", "classes", "hidden", "depth", "min_std", "free_nats",
             "kl_balance", "kl_scale")  # fmt: skip
    return RSSMConfig(obs_shape, act_dim, **{n: getattr(cfg, n) for n in names})


def agent_task(task: Task, cfg, agent: str) -> tuple[Task, RSSMConfig, bool]:
    """``(task, rssm, pixels)`` of an agent on a world model: ``task`` under the config's
    ``action_repeat``, the world model's config for its observations, and whether they are
    frames. ValueError, one line, for a task that is not a pure-JAX one."""
    if not isinstance(task, Task):
        raise ValueError(f"{agent} runs on the built-in pure-JAX tasks; '{task.spec.name}' "
                         "is a Gymnasium task")  # fmt: skip
    task = action_repeat(task, cfg.action_repeat)
    obs_shape, _ = observation_of(task)
    return task, rssm_config(cfg, obs_shape, task.spec.act_dim), len(obs_shape) == 3


def replay_for(task: Task, episodes: int) -> SequenceBuffer:
    """An empty replay with room for ``episodes`` whole episodes of ``task``."""
    shape, dtype = observation_of(task)
    return sequence_init(episodes * (task.spec.episode_len + 1), shape, task.spec.act_dim, dtype)


def grow_replay(buf: SequenceBuffer, like: SequenceBuffer) -> SequenceBuffer:
    """``buf``'s stored steps in an empty replay ``like`` of another capacity (as many as fit;
    the replay never wrapped)."""
    n = min(buf.capacity, like.capacity)
    steps = jax.tree.map(lambda f, o: f.at[:n].set(o[:n]), like.steps, buf.steps)
    size = jnp.minimum(buf.size, n)
    return SequenceBuffer(steps, size, size % like.capacity)


class LatentActing(NamedTuple):
    """What an actor on a world model carries: the model state, its last action, whether
    the next observation is an episode's first."""

    s: Array  # [D]
    a_prev: Array  # [A]
    first: Array  # bool []


def acting_init(cfg: RSSMConfig) -> LatentActing:
    return LatentActing(initial_state(cfg), jnp.zeros(cfg.act_dim, jnp.float32),
                        jnp.ones((), bool))  # fmt: skip


def filtered(wm: WorldModel, st: LatentActing, obs: Array) -> Array:
    """``s_t[D]``: the posterior's mode after ``o_t``."""
    return filter_step(wm, st.s, st.a_prev, obs, st.first)


__all__ = ["LatentActing", "acting_init", "agent_task", "filtered", "grow_replay", "observation_of",
           "replay_for", "rssm_config"]  # fmt: skip
