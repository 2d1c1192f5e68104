"""Networks as Equinox modules: the dynamics ensemble's MLP today, policies and critics later.

A module is a pytree whose leaves are all arrays (the activation is a static field), so
``jax.vmap``, ``jax.tree.map``, optax and the checkpoints by key path treat it like any params
tree. An ensemble is one module whose every leaf carries a leading member axis ``E``, built by
:func:`mlp_ensemble` with ``eqx.filter_vmap``; the forward pass is written for one member and
one example (``net(x)``) and callers batch with ``jax.vmap`` / ``eqx.filter_vmap``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp

from mbrax.types import Array, PRNGKey

ACTIVATIONS = {"silu": jax.nn.silu, "relu": jax.nn.relu, "tanh": jnp.tanh, "elu": jax.nn.elu}


class MLP(eqx.Module):
    """``x -> layers[-1](act(... act(layers[0](x))))``: linear output, ``activation`` between.
    ``mask`` (the hidden widths concatenated) multiplies the hidden activations: dropout."""

    layers: tuple[eqx.nn.Linear, ...]
    activation: Callable = eqx.field(static=True)

    def __call__(self, x: Array, mask: Array | None = None) -> Array:
        start = 0
        for layer in self.layers[:-1]:
            x = self.activation(layer(x))
            if mask is not None:
                x = x * mask[start : start + x.shape[-1]]
                start += x.shape[-1]
        return self.layers[-1](x)


def _linear(weight: Array, bias: Array) -> eqx.nn.Linear:
    """An ``eqx.nn.Linear`` holding ``weight[out, in]`` and ``bias[out]``."""
    out_f, in_f = weight.shape
    layer = eqx.nn.Linear(in_f, out_f, key=jax.random.PRNGKey(0))
    return eqx.tree_at(lambda m: (m.weight, m.bias), layer, (weight, bias))


def truncated_normal_weights(key: PRNGKey, sizes: Sequence[int], members: int) -> list[Array]:
    """Every member's weights ``[E, out, in]`` per layer, truncated normal (two standard
    deviations) with std ``1 / (2 sqrt(fan_in))``, as PETS initialises its ensemble."""
    keys = jax.random.split(key, len(sizes) - 1)
    out = []
    for k, fan_in, fan_out in zip(keys, sizes[:-1], sizes[1:], strict=True):
        w = jax.random.truncated_normal(k, -2.0, 2.0, (members, fan_in, fan_out), jnp.float32)
        out.append(jnp.swapaxes(w, 1, 2) / (2.0 * jnp.sqrt(fan_in)))
    return out


def mlp_ensemble(key: PRNGKey, sizes: Sequence[int], members: int, activation: str) -> MLP:
    """``members`` MLPs of layer sizes ``sizes`` as one module with a member axis on every leaf
    (PETS's initialisation, zero biases)."""
    act = ACTIVATIONS[activation]
    weights = truncated_normal_weights(key, sizes, members)
    biases = [jnp.zeros((members, w.shape[1]), jnp.float32) for w in weights]

    @eqx.filter_vmap
    def one(ws, bs):
        return MLP(tuple(_linear(w, b) for w, b in zip(ws, bs, strict=True)), act)

    return one(weights, biases)


def mlp(key: PRNGKey, sizes: Sequence[int], activation: str = "relu") -> MLP:
    """One float32 MLP of layer sizes ``sizes`` (input first, output last), Equinox's standard
    initialisation: weights and biases uniform in ``+-1 / sqrt(fan_in)``. A stack of them with
    a member axis: ``eqx.filter_vmap(lambda k: mlp(k, sizes))(jax.random.split(key, E))``."""
    if len(sizes) < 2:
        raise ValueError(f"an MLP needs an input and an output size, got {tuple(sizes)}")
    keys = jax.random.split(key, len(sizes) - 1)
    layers = tuple(
        eqx.nn.Linear(fan_in, fan_out, key=k, dtype=jnp.float32)
        for k, fan_in, fan_out in zip(keys, sizes[:-1], sizes[1:], strict=True)
    )
    return MLP(layers, ACTIVATIONS[activation])


def weight_l2(net: MLP) -> Array:
    """The sum of the squared weights (biases excluded), for weight decay."""
    return sum(jnp.sum(layer.weight**2) for layer in net.layers)


__all__ = ["ACTIVATIONS", "MLP", "mlp", "mlp_ensemble", "truncated_normal_weights", "weight_l2"]
