"""Tests of the LQR tools: DLQR against scipy, linearisation, time-varying LQR tracking."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from mbrax import tasks
from mbrax.planners import dlqr, linearize, tvlqr

UPRIGHT = np.array([0.0, 0.0, np.pi, 0.0])


def random_system(seed: int, s: int, a: int, cross: bool):
    """A random (generically controllable, often open-loop unstable) system and PD weights."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(s, s)) / np.sqrt(s) * 1.3
    B = rng.normal(size=(s, a))
    M = rng.normal(size=(s, s))
    Q = M @ M.T / s + 0.1 * np.eye(s)
    Rm = rng.normal(size=(a, a))
    R = Rm @ Rm.T / a + 0.5 * np.eye(a)
    N = 0.1 * rng.normal(size=(s, a)) if cross else None
    return A, B, Q, R, N


def scipy_lqr(A, B, Q, R, N=None):
    P = scipy.linalg.solve_discrete_are(A, B, Q, R, s=N)
    rhs = B.T @ P @ A + (0.0 if N is None else N.T)
    return np.linalg.solve(R + B.T @ P @ B, rhs), P


def rel_err(x, ref):
    return float(np.max(np.abs(np.asarray(x) - ref)) / np.max(np.abs(ref)))


def spectral_radius(m):
    return float(np.max(np.abs(np.linalg.eigvals(m))))


@pytest.mark.parametrize("seed,s,a,cross", [(0, 4, 2, False), (1, 6, 1, False), (2, 5, 3, True),
                                            (3, 8, 2, True), (4, 3, 3, False)])  # fmt: skip
def test_dlqr_matches_scipy(seed, s, a, cross):
    A, B, Q, R, N = random_system(seed, s, a, cross)
    K, P = dlqr(A, B, Q, R, N)
    K_ref, P_ref = scipy_lqr(A, B, Q, R, N)
    assert K.shape == (a, s) and P.shape == (s, s)
    assert K.dtype == np.float64 and P.dtype == np.float64
    assert rel_err(P, P_ref) < 1e-6
    assert rel_err(K, K_ref) < 1e-6
    np.testing.assert_allclose(P, P.T, atol=1e-12 * np.max(np.abs(P)))
    assert spectral_radius(A - B @ K) < 1.0


def test_dlqr_linearised_cartpole():
    task = tasks.make("cartpole-swingup")
    A, B, _ = linearize(task.dynamics, jnp.asarray(UPRIGHT, jnp.float32), jnp.zeros(1))
    A, B = np.asarray(A, np.float64), np.asarray(B, np.float64)
    assert spectral_radius(A) > 1.0  # upright is unstable
    Q, R = np.diag([1.0, 0.1, 10.0, 0.1]), np.array([[0.01]])
    K, P = dlqr(A, B, Q, R)
    K_ref, P_ref = scipy_lqr(A, B, Q, R)
    assert rel_err(P, P_ref) < 1e-6 and rel_err(K, K_ref) < 1e-6
    assert spectral_radius(A - B @ K) < 1.0

    # The gain balances the nonlinear cart-pole from a small offset (controls clipped).
    Kj = jnp.asarray(K, jnp.float32)
    up = jnp.asarray(UPRIGHT, jnp.float32)

    def step(x, _):
        u = jnp.clip(-Kj @ (x - up), -1.0, 1.0)
        return task.dynamics(x, u), None

    x, _ = jax.lax.scan(step, up + jnp.array([0.1, 0.0, -0.15, 0.0]), None, length=100)
    assert float(jnp.max(jnp.abs(x - up))) < 1e-2


def test_dlqr_under_jit_float32():
    A, B, Q, R, N = random_system(5, 4, 2, True)
    f32 = [jnp.asarray(m, jnp.float32) for m in (A, B, Q, R, N)]
    K, P = jax.jit(dlqr)(*f32)
    assert K.dtype == jnp.float32
    K_ref, P_ref = scipy_lqr(*[np.asarray(m, np.float64) for m in f32])
    assert rel_err(P, P_ref) < 1e-4 and rel_err(K, K_ref) < 1e-4


