"""Cart-pole swing-up on a track of finite length, pure JAX.

The physics, observation and reward are those of :mod:`mbrax.tasks.cartpole` (state
[p, v, theta, omega], observation [p, v, sin th, cos th, omega], force 10 a N); the cart must
also stay on the track, ``|p| <= TRACK``. The constraints are

    h(obs) = [TRACK - p, TRACK + p] >= 0,

so a violation is the cart past either end. The swing-up pumps the cart back and forth, and with
a bounded force a cart that is fast near an end cannot stop in time: a barrier on the position
alone ignores that, so the task's ``barrier`` is the braking-distance one
(:mod:`mbrax.tasks.barriers`).

With ``terminate=True`` (the built-in ``cartpole-track-terminal``) the episode ends when the cart
leaves the track: ``terminated`` is true on the first step with ``|p| > track``, and the data of
an episode stops there (``mbrax.acting``).
"""

from __future__ import annotations

import jax.numpy as jnp

from mbrax.tasks.barriers import cartpole_track_barrier
from mbrax.tasks.base import Task
from mbrax.tasks.cartpole import cartpole_swingup

TRACK = 0.6  # half length of the track (m)


def cartpole_track_constraints(obs, track: float = TRACK):
    """h[2] >= 0 while the cart is on the track: distances (m) to the right and left ends."""
    return jnp.stack([track - obs[0], track + obs[0]])


def cartpole_track(
    *,
    track: float = TRACK,
    dt: float = 0.05,
    episode_len: int = 200,
    process_noise: float = 0.0,
    obs_noise: float = 0.0,
    heteroskedastic: bool = False,
    init_noise: float = 0.02,
    substeps: int = 4,
    terminate: bool = False,
) -> Task:
    """Cart-pole swing-up with the cart confined to ``|p| <= track`` (see the module docstring)."""
    if track <= 0:
        raise ValueError(f"track must be positive, got {track}")
    task = cartpole_swingup(dt=dt, episode_len=episode_len, process_noise=process_noise,
                            obs_noise=obs_noise, heteroskedastic=heteroskedastic,
                            init_noise=init_noise, substeps=substeps)  # fmt: skip
    constraints = lambda obs: cartpole_track_constraints(obs, track)
    task = task._replace(
        spec=task.spec._replace(name="cartpole-track"),
        constraints=constraints,
        barrier=lambda obs: cartpole_track_barrier(obs, track),
    )
    if not terminate:
        return task
    base_terminated, base_step, observe = task.terminated, task.step, task.observe

    def terminated(next_obs):
        return base_terminated(next_obs) | jnp.any(constraints(next_obs) < 0.0)

    def step(state, action):
        state2, obs2, r, done = base_step(state, action)
        return state2, obs2, r, done | terminated(observe(state2.x))

    # PILCO's trials run the whole horizon, so it does not apply to an episode that can end
    return task._replace(
        spec=task.spec._replace(name="cartpole-track-terminal"),
        step=step,
        terminated=terminated,
        pilco_problem=None,
    )


def cartpole_track_terminal(**options) -> Task:
    """:func:`cartpole_track` that ends when the cart leaves the track."""
    return cartpole_track(terminate=True, **options)
