"""Sampling MPC planners: random shooting, CEM, iCEM and MPPI.

Each factory takes keyword-only hyperparameters and returns a ``Planner(init, plan)`` of pure,
jit-able functions (see ``mbrax.types.Planner``):

    planner = cem(horizon=30, low=[-1.0], high=[1.0])
    state = planner.init()
    actions, state, info = planner.plan(state, key, obs, objective)  # actions[H, A]

Candidates are ranked by ``returns - violation_penalty * violations``; every returned action is
within ``[low, high]``; the returned state holds the plan shifted one step forward in time (the
freed last step repeats the last action), ready to warm-start the next call.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from mbrax.planners.cem import CEMState, cem
from mbrax.planners.icem import ICEMState, colored_noise, icem
from mbrax.planners.ilqr import ILQRInfo, ilqr
from mbrax.planners.ilqr_mpc import ILQRMPC, ILQRMPCState, ilqr_mpc
from mbrax.planners.lqr import dlqr, linearize, tvlqr
from mbrax.planners.mppi import MPPIState, mppi
from mbrax.planners.random_shooting import RandomShootingState, random_shooting
from mbrax.types import Array, Planner

PLANNERS: dict[str, Callable[..., Planner]] = {
    "cem": cem,
    "icem": icem,
    "mppi": mppi,
    "random": random_shooting,
}


def make_planner(
    name: str,
    *,
    horizon: int,
    low: Sequence[float] | Array,
    high: Sequence[float] | Array,
    **kwargs,
) -> Planner:
    """Build a planner by name (``cem``, ``icem``, ``mppi`` or ``random``).

    ``kwargs`` are the chosen factory's hyperparameters. Raises ``ValueError`` for an unknown
    name or an invalid hyperparameter value, ``TypeError`` for a hyperparameter the planner does
    not have.
    """
    factory = PLANNERS.get(name)
    if factory is None:
        raise ValueError(f"unknown planner {name!r}; choose one of: {', '.join(sorted(PLANNERS))}")
    try:
        return factory(horizon=horizon, low=low, high=high, **kwargs)
    except TypeError as err:
        if "unexpected keyword argument" in str(err):
            raise TypeError(f"planner {name!r}: {err}") from None
        raise


__all__ = [
    "PLANNERS",
    "CEMState",
    "ICEMState",
    "ILQRInfo",
    "ILQRMPC",
    "ILQRMPCState",
    "MPPIState",
    "RandomShootingState",
    "cem",
    "colored_noise",
    "dlqr",
    "icem",
    "ilqr",
    "ilqr_mpc",
    "linearize",
    "make_planner",
    "mppi",
    "random_shooting",
    "tvlqr",
]
