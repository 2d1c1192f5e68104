"""What an identification returns: the result, its identifiable combinations, its warning."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np


class SysIdWarning(UserWarning):
    """The data do not identify some parameters (see :attr:`SysIdResult.warnings`)."""


class Combination(NamedTuple):
    """An identifiable combination prod_i theta_i ** exponents[i] of the free parameters."""

    label: str
    exponents: dict[str, float]
    value: float
    std_error: float


class SysIdResult(NamedTuple):
    params: Any  # the full params NamedTuple, free fields at their estimates
    names: tuple[str, ...]  # the free parameters, in order
    estimates: np.ndarray  # [n]
    std_errors: np.ndarray  # [n] physical units; inf where the data do not identify it
    log_std_errors: np.ndarray  # [n] of log theta (~ relative standard errors)
    covariance: np.ndarray  # [n, n] of log theta (pseudo-inverse on identifiable directions)
    condition_number: float  # of J^T J in log parameters
    condition_number_scaled: float  # of the column-scaled J^T J (the correlation form)
    singular_values: np.ndarray  # of the column-scaled J, descending, excited parameters
    excitation: np.ndarray  # [n] RMS change of the residuals per unit change of log theta
    identifiable: tuple[Combination, ...]  # combinations, when some directions are not
    null_directions: np.ndarray  # [k, n] unidentifiable directions in log theta
    warnings: tuple[str, ...]
    residual_rms: float
    sigma2: float  # residual variance, dof-corrected
    cost: float  # 1/2 |r|^2 at the estimate
    n_residuals: int
    iterations: int
    converged: bool
    initial_states: np.ndarray | None  # [W, S] estimated segment starts (multiple shooting)
