"""Excitation signals for system identification: ``signal(key, length, act_dim, ...) -> [T, A]``.

Every signal lies within [-amplitude, amplitude] (amplitude <= 1 keeps it in the normalised
action box [-1, 1]); the action dimensions get independent draws.

* :func:`random_steps`: piecewise constant, random levels held for random times. Rich in low
  frequencies and in amplitude; the default for nonlinear systems.
* :func:`chirp`: a sine whose frequency sweeps from ``f0`` to ``f1`` (linear or exponential).
* :func:`prbs`: a maximal-length pseudo-random binary sequence from a linear feedback shift
  register, each bit held for ``hold`` steps; flat spectrum up to about 1 / (hold dt).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from mbrax.types import Array, PRNGKey

# Feedback taps (1-based bit positions) of maximal-length Fibonacci LFSRs, by register order.
_PRBS_TAPS = {
    2: (2, 1),
    3: (3, 2),
    4: (4, 3),
    5: (5, 3),
    6: (6, 5),
    7: (7, 6),
    8: (8, 6, 5, 4),
    9: (9, 5),
    10: (10, 7),
    11: (11, 9),
    12: (12, 11, 10, 4),
    13: (13, 12, 11, 8),
    14: (14, 13, 12, 2),
    15: (15, 14),
    16: (16, 15, 13, 4),
}


@partial(jax.jit, static_argnames=("length", "act_dim", "min_hold", "max_hold"))
def random_steps(
    key: PRNGKey,
    length: int,
    act_dim: int,
    *,
    min_hold: int = 5,
    max_hold: int = 20,
    amplitude: float = 1.0,
) -> Array:
    """Piecewise constant: levels uniform in [-amplitude, amplitude], each held for a number
    of steps drawn uniformly from [min_hold, max_hold]."""
    if not 1 <= min_hold <= max_hold:
        raise ValueError(f"need 1 <= min_hold <= max_hold, got {min_hold}, {max_hold}")
    n_seg = length // min_hold + 1
    k_hold, k_level = jax.random.split(key)
    span = max_hold - min_hold + 1  # hold ~ uniform on {min_hold, ..., max_hold}
    draw = jax.random.uniform(k_hold, (act_dim, n_seg))
    holds = min_hold + jnp.minimum(jnp.floor(draw * span).astype(jnp.int32), span - 1)
    levels = jax.random.uniform(k_level, (act_dim, n_seg), minval=-amplitude, maxval=amplitude)
    ends = jnp.cumsum(holds, axis=1)  # [A, n_seg]: the step at which each segment ends
    # segment index at step t = number of segment ends <= t (a scatter and a cumsum)
    marks = jax.vmap(lambda e: jnp.zeros((length,), jnp.int32).at[e].add(1, mode="drop"))(ends)
    seg = jnp.cumsum(marks, axis=1)  # [A, T]
    return jnp.take_along_axis(levels, seg, axis=1).T


@partial(jax.jit, static_argnames=("length", "act_dim", "dt", "f0", "f1", "sweep"))
def chirp(
    key: PRNGKey,
    length: int,
    act_dim: int,
    *,
    dt: float = 0.05,
    f0: float = 0.1,
    f1: float = 2.0,
    amplitude: float = 1.0,
    sweep: str = "linear",
) -> Array:
    """A frequency sweep from f0 to f1 Hz over ``length`` steps of ``dt``, a random phase per
    action dimension. ``sweep`` is ``"linear"`` or ``"exponential"``."""
    t = jnp.arange(length) * dt
    duration = max(length * dt, dt)
    if sweep == "linear":
        phase = 2.0 * jnp.pi * (f0 * t + 0.5 * (f1 - f0) * t**2 / duration)
    elif sweep == "exponential":
        if f0 <= 0 or f1 <= 0:
            raise ValueError("an exponential sweep needs positive frequencies")
        k = (f1 / f0) ** (1.0 / duration)
        phase = 2.0 * jnp.pi * f0 * (k**t - 1.0) / jnp.log(k) if f1 != f0 else 2 * jnp.pi * f0 * t
    else:
        raise ValueError(f"unknown sweep '{sweep}'; choose 'linear' or 'exponential'")
    offset = jax.random.uniform(key, (act_dim,), minval=0.0, maxval=2.0 * jnp.pi)
    return amplitude * jnp.sin(phase[:, None] + offset[None, :])


def prbs(
    key: PRNGKey,
    length: int,
    act_dim: int,
    *,
    hold: int = 1,
    order: int | None = None,
    amplitude: float = 1.0,
) -> Array:
    """A maximal-length pseudo-random binary sequence of +-amplitude, each bit held ``hold``
    steps. ``order`` is the shift-register length (period 2^order - 1 bits); by default the
    smallest whose period covers the signal. The key picks the register's (nonzero) seed."""
    if hold < 1:
        raise ValueError(f"hold must be >= 1, got {hold}")
    return _prbs(key, length, act_dim, hold, order, amplitude)


@partial(jax.jit, static_argnums=(1, 2, 3, 4))
def _prbs(key, length, act_dim, hold, order, amplitude):
    n_bits = -(-length // hold)
    if order is None:
        order = next((n for n in sorted(_PRBS_TAPS) if 2**n - 1 >= n_bits), max(_PRBS_TAPS))
    if order not in _PRBS_TAPS:
        raise ValueError(f"PRBS order must be in {min(_PRBS_TAPS)}..{max(_PRBS_TAPS)}")
    taps = _PRBS_TAPS[order]
    seeds = jax.random.randint(key, (act_dim,), 1, 2**order, dtype=jnp.int32)

    def lfsr(seed):
        def shift(reg, _):
            fb = jnp.zeros((), jnp.int32)
            for tap in taps:
                fb = fb ^ ((reg >> (order - tap)) & 1)
            out = reg & 1
            reg = (reg >> 1) | (fb << (order - 1))
            return reg, out

        _, bits = jax.lax.scan(shift, seed, None, length=n_bits)
        return bits

    bits = jax.vmap(lfsr)(seeds)  # [A, n_bits]
    signal = amplitude * (2.0 * bits.astype(jnp.float32) - 1.0)
    return jnp.repeat(signal, hold, axis=1)[:, :length].T


__all__ = ["chirp", "prbs", "random_steps"]