def test_linearize_matches_finite_differences():
    task = tasks.make("cartpole-swingup")
    x = np.array([0.3, -0.5, 2.0, 1.5])
    u = np.array([0.4])
    with jax.enable_x64(True):
        lin = jax.jit(linearize, static_argnums=0)
        A, B, c = lin(task.dynamics, jnp.asarray(x), jnp.asarray(u))
        dyn = jax.jit(task.dynamics)
        f = lambda x, u: np.asarray(dyn(jnp.asarray(x), jnp.asarray(u)))
        assert A.dtype == jnp.float64
        eps = 1e-6
        A_fd = np.stack([(f(x + eps * e, u) - f(x - eps * e, u)) / (2 * eps) for e in np.eye(4)], 1)
        B_fd = ((f(x, u + eps) - f(x, u - eps)) / (2 * eps))[:, None]
        fx = f(x, u)
    np.testing.assert_allclose(A, A_fd, atol=1e-6)
    np.testing.assert_allclose(B, B_fd, atol=1e-6)
    # c is the affine offset: f(x, u) = A x + B u + c exactly at the linearisation point
    np.testing.assert_allclose(np.asarray(A) @ x + np.asarray(B) @ u + np.asarray(c), fx,
                               atol=1e-12)  # fmt: skip
    # and the first-order model is accurate to second order nearby
    dx, du = 1e-3 * np.array([1.0, -2.0, 0.5, 1.0]), np.array([1e-3])
    pred = np.asarray(A) @ (x + dx) + np.asarray(B) @ (u + du) + np.asarray(c)
    assert np.max(np.abs(f(x + dx, u + du) - pred)) < 1e-4


def test_linearize_along_a_trajectory_is_the_pointwise_linearisation():
    """Leading axes are vmapped over: each step's (A, B, c) is the one at that point, and the
    residual of the deviation model vanishes on a rollout of the dynamics."""
    task = tasks.make("pendulum-swingup")
    us = 0.5 * jnp.sin(jnp.arange(12) * 0.4)[:, None]

    def step(x, u):
        xn = task.dynamics(x, u)
        return xn, xn

    with jax.enable_x64(True):
        x0 = jnp.array([0.4, -0.1])
        us = us.astype(jnp.float64)
        xs = jnp.concatenate([x0[None], jax.lax.scan(step, x0, us)[1]])
        lin_jit = jax.jit(linearize, static_argnums=0)  # (eager calls compile op by op)
        lin = lin_jit(task.dynamics, xs[:-1], us)
        assert lin.A.shape == (12, 2, 2) and lin.B.shape == (12, 2, 1) and lin.c.shape == (12, 2)
        for t in (0, 5, 11):
            one = lin_jit(task.dynamics, xs[t], us[t])
            for got, want in zip(lin, one, strict=True):
                np.testing.assert_allclose(got[t], want, rtol=1e-12, atol=1e-12)
        pred = jnp.einsum("tij,tj->ti", lin.A, xs[:-1]) + jnp.einsum("tij,tj->ti", lin.B, us)
        np.testing.assert_allclose(pred + lin.c, xs[1:], atol=1e-12)
        # a batch of trajectories: two leading axes
        two = lin_jit(task.dynamics, jnp.stack([xs[:-1]] * 3), jnp.stack([us] * 3))
        assert two.A.shape == (3, 12, 2, 2)
        np.testing.assert_allclose(two.B[2], lin.B, atol=1e-12)
    with pytest.raises(ValueError, match="leading axes"):
        linearize(task.dynamics, xs, us)  # xs has one more step than us


def test_tvlqr_long_horizon_matches_dlqr():
    A, B, Q, R, N = random_system(6, 4, 2, True)
    H = 200
    As = jnp.broadcast_to(jnp.asarray(A, jnp.float32), (H, 4, 4))
    Bs = jnp.broadcast_to(jnp.asarray(B, jnp.float32), (H, 4, 2))
    Ks, Ps = jax.jit(tvlqr)(As, Bs, Q, R, Q, N)
    assert Ks.shape == (H, 2, 4) and Ps.shape == (H + 1, 4, 4)
    np.testing.assert_allclose(Ps[-1], Q, rtol=1e-6)
    K_ref, P_ref = scipy_lqr(A, B, Q, R, N)
    assert rel_err(Ks[0], K_ref) < 1e-4 and rel_err(Ps[0], P_ref) < 1e-4


