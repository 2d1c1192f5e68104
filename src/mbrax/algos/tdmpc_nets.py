"""The networks of the TD-MPC2-style agent (:mod:`mbrax.algos.tdmpc`): SimNorm, the MLP of linear,
LayerNorm and Mish layers, the world model's encoder, latent dynamics, reward head and Q
ensemble, the policy prior, and the two-hot regression over bins spaced evenly in symlog
space."""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from mbrax.algos.tdmpc_config import TDMPCConfig
from mbrax.models.latent.networks import symexp, symlog
from mbrax.types import Array, PRNGKey

# -- networks -------------------------------------------------------------------------------


def simnorm(x: Array, group: int) -> Array:
    """SimNorm: a softmax over each consecutive group of ``group`` entries of the last axis."""
    g = x.reshape(*x.shape[:-1], x.shape[-1] // group, group)
    return jax.nn.softmax(g, axis=-1).reshape(x.shape)


def mish(x: Array) -> Array:
    return x * jnp.tanh(jax.nn.softplus(x))


class Net(eqx.Module):
    """Hidden layers of linear, LayerNorm, Mish, then a linear output (SimNorm'd after a
    LayerNorm when ``out_norm`` holds one); dropout after the first hidden layer's linear map
    when called with a key."""

    hidden: tuple[eqx.nn.Linear, ...]
    norms: tuple[eqx.nn.LayerNorm, ...]
    out: eqx.nn.Linear
    out_norm: tuple[eqx.nn.LayerNorm, ...]  # () or (LayerNorm,): then SimNorm
    simnorm: int = eqx.field(static=True)
    dropout: float = eqx.field(static=True)

    def __call__(self, x: Array, key: PRNGKey | None = None) -> Array:
        for i, (lin, ln) in enumerate(zip(self.hidden, self.norms, strict=True)):
            x = lin(x)
            if i == 0 and self.dropout > 0 and key is not None:
                keep = jax.random.bernoulli(key, 1.0 - self.dropout, x.shape)
                x = jnp.where(keep, x / (1.0 - self.dropout), 0.0)
            x = mish(ln(x))
        x = self.out(x)
        if self.out_norm:
            x = simnorm(self.out_norm[0](x), self.simnorm)
        return x


def make_net(key: PRNGKey, sizes, *, simnorm_group: int = 0, dropout: float = 0.0,
             zero_out: bool = False) -> Net:  # fmt: skip
    """A :class:`Net` of layer sizes ``sizes`` (input first, output last)."""
    keys = jax.random.split(key, len(sizes) - 1)
    lin = [eqx.nn.Linear(i, o, key=k, dtype=jnp.float32)
           for k, i, o in zip(keys, sizes[:-1], sizes[1:], strict=True)]  # fmt: skip
    out = lin[-1]
    if zero_out:
        out = eqx.tree_at(lambda m: (m.weight, m.bias), out,
                          (jnp.zeros_like(out.weight), jnp.zeros_like(out.bias)))  # fmt: skip
    norms = tuple(eqx.nn.LayerNorm(o) for o in sizes[1:-1])
    out_norm = (eqx.nn.LayerNorm(sizes[-1]),) if simnorm_group else ()
    return Net(tuple(lin[:-1]), norms, out, out_norm, simnorm_group, float(dropout))


class WorldNets(eqx.Module):
    """The model: encoder, latent dynamics, reward head and the Q ensemble (a member axis on
    every leaf of ``qs``)."""

    encoder: Net  # s[D] -> z[L]
    dynamics: Net  # [z, a][L + A] -> z'[L]
    reward: Net  # [z, a] -> logits[bins]
    qs: Net  # [z, a] -> logits[bins], member axis [num_q]


def init_nets(key: PRNGKey, obs_dim: int, act_dim: int, cfg: TDMPCConfig):
    """``(world, pi)``: the model and the policy prior (``z -> [mu[A], log_std[A]]``)."""
    k_e, k_d, k_r, k_q, k_p = jax.random.split(key, 5)
    L, h = cfg.latent, cfg.hidden
    enc = make_net(k_e, (obs_dim, cfg.enc_hidden, L), simnorm_group=cfg.simnorm)
    dyn = make_net(k_d, (L + act_dim, h, h, L), simnorm_group=cfg.simnorm)
    rew = make_net(k_r, (L + act_dim, h, h, cfg.bins), zero_out=True)
    qs = eqx.filter_vmap(lambda k: make_net(k, (L + act_dim, h, h, cfg.bins),
                                            dropout=cfg.q_dropout, zero_out=True))(
        jax.random.split(k_q, cfg.num_q))  # fmt: skip
    pi = make_net(k_p, (L, h, h, 2 * act_dim))
    return WorldNets(enc, dyn, rew, qs), pi


# -- two-hot regression -----------------------------------------------------------------------


class Bins(NamedTuple):
    vmin: float
    vmax: float
    n: int

    @property
    def centres(self) -> Array:
        return jnp.linspace(self.vmin, self.vmax, self.n)

    def two_hot(self, y: Array) -> Array:
        """``[..., n]``: the weights on the two bins around ``symlog(y)`` that average to it."""
        delta = (self.vmax - self.vmin) / (self.n - 1)
        pos = (jnp.clip(symlog(y), self.vmin, self.vmax) - self.vmin) / delta
        i = jnp.clip(jnp.floor(pos), 0, self.n - 2)
        w = (pos - i)[..., None]
        i = i.astype(jnp.int32)
        return jax.nn.one_hot(i, self.n) * (1.0 - w) + jax.nn.one_hot(i + 1, self.n) * w

    def value(self, logits: Array) -> Array:
        """The distribution's mean in symlog space, mapped back."""
        return symexp(jnp.sum(jax.nn.softmax(logits, axis=-1) * self.centres, axis=-1))

    def ce(self, logits: Array, y: Array) -> Array:
        return -jnp.sum(self.two_hot(y) * jax.nn.log_softmax(logits, axis=-1), axis=-1)
