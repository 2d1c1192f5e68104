"""Safety filters: control-barrier-function QP filters and the small QP solver behind them.

flt = cbf_filter(h=h, dynamics_affine=fg, low=-1.0, high=1.0)
state = flt.init()
u_safe, state, info = flt.filter(state, x, u_nom)  # info.delta, info.slack, info.feasible
"""

from mbrax.safety.cbf import (
    CBFInfo,
    CBFState,
    SafetyFilter,
    cbf_filter,
    control_affine_from,
    hocbf,
    hocbf_barrier,
)
from mbrax.safety.qp import QPSolution, halfspace_projection, solve_qp

__all__ = [
    "CBFInfo",
    "CBFState",
    "QPSolution",
    "SafetyFilter",
    "cbf_filter",
    "control_affine_from",
    "halfspace_projection",
    "hocbf",
    "hocbf_barrier",
    "solve_qp",
]
