"""PILCO's controllers and their exact moments for a Gaussian input.

Every moment function maps an input ``x ~ N(m, S)`` to ``(M, V, C)``: the mean and covariance
of the output and ``C = S^-1 cov(x, out)`` (PILCO's convention, as
:func:`mbrax.models.moment_matching.moment_match`: it stays finite as S -> 0).

* :func:`trig_moments`: ``[sin x_i, cos x_i]`` of chosen (angle) dimensions, with all their
  cross-covariances (Deisenroth, Fox & Rasmussen 2015, appendix; exact).
* :func:`sin_squash_moments`: ``u = u_max * sin(u~)``, which keeps actions inside the bounds
  (exact for Gaussian u~).
* :func:`linear_moments`: ``u~ = W x + b`` (exact).
* :func:`rbf_moments`: the RBF network ``u~(x) = sum_i beta_i exp(-1/2 |x - c_i|^2_Lambda)``,
  PILCO's nonlinear controller. It is the posterior mean of a GP with SE kernel on
  pseudo-inputs (the centres) and pseudo-targets, so its moments are those of the GP mean
  (:func:`mbrax.models.moment_matching.moment_match` with ``deterministic=True``; exact).

The trigonometric identities used: for jointly Gaussian a, b,
``E[cos(a +- b)] = exp(-var(a +- b)/2) cos(E[a] +- E[b])`` (and sin likewise), with
``sin a sin b = (cos(a-b) - cos(a+b))/2``, ``cos a cos b = (cos(a-b) + cos(a+b))/2``,
``sin a cos b = (sin(a+b) + sin(a-b))/2``, and by Stein's lemma
``cov(x, g(x_i)) = S[:, i] E[g'(x_i)]``.

Call these under ``jax.enable_x64(True)`` for float64 (see :mod:`mbrax.models.gp`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mbrax.models.gp import _se_kernel, make_gp
from mbrax.models.moment_matching import moment_match
from mbrax.types import Array

# --------------------------------------------------------------------------------------------
# Sines and cosines of Gaussian variables


def _sin_cos_products(mu: Array, Sa: Array) -> tuple[Array, Array, Array, Array, Array]:
    """E[sin a], E[cos a] [k] and E[sin a_i sin a_j], E[cos a_i cos a_j], E[sin a_i cos a_j]
    [k, k] for a ~ N(mu, Sa)."""
    d = jnp.diag(Sa)
    v_minus = d[:, None] + d[None, :] - 2.0 * Sa  # var(a_i - a_j)
    v_plus = d[:, None] + d[None, :] + 2.0 * Sa  # var(a_i + a_j)
    mu_minus = mu[:, None] - mu[None, :]
    mu_plus = mu[:, None] + mu[None, :]
    e_minus, e_plus = jnp.exp(-0.5 * v_minus), jnp.exp(-0.5 * v_plus)
    cos_m, cos_p = e_minus * jnp.cos(mu_minus), e_plus * jnp.cos(mu_plus)
    sin_m, sin_p = e_minus * jnp.sin(mu_minus), e_plus * jnp.sin(mu_plus)
    e = jnp.exp(-0.5 * d)
    return (
        e * jnp.sin(mu),
        e * jnp.cos(mu),
        0.5 * (cos_m - cos_p),
        0.5 * (cos_m + cos_p),
        (0.5 * (sin_p + sin_m)),
    )


def trig_moments(m: Array, S: Array, idx) -> tuple[Array, Array, Array]:
    """Moments of ``[sin x_idx, cos x_idx]`` ([2k]) for ``x ~ N(m [D], S [D, D])``.

    ``idx``: the k angle dimensions (a static tuple of ints). Returns ``(M [2k], V [2k, 2k],
    C [D, 2k])`` with ``cov(x, [sin, cos]) = S @ C``. Exact.
    """
    idx = np.asarray(idx, int)
    mu, Sa = m[idx], S[np.ix_(idx, idx)]
    es, ec, ss, cc, sc = _sin_cos_products(mu, Sa)
    M = jnp.concatenate([es, ec])
    second = jnp.block([[ss, sc], [sc.T, cc]])
    V = second - jnp.outer(M, M)
    V = 0.5 * (V + V.T)
    D, k = m.shape[0], idx.shape[0]
    sel = jnp.zeros((D, k), m.dtype).at[idx, jnp.arange(k)].set(1.0)
    # Stein: d sin = cos, d cos = -sin
    C = jnp.concatenate([sel * ec[None, :], -sel * es[None, :]], axis=1)
    return M, V, C


def sin_squash_moments(m: Array, S: Array, u_max: Array) -> tuple[Array, Array, Array]:
    """Moments of ``u = u_max * sin(u~)`` for ``u~ ~ N(m [A], S [A, A])``; ``u_max`` [A].

    Returns ``(M [A], V [A, A], C [A, A])`` with ``cov(u~, u) = S @ C`` (C is diagonal). Exact.
    """
    es, ec, ss, _, _ = _sin_cos_products(m, S)
    M = u_max * es
    V = jnp.outer(u_max, u_max) * (ss - jnp.outer(es, es))
    V = 0.5 * (V + V.T)
    return M, V, jnp.diag(u_max * ec)


# --------------------------------------------------------------------------------------------
# Controllers


class LinearController(NamedTuple):
    """``u~ = W x + b``: W [A, D], b [A]."""

    W: Array
    b: Array


class RBFController(NamedTuple):
    """``u~(x) = sum_i beta_ai exp(-1/2 (x - c_i)^T Lambda_a^-1 (x - c_i))`` per action a.

    Parameterised as PILCO does, by ``n`` centres (pseudo-inputs) and pseudo-targets; the
    weights are ``beta_a = (K_a + sn^2 I)^-1 targets_a`` with unit signal variance and the small
    fixed noise ``sn`` (which keeps the solve well conditioned).
    """

    centres: Array  # [n, D]
    targets: Array  # [n, A]
    log_ell: Array  # [A, D]


RBF_LOG_SN = float(np.log(0.01))


def linear_init(key, in_dim: int, act_dim: int, *, scale: float = 0.1) -> LinearController:
    return LinearController(scale * jax.random.normal(key, (act_dim, in_dim)), jnp.zeros(act_dim))


def rbf_init(
    key, m: Array, S: Array, act_dim: int, *, n: int = 50, target_std: float = 0.1,
    log_ell: Array | None = None,
) -> RBFController:  # fmt: skip
    """PILCO's initialisation: centres drawn from ``N(m, S)``, small random targets,
    lengthscales one (or ``log_ell`` [D] / [A, D])."""
    k1, k2 = jax.random.split(key)
    D = m.shape[0]
    chol = jnp.linalg.cholesky(S + 1e-12 * jnp.eye(D, dtype=S.dtype))
    centres = m + jax.random.normal(k1, (n, D), m.dtype) @ chol.T
    targets = target_std * jax.random.normal(k2, (n, act_dim), m.dtype)
    ell = jnp.zeros((act_dim, D), m.dtype) if log_ell is None else jnp.broadcast_to(
        jnp.asarray(log_ell, m.dtype), (act_dim, D))  # fmt: skip
    return RBFController(centres, targets, ell)


def linear_moments(ctrl: LinearController, m: Array, S: Array) -> tuple[Array, Array, Array]:
    """Moments of ``W x + b`` for ``x ~ N(m, S)``: ``(W m + b, W S W^T, W^T)``."""
    W = ctrl.W
    return W @ m + ctrl.b, W @ S @ W.T, W.T


def _rbf_gp(ctrl: RBFController):
    A = ctrl.targets.shape[1]
    dt = ctrl.centres.dtype
    return make_gp(ctrl.log_ell, jnp.zeros(A, dt), jnp.full(A, RBF_LOG_SN, dt), ctrl.centres,
                   ctrl.targets, center=False)  # fmt: skip


def rbf_moments(ctrl: RBFController, m: Array, S: Array) -> tuple[Array, Array, Array]:
    """Moments of the RBF network output for ``x ~ N(m, S)`` (exact)."""
    return moment_match(_rbf_gp(ctrl), m, S, deterministic=True)


def controller_apply(ctrl, x: Array) -> Array:
    """The unsquashed action u~ at a deterministic input x [D] (for real rollouts)."""
    if isinstance(ctrl, LinearController):
        return ctrl.W @ x + ctrl.b
    gp = _rbf_gp(ctrl)

    k = jax.vmap(lambda le: _se_kernel(le, jnp.zeros((), x.dtype), x[None], gp.X)[0])(gp.log_ell)
    return jnp.sum(k * gp.alpha, axis=1)


def controller_moments(ctrl, m: Array, S: Array) -> tuple[Array, Array, Array]:
    if isinstance(ctrl, LinearController):
        return linear_moments(ctrl, m, S)
    return rbf_moments(ctrl, m, S)
