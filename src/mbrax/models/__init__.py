"""Dynamics models and their fitting."""

from mbrax.models.ensemble import (
    DynamicsModel,
    EnsembleParams,
    ModelConfig,
    ModelOutput,
    ensemble_predict,
    make_model,
    member,
)
from mbrax.models.fit import FitConfig, FitResult, fit

__all__ = [
    "DynamicsModel",
    "EnsembleParams",
    "FitConfig",
    "FitResult",
    "ModelConfig",
    "ModelOutput",
    "ensemble_predict",
    "fit",
    "make_model",
    "member",
]
