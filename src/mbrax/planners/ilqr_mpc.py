"""Receding-horizon iLQR (MPC): re-solve from each measured state, warm-started by the
previous plan run in closed loop (the solver is :func:`mbrax.planners.ilqr.ilqr`)::

    mpc = ilqr_mpc(dynamics=task.dynamics, cost=cost, horizon=30, act_dim=1, state_dim=4,
                   low=[-1.0], high=[1.0], iterations=3)
    u, state, info = mpc.step(mpc.init(), x)     # scan-able over an episode

The warm start. Replaying the previous plan's controls open loop from the new state
(``warm_start="open"``) starts the solver from a rollout that an unstable system (a pole
balanced upright) turns into a fall: a deviation of 1e-4 rad grows over a 2 s horizon until
the guess's cost is that of the fall, and a few iterations from there can settle on the fall and
a second swing-up. The default, ``warm_start="feedback"``, keeps the previous plan's states
``x̄`` and its time-varying LQR gains ``K`` (the Riccati recursion of the plan's local model: the
dynamics' Jacobians and the cost's Hessians along it) and rolls out
``u_t = clip(ū_t - K_t (x_t - x̄_t))`` from the new state: the previous plan's own feedback law,
which holds the rollout near the plan. (With the solver's own gains, as in DDP-based MPC; here
TVLQR recomputes them on the solution, one linearisation more per step.) On cartpole-swingup
with a process noise of 0.01 per sqrt(s) (benchmarks/estimation_control.py) the open-loop warm
start loses 60% of the return; the feedback one loses none.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from mbrax.planners._common import check_int, check_plan_state, parse_bounds, shift
from mbrax.planners.ilqr import ILQRInfo, ilqr
from mbrax.planners.lqr import linearize, tvlqr
from mbrax.types import Array


class ILQRMPCState(NamedTuple):
    """Warm start of the receding-horizon solver."""

    us: Array  # [H, A] previous solution shifted one step (last control repeated)
    reg: Array  # [] regularisation to start the next solve with
    xs: Array | None = None  # [H + 1, S] its states, shifted alike (feedback warm start)
    gains: Array | None = None  # [H, A, S] its TVLQR gains, shifted alike (zero at first)


class ILQRMPC(NamedTuple):
    """Receding-horizon iLQR: ``init(us=None) -> state``, ``step(state, x) -> (u[A], state, info)``.

    ``solve(x0, u_init, reg=None) -> (xs, us, info)`` is the underlying trajectory optimiser;
    ``warm_start(state, x) -> us[H, A]`` the initial guess ``step`` hands it.
    """

    init: Callable[..., ILQRMPCState]
    step: Callable[[ILQRMPCState, Array], tuple[Array, ILQRMPCState, ILQRInfo]]
    solve: Callable[..., tuple[Array, Array, ILQRInfo]]
    warm_start: Callable[[ILQRMPCState, Array], Array]


def ilqr_mpc(
    *,
    dynamics: Callable[[Array, Array], Array],
    cost: Callable[[Array, Array], Array],
    final_cost: Callable[[Array], Array] | None = None,
    horizon: int,
    act_dim: int,
    state_dim: int | None = None,
    low: float | Sequence[float] | Array | None = None,
    high: float | Sequence[float] | Array | None = None,
    iterations: int = 5,
    warm_start: Literal["feedback", "open"] = "feedback",
    **kwargs,
) -> ILQRMPC:
    """Receding-horizon iLQR: re-solve from each measured state, warm-started by the shifted plan.

    Takes the arguments of :func:`ilqr` (``iterations`` is the per-step budget, default 5), and
    ``state_dim`` (``S``, needed by the feedback warm start, which keeps the plan's states and
    gains). ``step(state, x)`` solves from ``x`` starting at ``warm_start(state, x)`` (the
    module docstring: the shifted plan in closed loop under its gains, or ``state.us`` open
    loop) and regularisation ``state.reg``, returns the first control of the solution, and the
    new state holds the solution shifted one step (last control repeated; its states and gains
    alike) and ``min(μ_exit, reg_init)`` (floored at ``reg_min``), so a hard previous step keeps
    its damping but never starts above ``reg_init``.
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
    if warm_start not in ("feedback", "open"):
        raise ValueError(f"warm_start must be 'feedback' or 'open', got {warm_start!r}")
    feedback = warm_start == "feedback"
    if feedback:
        if state_dim is None:
            raise ValueError("the feedback warm start needs state_dim (the state's size); "
                             "pass state_dim=S, or warm_start='open'")  # fmt: skip
        state_dim = check_int("state_dim", state_dim)
    final = final_cost if final_cost is not None else (lambda x: jnp.zeros((), x.dtype))
    reg_init = float(kwargs.get("reg_init", 1.0))
    reg_min = float(kwargs.get("reg_min", 1e-6))
    lo_np, hi_np, _ = parse_bounds(low, high, act_dim)
    finite = np.isfinite(lo_np) & np.isfinite(hi_np)
    mid = np.where(finite, (np.where(finite, lo_np, 0.0) + np.where(finite, hi_np, 0.0)) / 2, 0.0)
    mid = np.clip(mid, lo_np, hi_np)

    def init(us: Array | None = None) -> ILQRMPCState:
        if us is None:
            us = jnp.broadcast_to(jnp.asarray(mid, jnp.float32), (horizon, act_dim))
        check_plan_state("us", us, horizon, act_dim)
        us = jnp.asarray(us)
        reg = jnp.asarray(reg_init, us.dtype)
        if not feedback:
            return ILQRMPCState(us=us, reg=reg)
        xs = jnp.zeros((horizon + 1, state_dim), us.dtype)
        return ILQRMPCState(us, reg, xs, jnp.zeros((horizon, act_dim, state_dim), us.dtype))

    lo, hi = jnp.asarray(lo_np), jnp.asarray(hi_np)

    def gains_of(xs, us):
        """TVLQR gains of the plan's local model (dynamics' Jacobians, the cost's Hessians)."""
        a, b, _ = linearize(dynamics, xs[:-1], us)
        (q, _), (n, r) = jax.vmap(jax.hessian(cost, argnums=(0, 1)))(xs[:-1], us)
        ks, _ = tvlqr(a, b, q, r, jax.hessian(final)(xs[-1]), jnp.swapaxes(n, -1, -2))
        return ks

    def warm(state: ILQRMPCState, x: Array) -> Array:
        if not feedback:
            return state.us

        def roll(xt, inp):
            u_bar, x_bar, k = inp
            u = jnp.clip(u_bar - k @ (xt - x_bar), lo, hi).astype(u_bar.dtype)
            return dynamics(xt, u), u

        _, us = lax.scan(roll, jnp.asarray(x, state.xs.dtype), (state.us, state.xs[:-1],
                                                                 state.gains))  # fmt: skip
        return us

    def step(state: ILQRMPCState, x: Array):
        xs, us, info = solve(x, warm(state, x), state.reg)
        reg = jnp.clip(info.reg, reg_min, reg_init).astype(state.reg.dtype)
        dt = state.us.dtype
        if not feedback:
            return us[0], ILQRMPCState(us=shift(us).astype(dt), reg=reg), info
        ks = gains_of(xs, us)
        ks = jnp.where(jnp.isfinite(ks), ks, 0.0)  # a failed recursion falls back to open loop
        ks = shift(ks.reshape(horizon, -1)).reshape(ks.shape)  # time first: flat for shift
        new_state = ILQRMPCState(shift(us).astype(dt), reg, shift(xs).astype(dt), ks.astype(dt))
        return us[0], new_state, info

    return ILQRMPC(init=init, step=step, solve=solve, warm_start=warm)


__all__ = ["ILQRMPC", "ILQRMPCState", "ilqr_mpc"]
