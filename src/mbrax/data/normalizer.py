"""Per-dimension mean/std normalisation, fitted on masked data."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from mbrax.types import Array


class Normalizer(NamedTuple):
    mean: Array  # [F]
    std: Array  # [F]


def fit_normalizer(x: Array, mask: Array, *, min_std: float = 1e-6) -> Normalizer:
    """Mean and std of the rows of ``x[M, F]`` where ``mask[M]`` is true.

    Dimensions with (near) zero spread get std 1, so they pass through unscaled.
    """
    w = mask.astype(x.dtype)[:, None]
    n = jnp.maximum(w.sum(), 1.0)
    mean = (x * w).sum(0) / n
    var = (((x - mean) ** 2) * w).sum(0) / n
    std = jnp.sqrt(var)
    std = jnp.where(std < min_std, 1.0, std)
    return Normalizer(mean=mean, std=std)


def identity_normalizer(dim: int) -> Normalizer:
    return Normalizer(mean=jnp.zeros((dim,), jnp.float32), std=jnp.ones((dim,), jnp.float32))


def normalize(norm: Normalizer, x: Array) -> Array:
    return (x - norm.mean) / norm.std


def denormalize(norm: Normalizer, z: Array) -> Array:
    return z * norm.std + norm.mean
