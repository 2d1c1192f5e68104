"""GP dynamics in observation space, behind the model contract (:mod:`mbrax.models.base`).

One SE-kernel GP per observation dimension maps ``[obs, action]`` to ``next_obs - obs``
(:mod:`mbrax.models.gp`). Its predictive variance (the latent function's plus the noise) is the
aleatoric variance trajectory sampling draws, so PETS plans through a GP exactly as through an
ensemble of one member.

The training set has a fixed size ``points`` so that planning compiles once: fewer data are
padded (masked rows, which change no prediction), more are cut to ``points`` chosen greedily
(:func:`mbrax.models.sparse_gp.fit_sparse_gp`, the subset-of-data GP). Hyperparameters are fit
in float64; the params used for planning are cast to float32.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mbrax import linalg
from mbrax.models.base import Prediction, prediction, sample
from mbrax.models.gp import GPParams, _se_kernel, fit_gp, make_gp
from mbrax.models.sparse_gp import fit_sparse_gp
from mbrax.types import Array, PRNGKey

DEFAULT_POINTS = 256


class GPModelParams(NamedTuple):
    """What prediction needs of a fitted GP (:class:`GPParams`), with ``L^-1`` instead of ``L``
    so that a batch of predictive variances is matrix products, not triangular solves."""

    log_ell: Array  # [E, D]
    log_sf: Array  # [E]
    log_sn: Array  # [E]
    X: Array  # [N, D]
    y_mean: Array  # [E]
    alpha: Array  # [E, N]
    L_inv: Array  # [E, N, N]


class GPDynamics(NamedTuple):
    """The GP as a dynamics model: params are :class:`GPModelParams` with a member axis of 1."""

    obs_dim: int
    act_dim: int
    points: int = DEFAULT_POINTS

    # class attributes, not fields: what the model contract asks of every model
    probabilistic = True
    has_reward = False
    has_termination = False

    def predict(
        self, p: GPModelParams, obs: Array, action: Array, *, key: PRNGKey | None = None
    ) -> Prediction:
        x = jnp.concatenate([obs, action]).astype(p.X.dtype)

        def one(le, lsf, lsn, alpha, L_inv, mu):
            k = _se_kernel(le, lsf, x[None, :], p.X)[0]  # [N]
            v = L_inv @ k
            var = jnp.exp(2.0 * lsf) - v @ v + jnp.exp(2.0 * lsn)  # a new noisy target's
            return mu + k @ alpha, jnp.maximum(var, jnp.exp(2.0 * lsn))

        mean, var = jax.vmap(one)(p.log_ell, p.log_sf, p.log_sn, p.alpha, p.L_inv, p.y_mean)
        return sample(prediction(obs + mean.astype(obs.dtype), var.astype(obs.dtype)), key)

    def init(self) -> GPModelParams:
        """The prior (no data: every row masked), with the member axis, float32."""
        d_in, e = self.obs_dim + self.act_dim, self.obs_dim
        with jax.enable_x64(True):
            gp = make_gp(jnp.zeros((e, d_in)), jnp.zeros(e), jnp.full(e, -2.0),
                         jnp.zeros((self.points, d_in)), jnp.zeros((self.points, e)),
                         mask=jnp.zeros(self.points, bool))  # fmt: skip
        return _planning(gp)

    def fit(
        self, obs, action, next_obs, *, iterations: int = 100, seed: int = 0,
        init: GPModelParams | None = None,
    ) -> tuple[GPModelParams, np.ndarray]:  # fmt: skip
        """Hyperparameters and posterior on the data (arrays ``[N, ...]``), padded or cut to
        ``points`` rows. Returns (params with the member axis, float32; the rows used).
        ``init``: start the hyperparameters from these params (the last fit's); used when the
        data fit in ``points`` (a greedy subset is chosen with a fit of its own)."""
        X = np.concatenate([np.asarray(obs), np.asarray(action)], axis=-1).astype(np.float64)
        Y = (np.asarray(next_obs) - np.asarray(obs)).astype(np.float64)
        n, m = X.shape[0], self.points
        if n == 0:
            raise ValueError("no data to fit the GP on")
        start = None
        if init is not None:
            start = tuple(np.asarray(a[0], np.float64) for a in (init.log_ell, init.log_sf,
                                                                 init.log_sn))  # fmt: skip
        if n > m:
            gp, idx = fit_sparse_gp(X, Y, m, iterations=iterations, seed=seed)
            return _planning(gp), idx
        pad = m - n
        Xp = np.concatenate([X, np.zeros((pad, X.shape[1]))])
        Yp = np.concatenate([Y, np.zeros((pad, Y.shape[1]))])
        mask = np.arange(m) < n
        gp = fit_gp(Xp, Yp, iterations=iterations, mask=mask, init=start)
        return _planning(gp), np.arange(n)


def _planning(gp: GPParams) -> GPModelParams:
    """The prediction params, float32, with the member axis of the model contract."""
    with jax.enable_x64(True):
        L_inv = linalg.tril_inverse(jnp.asarray(gp.L))
        p = GPModelParams(gp.log_ell, gp.log_sf, gp.log_sn, gp.X, gp.y_mean, gp.alpha, L_inv)
        return jax.tree.map(lambda a: jnp.asarray(a, jnp.float32)[None], p)


__all__ = ["DEFAULT_POINTS", "GPDynamics", "GPModelParams"]
