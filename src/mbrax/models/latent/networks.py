"""The observation networks of a latent world model: a convolutional encoder and decoder for
frames, MLPs for vectors.

Written for one example, as Equinox layers are (callers batch with ``vmap``). Frames are
``[H, W, C]`` (uint8 or float, ``H = W`` a power of two of at least 4) and are read as
``x / 255 - 0.5``; the convolutional stack halves the size with each stage (kernel 4, stride
2) down to 4 x 4, doubling the channels from ``depth`` (PlaNet's and Dreamer's encoder at a
CPU's width). The decoder mirrors it with resize-convolutions (nearest upsampling by 2, then a
3 x 3 convolution: no checkerboard) and returns the mean of a unit-variance Gaussian over the
preprocessed pixels. Vectors go through MLPs (ELU) in symlog space (DreamerV3): the encoder
reads ``symlog(x) = sign(x) log(1 + |x|)`` and the decoder predicts it, so components of any
scale (a cart's position, a pole's angular velocity) weigh alike and none dominates the loss.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp

from mbrax.models.nn import MLP, mlp
from mbrax.types import Array, PRNGKey


def preprocess(obs: Array) -> Array:
    """Frames ``[H, W, C]`` (uint8 or float in [0, 255]) to floats in [-0.5, 0.5]."""
    return obs.astype(jnp.float32) / 255.0 - 0.5


def symlog(x: Array) -> Array:
    """``sign(x) log(1 + |x|)``: the identity near 0, logarithmic far from it."""
    return jnp.sign(x) * jnp.log1p(jnp.abs(x))


def symexp(x: Array) -> Array:
    """The inverse of :func:`symlog`."""
    return jnp.sign(x) * jnp.expm1(jnp.abs(x))


class VectorEncoder(eqx.Module):
    """``x[D] -> embed[hidden]``: an MLP on ``symlog(x)``."""

    mlp: MLP

    def __call__(self, x: Array) -> Array:
        return self.mlp(symlog(x.astype(jnp.float32)))


def _stages(size: int) -> int:
    n = int(round(math.log2(size / 4)))
    if size < 4 or 4 * 2**n != size:
        raise ValueError(f"frames must be square, a power of two of at least 4, got {size}")
    return n


class ConvEncoder(eqx.Module):
    """``frame[H, W, C] -> embed[4 * 4 * depth * 2^(n - 1)]`` (n stages of stride 2)."""

    convs: tuple[eqx.nn.Conv2d, ...]
    activation: Callable = eqx.field(static=True)

    def __call__(self, obs: Array) -> Array:
        x = jnp.moveaxis(preprocess(obs), -1, 0)  # [C, H, W]
        for conv in self.convs:
            x = self.activation(conv(x))
        return x.reshape(-1)


class ConvDecoder(eqx.Module):
    """``feat[F] -> frame mean[H, W, C]`` in the preprocessed scale."""

    linear: eqx.nn.Linear
    convs: tuple[eqx.nn.Conv2d, ...]
    top: int = eqx.field(static=True)  # channels at 4 x 4
    activation: Callable = eqx.field(static=True)

    def __call__(self, feat: Array) -> Array:
        x = self.linear(feat).reshape(self.top, 4, 4)
        for i, conv in enumerate(self.convs):
            x = jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)  # nearest upsampling
            x = conv(x)
            if i < len(self.convs) - 1:
                x = self.activation(x)
        return jnp.moveaxis(x, 0, -1)


def conv_encoder(key: PRNGKey, obs_shape: tuple[int, int, int], depth: int) -> ConvEncoder:
    h, _, c = obs_shape
    n = _stages(h)
    chans = [c] + [depth * 2**i for i in range(n)]
    keys = jax.random.split(key, n)
    convs = tuple(eqx.nn.Conv2d(chans[i], chans[i + 1], 4, 2, 1, key=keys[i]) for i in range(n))
    return ConvEncoder(convs, jax.nn.silu)


def conv_embed_size(obs_shape: tuple[int, int, int], depth: int) -> int:
    return 16 * depth * 2 ** (_stages(obs_shape[0]) - 1)


def conv_decoder(key: PRNGKey, feat: int, obs_shape: tuple[int, int, int],
                 depth: int) -> ConvDecoder:  # fmt: skip
    h, _, c = obs_shape
    n = _stages(h)
    chans = [depth * 2**i for i in reversed(range(n))] + [c]  # top ... depth, then C
    k_lin, *keys = jax.random.split(key, n + 1)
    linear = eqx.nn.Linear(feat, 16 * chans[0], key=k_lin)
    convs = tuple(eqx.nn.Conv2d(chans[i], chans[i + 1], 3, 1, 1, key=keys[i]) for i in range(n))
    return ConvDecoder(linear, convs, chans[0], jax.nn.silu)


def obs_networks(key: PRNGKey, obs_shape: tuple[int, ...], feat: int, hidden: int,
                 depth: int) -> tuple[eqx.Module, eqx.Module, int]:  # fmt: skip
    """``(encoder, decoder, embed_size)`` for observations of ``obs_shape``: the convolutional
    pair for frames ``(H, W, C)``, MLPs of two ``hidden`` layers for vectors ``(D,)``."""
    k_enc, k_dec = jax.random.split(key)
    if len(obs_shape) == 3:
        embed = conv_embed_size(obs_shape, depth)
        return (conv_encoder(k_enc, obs_shape, depth),
                conv_decoder(k_dec, feat, obs_shape, depth), embed)  # fmt: skip
    if len(obs_shape) != 1:
        raise ValueError(f"observations are frames (H, W, C) or vectors (D,), got {obs_shape}")
    (d,) = obs_shape
    enc = VectorEncoder(mlp(k_enc, (d, hidden, hidden, hidden), "elu"))
    dec: MLP = mlp(k_dec, (feat, hidden, hidden, d), "elu")  # predicts symlog(x)
    return enc, dec, hidden


def obs_target(obs_shape: tuple[int, ...], obs: Array) -> Array:
    """What the decoder predicts of ``obs``: the preprocessed frame, or the vector's symlog."""
    return preprocess(obs) if len(obs_shape) == 3 else symlog(obs.astype(jnp.float32))


__all__ = [
    "VectorEncoder",
    "ConvDecoder",
    "ConvEncoder",
    "conv_decoder",
    "conv_embed_size",
    "conv_encoder",
    "obs_networks",
    "obs_target",
    "symexp",
    "symlog",
    "preprocess",
]
