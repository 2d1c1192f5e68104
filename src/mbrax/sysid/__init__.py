"""System identification of physical parameters, a layer below the algorithms.

- :mod:`~mbrax.sysid.data`: a task's simulator under an excitation (:func:`collect`), and the
  windows a fit uses (:func:`make_dataset`, :func:`transitions_dataset`);
- :mod:`~mbrax.sysid.solver`: Levenberg-Marquardt in log parameters (:func:`identify`), with
  standard errors, condition numbers and warnings;
- :mod:`~mbrax.sysid.identifiability`: what the data excite, the identifiable combinations when
  the information matrix is singular, and the report (:func:`format_table`);
- :mod:`~mbrax.sysid.io`: the user's own data from a ``.csv`` or ``.npz`` file, checked
  (:func:`read_data`; column names :data:`STATE_NAMES`), and its windows (:func:`windows`);
- :mod:`~mbrax.sysid.whiteness`: a portmanteau test of the fit's residuals
  (:func:`residual_whiteness`);
- :mod:`~mbrax.sysid.mujoco_fit`: MuJoCo model parameters by the cross-entropy method.
"""

from mbrax.sysid.data import Dataset, collect, make_dataset, transitions_dataset
from mbrax.sysid.identifiability import analyse, data_warnings, format_table
from mbrax.sysid.io import STATE_NAMES, SysIdData, read_data, resolve_dt, windows
from mbrax.sysid.result import Combination, SysIdResult, SysIdWarning
from mbrax.sysid.solver import identify, levenberg_marquardt
from mbrax.sysid.whiteness import Whiteness, residual_whiteness

__all__ = [
    "STATE_NAMES",
    "Combination",
    "Dataset",
    "SysIdData",
    "SysIdResult",
    "SysIdWarning",
    "Whiteness",
    "analyse",
    "collect",
    "data_warnings",
    "format_table",
    "identify",
    "levenberg_marquardt",
    "make_dataset",
    "read_data",
    "residual_whiteness",
    "resolve_dt",
    "transitions_dataset",
    "windows",
]
