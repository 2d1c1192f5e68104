"""The braking-distance barriers of the built-in tasks with constraints (their ``barrier`` field).

A task declares its constraints ``h(obs) >= 0`` (``Task.constraints``): they define what a
violation is. A filter needs more than that when the constraint has relative degree two and the
input is bounded: a cart at the end of its track moving outwards satisfies ``p <= P`` now and
cannot be kept there, so a filter on the position alone becomes infeasible. The barriers here
shrink the constraint set to states from which full braking stops in time:

    h_brake(x) = (limit - q) - v |v| / (2 a_brake)

for a position ``q`` with velocity ``v`` and a deceleration ``a_brake`` that the bounded input
can always produce. ``h_brake >= 0`` implies ``q <= limit``; under full braking
``dh/dt = -v - |v| qdd / a_brake >= 0`` whenever ``qdd <= -a_brake`` (for ``v > 0``), so the
continuous barrier condition is feasible everywhere, for any class-K gain.

Cart-pole: the cart's own acceleration depends on the pole (its reaction ``2 m l w^2 sin th``
can cancel most of the 10 N force when the pole spins fast), but the horizontal momentum of
cart and pole together changes only by the external force, ``d/dt ((M + m) v_c) = F - b v``,
with the centre of mass ``x_c = p + d sin th`` (``d = m l / (2 (M + m))``) and
``v_c = v + d w cos th``. So the barrier is put on the centre of mass, with
``a_brake < F_max / (M + m)``, and on a track shortened by ``d`` (``|p - x_c| <= d``).
"""

from __future__ import annotations

import jax.numpy as jnp

from mbrax.tasks import cartpole as cp
from mbrax.types import Array

# centre-of-mass offset of the pole pivot and the deceleration full force always gives it
CARTPOLE_COM_OFFSET = cp.POLE_MASS * cp.POLE_LENGTH / (2.0 * (cp.CART_MASS + cp.POLE_MASS))
CARTPOLE_A_BRAKE = 0.8 * cp.MAX_FORCE / (cp.CART_MASS + cp.POLE_MASS)  # 20 % for friction, dt


def braking_barrier(q: Array, v: Array, limit: Array | float, a_brake: float) -> Array:
    """``(limit - q) - v |v| / (2 a_brake)``: >= 0 where braking at ``a_brake`` stops in time.

    Works elementwise; the sign convention is that ``q`` must stay below ``limit`` (for a lower
    limit pass ``-q``, ``-v``, ``-limit``).
    """
    return (limit - q) - v * jnp.abs(v) / (2.0 * a_brake)


def cartpole_track_barrier(obs: Array, track: float, a_brake: float = CARTPOLE_A_BRAKE) -> Array:
    """h[2] for the cart-pole on a track ``|p| <= track``: braking barriers on the centre of
    mass (right end, left end). ``obs = [p, v, sin th, cos th, omega]``."""
    d = CARTPOLE_COM_OFFSET
    xc = obs[0] + d * obs[2]
    vc = obs[1] + d * obs[4] * obs[3]
    lim = track - d
    return jnp.stack(
        [braking_barrier(xc, vc, lim, a_brake), braking_barrier(-xc, -vc, lim, a_brake)]
    )