def test_tvlqr_tracks_reference_of_linear_system():
    """Two coupled, time-varying, unstable oscillators follow a reference from an offset start."""
    H, dt = 100, 0.1
    t = np.arange(H)
    eye2, zero2 = np.eye(2), np.zeros((2, 2))
    As, Bs = [], []
    for k in t:
        stiff = np.array([[-1.0 + 0.5 * np.sin(0.1 * k), 0.3], [0.3, 0.5]])  # negative: unstable
        As.append(np.eye(4) + dt * np.block([[zero2, eye2], [-stiff, -0.1 * eye2]]))
        Bs.append(dt * np.vstack([zero2, eye2]))
    As, Bs = np.asarray(As, np.float32), np.asarray(Bs, np.float32)
    assert spectral_radius(As[0]) > 1.0  # open loop drifts away from the reference
    u_ref = np.stack([np.sin(0.2 * t), np.cos(0.15 * t)], 1).astype(np.float32)
    x_ref = [np.zeros(4, np.float32)]
    for k in t:
        x_ref.append(As[k] @ x_ref[-1] + Bs[k] @ u_ref[k])
    x_ref = np.stack(x_ref)
    Ks, _ = jax.jit(tvlqr)(As, Bs, np.eye(4), 0.01 * np.eye(2), 10 * np.eye(4))

    def step(x, inp):
        A, B, K, xr, ur = inp
        u = ur - K @ (x - xr)
        return A @ x + B @ u, jnp.linalg.norm(x - xr)

    offset = np.array([1.0, -1.0, 0.5, 2.0], np.float32)
    x_end, err = jax.lax.scan(step, x_ref[0] + offset, (As, Bs, Ks, x_ref[:-1], u_ref))
    assert float(err[0]) > 2.0
    assert float(jnp.max(err[50:])) < 1e-2 * float(err[0])
    assert float(jnp.linalg.norm(x_end - x_ref[-1])) < 1e-3 * float(err[0])
    # Without feedback the same offset grows.
    x_open, _ = jax.lax.scan(step, x_ref[0] + offset, (As, Bs, 0 * Ks, x_ref[:-1], u_ref))
    assert float(jnp.linalg.norm(x_open - x_ref[-1])) > float(err[0])


def test_tvlqr_tracks_nonlinear_pendulum_swing():
    """TVLQR on the linearisation along a pendulum swing rejects an initial offset."""
    task = tasks.make("pendulum-swingup")
    H = 60
    u_ref = 0.8 * jnp.sin(jnp.arange(H) * 0.15)[:, None]

    def roll(x0, us):
        def step(x, u):
            xn = task.dynamics(x, u)
            return xn, xn

        return jnp.concatenate([x0[None], jax.lax.scan(step, x0, us)[1]])

    @jax.jit
    def run(offset):
        x_ref = roll(jnp.array([0.5, 0.0]), u_ref)
        As, Bs, _ = linearize(task.dynamics, x_ref[:-1], u_ref)
        Ks, _ = tvlqr(As, Bs, jnp.diag(jnp.array([10.0, 1.0])), 0.1 * jnp.eye(1), 10 * jnp.eye(2))

        def step(x, inp):
            K, xr, ur = inp
            u = ur - K @ (x - xr)  # unclipped: the reference leaves margin for small offsets
            return task.dynamics(x, u), None

        x_end, _ = jax.lax.scan(step, x_ref[0] + offset, (Ks, x_ref[:-1], u_ref))
        return x_end, x_ref[-1]

    x_end, x_ref_end = run(jnp.array([0.1, -0.2]))
    assert float(jnp.max(jnp.abs(x_end - x_ref_end))) < 1e-3


def test_dlqr_rejects_unstabilisable_system():
    A = np.diag([1.5, 0.5])
    B = np.array([[0.0], [1.0]])  # the unstable mode is not reachable
    with pytest.raises(ValueError, match="did not converge"):
        dlqr(A, B, np.eye(2), np.eye(1))
