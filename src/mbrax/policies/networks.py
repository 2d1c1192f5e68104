"""The actor and critic networks of off-policy actor-critic learners (SAC, and MBPO after it).

* The actor is an :class:`~mbrax.models.nn.MLP` ``obs[D] -> [mean[A], log_std[A]]`` of a
  diagonal Gaussian over pre-squash actions ``u``; the action is ``a = c + s tanh(u)`` with
  ``c, s`` the centre and half-width of the task's action bounds, so it always lies inside
  them. ``log_std`` is clipped to ``[log_std_min, log_std_max]``.
* Its log-density follows from the change of variables ``u -> a``:
  ``log pi(a) = sum_i [log N(u_i; mean_i, std_i) - log(1 - tanh(u_i)^2) - log s_i]``, with
  ``log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2 u))`` (stable for large ``|u|``). The
  ``log s`` term makes it a density in the task's action units (zero for bounds ``[-1, 1]``).
* The twin critics are one MLP module ``[obs[D], a~[A]] -> q[1]`` with a leading axis of 2 on
  every leaf (``a~ = (a - c) / s`` in ``[-1, 1]``), called per member under ``jax.vmap``.

Every function is for one observation, or a batch where the name says so; all are jit-able.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp

from mbrax.models.nn import MLP, mlp
from mbrax.types import Array, PRNGKey

_LOG_2 = math.log(2.0)
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def bounds_centre_scale(low, high) -> tuple[Array, Array]:
    """The centre ``c`` and half-width ``s`` of the action box ``[low, high]``."""
    low = jnp.asarray(low, jnp.float32)
    high = jnp.asarray(high, jnp.float32)
    return 0.5 * (high + low), 0.5 * (high - low)


def actor_init(key: PRNGKey, obs_dim: int, act_dim: int, hidden, activation: str) -> MLP:
    """The actor MLP ``obs[D] -> [mean[A], log_std[A]]``."""
    return mlp(key, (obs_dim, *hidden, 2 * act_dim), activation)


def twin_critic_init(key: PRNGKey, obs_dim: int, act_dim: int, hidden, activation: str) -> MLP:
    """Two critic MLPs ``[obs, a~] -> q[1]`` as one module with a leading axis of 2."""
    sizes = (obs_dim + act_dim, *hidden, 1)
    return eqx.filter_vmap(lambda k: mlp(k, sizes, activation))(jax.random.split(key, 2))


def gaussian(net: MLP, obs: Array, log_std_min: float, log_std_max: float):
    """``(mean[A], log_std[A])`` of the pre-squash Gaussian at ``obs``."""
    out = net(obs)
    mean, log_std = jnp.split(out, 2)
    return mean, jnp.clip(log_std, log_std_min, log_std_max)


def _log_prob_u(u: Array, mean: Array, log_std: Array, scale: Array) -> Array:
    z = (u - mean) * jnp.exp(-log_std)
    log_normal = -0.5 * z**2 - log_std - _HALF_LOG_2PI
    log_det = 2.0 * (_LOG_2 - u - jax.nn.softplus(-2.0 * u)) + jnp.log(scale)
    return jnp.sum(log_normal - log_det)


def squashed_sample(key: PRNGKey, mean: Array, log_std: Array, low, high):
    """An action ``a[A]`` drawn from the squashed Gaussian and its log-density ``log pi(a)``
    (reparameterised: differentiable in ``mean`` and ``log_std``)."""
    centre, scale = bounds_centre_scale(low, high)
    u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)
    return centre + scale * jnp.tanh(u), _log_prob_u(u, mean, log_std, scale)


def squashed_log_prob(action: Array, mean: Array, log_std: Array, low, high) -> Array:
    """``log pi(action)`` of an action strictly inside the bounds (by inverting the squash)."""
    centre, scale = bounds_centre_scale(low, high)
    y = jnp.clip((action - centre) / scale, -1.0 + 1e-6, 1.0 - 1e-6)
    return _log_prob_u(jnp.arctanh(y), mean, log_std, scale)


def squashed_mode(mean: Array, low, high) -> Array:
    """The deterministic action ``c + s tanh(mean)`` (evaluation)."""
    centre, scale = bounds_centre_scale(low, high)
    return centre + scale * jnp.tanh(mean)


def twin_q(critic: MLP, obs: Array, action: Array, low, high) -> Array:
    """``q[2, N]`` of both critics for a batch ``obs[N, D]``, ``action[N, A]`` (task units)."""
    centre, scale = bounds_centre_scale(low, high)
    x = jnp.concatenate([obs, (action - centre) / scale], axis=-1)
    return jax.vmap(lambda c: jax.vmap(c)(x)[:, 0])(critic)


__all__ = [
    "actor_init",
    "bounds_centre_scale",
    "gaussian",
    "squashed_log_prob",
    "squashed_mode",
    "squashed_sample",
    "twin_critic_init",
    "twin_q",
]
