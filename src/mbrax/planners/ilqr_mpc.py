"""Receding-horizon iLQR (MPC): re-solve from each measured state, warm-started by the
shifted plan (the solver is :func:`mbrax.planners.ilqr.ilqr`)::

    mpc = ilqr_mpc(dynamics=task.dynamics, cost=cost, horizon=30, act_dim=1, low=[-1.0],
                   high=[1.0], iterations=3)
    u, state, info = mpc.step(mpc.init(), x)     # scan-able over an episode
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from mbrax.planners._common import check_plan_state, parse_bounds, shift
from mbrax.planners.ilqr import ILQRInfo, ilqr
from mbrax.types import Array


class ILQRMPCState(NamedTuple):
    """Warm start of the receding-horizon solver."""

    us: Array  # [H, A] previous solution shifted one step (last control repeated)
    reg: Array  # [] regularisation to start the next solve with


class ILQRMPC(NamedTuple):
    """Receding-horizon iLQR: ``init(us=None) -> state``, ``step(state, x) -> (u[A], state, info)``.

    ``solve(x0, u_init, reg=None) -> (xs, us, info)`` is the underlying trajectory optimiser.
    """

    init: Callable[..., ILQRMPCState]
    step: Callable[[ILQRMPCState, Array], tuple[Array, ILQRMPCState, ILQRInfo]]
    solve: Callable[..., tuple[Array, Array, ILQRInfo]]


def ilqr_mpc(
    *,
    dynamics: Callable[[Array, Array], Array],
    cost: Callable[[Array, Array], Array],
    final_cost: Callable[[Array], Array] | None = None,
    horizon: int,
    act_dim: int,
    low: float | Sequence[float] | Array | None = None,
    high: float | Sequence[float] | Array | None = None,
    iterations: int = 5,
    **kwargs,
) -> ILQRMPC:
    """Receding-horizon iLQR: re-solve from each measured state, warm-started by the shifted plan.

    Takes the arguments of :func:`ilqr` (``iterations`` is the per-step budget, default 5).
    ``step(state, x)`` solves from ``x`` starting at ``state.us`` and regularisation
    ``state.reg``, returns the first control of the solution, and the new state holds the
    solution shifted one step (last control repeated) and ``min(μ_exit, reg_init)`` (floored at
    ``reg_min``), so a hard previous step keeps its damping but never starts above ``reg_init``.
    ``init(us=None)`` starts from ``us[H, A]`` or, by default, the bounds' midpoint (zero when
    unbounded); from an exactly symmetric state (a pole at rest hanging down) that guess has a
    zero gradient, so real use relies on a little state noise or a symmetry-breaking ``us``.
    All pure, so an episode can run inside ``lax.scan``::

        def body(carry, _):
            x, s = carry
            u, s, info = mpc.step(s, x)
            return (dynamics(x, u), s), u

    Costs: with the cart-pole's true dynamics a quadratic cost on ``[p, v, theta - pi, omega]``
    (angle not wrapped) or with ``2 (1 + cos theta)`` swings up and balances at horizon 40 and
    5 iterations per step (benchmarks/ilqr_cartpole.py); ``-task.reward`` also works but is
    weaker, its gradient vanishing far from upright.
    """
    solve = ilqr(
        dynamics=dynamics,
        cost=cost,
        final_cost=final_cost,
        horizon=horizon,
        act_dim=act_dim,
        low=low,
        high=high,
        iterations=iterations,
        **kwargs,
    )
    reg_init = float(kwargs.get("reg_init", 1.0))
    reg_min = float(kwargs.get("reg_min", 1e-6))
    lo_np, hi_np, _ = parse_bounds(low, high, act_dim)
    mid = np.where(np.isfinite(lo_np) & np.isfinite(hi_np), (lo_np + hi_np) / 2, 0.0)
    mid = np.clip(mid, lo_np, hi_np)

    def init(us: Array | None = None) -> ILQRMPCState:
        if us is None:
            us = jnp.broadcast_to(jnp.asarray(mid, jnp.float32), (horizon, act_dim))
        check_plan_state("us", us, horizon, act_dim)
        us = jnp.asarray(us)
        return ILQRMPCState(us=us, reg=jnp.asarray(reg_init, us.dtype))

    def step(state: ILQRMPCState, x: Array):
        _, us, info = solve(x, state.us, state.reg)
        reg = jnp.clip(info.reg, reg_min, reg_init).astype(state.reg.dtype)
        new_state = ILQRMPCState(us=shift(us).astype(state.us.dtype), reg=reg)
        return us[0], new_state, info

    return ILQRMPC(init=init, step=step, solve=solve)


__all__ = ["ILQRMPC", "ILQRMPCState", "ilqr_mpc"]
