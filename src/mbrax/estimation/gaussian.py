"""Gaussian filters, one step each as a pure function (jit- and vmap-able): the Kalman filter of
a linear model, the extended Kalman filter (Jacobians by autodiff) and the RTS smoother.

A belief is a :class:`Gaussian` ``(mean[S], cov[S, S], ok)``. ``ok`` turns false, and stays
false, at the first step whose mean or covariance is not finite: a diverged belief is reported,
never passed on as if it were one. Each filter has ``predict(belief, u, params)``,
``correct(belief, y, params)`` and ``update = correct . predict``; the covariance update is
Joseph's form (symmetric and positive semi-definite in float32 too).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

from mbrax.estimation.system import System, diff, finite, symmetric
from mbrax.types import Array, PyTree


class Gaussian(NamedTuple):
    """A Gaussian belief over the state."""

    mean: Array  # [S]
    cov: Array  # [S, S]
    ok: Array  # bool []: every step so far gave a finite mean and covariance


def gaussian(mean, cov) -> Gaussian:
    """The prior belief ``N(mean, cov)``."""
    mean = jnp.asarray(mean, jnp.float32)
    cov = jnp.asarray(cov, mean.dtype)
    return Gaussian(mean, cov, finite(mean, cov))


def _checked(b: Gaussian, mean: Array, cov: Array) -> Gaussian:
    cov = symmetric(cov)
    return Gaussian(mean, cov, b.ok & finite(mean, cov))


def _gain_update(b: Gaussian, v: Array, H: Array, R: Array) -> Gaussian:
    """The measurement update with innovation ``v``, measurement Jacobian ``H`` (Joseph form).
    An angle of the mean is not wrapped: it follows a turning pole continuously."""
    P = b.cov
    S = symmetric(H @ P @ H.T + R)
    K = jsl.solve(S, H @ P, assume_a="pos").T  # P H^T S^-1
    mean = b.mean + K @ v
    ikh = jnp.eye(P.shape[0], dtype=P.dtype) - K @ H
    return _checked(b, mean, ikh @ P @ ikh.T + K @ R @ K.T)


# -- the Kalman filter of a linear model -----------------------------------------------------


def kf_predict(b: Gaussian, u: Array, model, Q: Array) -> Gaussian:
    """``x' = A x + B u + c + w``, ``w ~ N(0, Q)`` (``model`` a ``LinearModel``)."""
    A = model.A
    return _checked(b, A @ b.mean + model.B @ u + model.c, A @ b.cov @ A.T + Q)


def kf_correct(b: Gaussian, y: Array, H: Array, R: Array) -> Gaussian:
    """``y = H x + v``, ``v ~ N(0, R)``."""
    return _gain_update(b, y - H @ b.mean, H, R)


def kf_update(b: Gaussian, y: Array, u_prev: Array, model, H: Array, Q: Array,
              R: Array) -> Gaussian:  # fmt: skip
    """One Kalman filter step: predict with ``u_prev``, then correct with ``y``."""
    return kf_correct(kf_predict(b, u_prev, model, Q), y, H, R)


# -- the extended Kalman filter over any System ----------------------------------------------


def _linearised(system: System, params: PyTree, x: Array, u: Array):
    """``(F, mean, Q)``: the Jacobian of the step's mean at ``x``, the mean and the noise."""
    F, (mean, Q) = jax.jacfwd(lambda z: (lambda out: (out[0], out))(system.step(params, z, u)),
                              has_aux=True)(x)  # fmt: skip
    return F, mean, Q


def ekf_predict(system: System, b: Gaussian, u: Array, params: PyTree) -> Gaussian:
    F, mean, Q = _linearised(system, params, b.mean, u)
    return _checked(b, mean, F @ b.cov @ F.T + Q)


def ekf_correct(system: System, b: Gaussian, y: Array, params: PyTree = None) -> Gaussian:
    del params  # the measurement function has none
    H = jax.jacfwd(system.h)(b.mean)
    v = diff(y, system.h(b.mean), system.y_angles)
    return _gain_update(b, v, H, system.R.astype(b.cov.dtype))


def ekf_update(system: System, b: Gaussian, y: Array, u_prev: Array, params: PyTree) -> Gaussian:
    """One EKF step: predict with ``u_prev`` through the linearised step, then correct."""
    return ekf_correct(system, ekf_predict(system, b, u_prev, params), y)


# -- the Rauch-Tung-Striebel smoother ---------------------------------------------------------


class Smoothed(NamedTuple):
    mean: Array  # [T, S]
    cov: Array  # [T, S, S]
    ok: Array  # bool []: every filtered and smoothed step finite
    filtered: Gaussian  # fields [T, ...]


def rts_smooth(system: System, prior: Gaussian, ys: Array, us: Array,
               params: PyTree) -> Smoothed:  # fmt: skip
    """The smoothed beliefs ``p(x_t | y_{0:T-1})`` of measurements ``ys[T, M]`` taken after the
    actions ``us[T - 1, A]`` (``y_0`` of the prior's state): the EKF forward (exact for a linear
    system), then the RTS recursion backward through the same linearisations."""
    first = ekf_correct(system, prior, ys[0])

    def forward(b, yu):
        y, u = yu
        F, mean, Q = _linearised(system, params, b.mean, u)
        pred = _checked(b, mean, F @ b.cov @ F.T + Q)
        post = ekf_correct(system, pred, y)
        return post, (post, pred, F)

    _, (posts, preds, Fs) = jax.lax.scan(forward, first, (ys[1:], us))
    filt = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, posts)

    def backward(nxt, inp):
        m_s, P_s = nxt
        m_f, P_f, m_p, P_p, F = inp
        G = jsl.solve(P_p, F @ P_f, assume_a="pos").T  # P_f F^T P_p^-1
        m = m_f + G @ diff(m_s, m_p, system.angles)
        P = symmetric(P_f + G @ (P_s - P_p) @ G.T)
        return (m, P), (m, P)

    last = (filt.mean[-1], filt.cov[-1])
    inputs = (filt.mean[:-1], filt.cov[:-1], preds.mean, preds.cov, Fs)
    _, (ms, Ps) = jax.lax.scan(backward, last, inputs, reverse=True)
    ms = jnp.concatenate([ms, last[0][None]])
    Ps = jnp.concatenate([Ps, last[1][None]])
    return Smoothed(ms, Ps, filt.ok[-1] & finite(ms, Ps), filt)


__all__ = ["Gaussian", "Smoothed", "ekf_correct", "ekf_predict", "ekf_update", "gaussian",
           "kf_correct", "kf_predict", "kf_update", "rts_smooth"]  # fmt: skip
