"""Tests of iLQR and its receding-horizon wrapper.

Every solver configuration is built and jitted once (``functools.cache``) and reused across tests;
problem data that varies (initial states, guesses, the regularisation) are traced arguments.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

from mbrax import tasks
from mbrax.planners import ILQRInfo, ilqr, ilqr_mpc, tvlqr
from mbrax.planners._common import shift
from mbrax.planners.box_qp import box_qp

# A linear-quadratic problem: x' = A x + B u, cost x'Qx + u'Ru, final x'Qf x.
S, A_DIM, H = 3, 2, 20
_rng = np.random.default_rng(0)
A_LQ = jnp.asarray(np.eye(S) + 0.1 * _rng.normal(size=(S, S)), jnp.float32)
B_LQ = jnp.asarray(0.3 * _rng.normal(size=(S, A_DIM)), jnp.float32)
Q_LQ, R_LQ, QF_LQ = jnp.eye(S), 0.1 * jnp.eye(A_DIM), 5.0 * jnp.eye(S)
X0_LQ = jnp.array([1.0, -1.0, 0.5])
BOUND = 0.3


def lq_dynamics(x, u):
    return A_LQ @ x + B_LQ @ u


def lq_cost(x, u):
    return x @ Q_LQ @ x + u @ R_LQ @ u


def lq_final(x):
    return x @ QF_LQ @ x


@functools.cache
def lq_solver(bounded: bool):
    kw = dict(low=-BOUND, high=BOUND) if bounded else {}
    return jax.jit(
        ilqr(dynamics=lq_dynamics, cost=lq_cost, final_cost=lq_final, horizon=H, act_dim=A_DIM,
             **kw)
    )  # fmt: skip


@jax.jit
def _lq_reference():
    Ks, Ps = tvlqr(
        jnp.broadcast_to(A_LQ, (H, S, S)), jnp.broadcast_to(B_LQ, (H, S, A_DIM)), Q_LQ, R_LQ, QF_LQ
    )

    def step(x, K):
        u = -K @ x
        return lq_dynamics(x, u), (x, u)

    x_end, (xs, us) = jax.lax.scan(step, X0_LQ, Ks)
    return us, jnp.concatenate([xs, x_end[None]]), X0_LQ @ Ps[0] @ X0_LQ, Ks


@functools.cache
def lq_reference():
    """TVLQR's solution of the LQ problem: (controls, states, optimal cost, gains)."""
    us, xs, j, Ks = _lq_reference()
    return us, xs, float(j), Ks


def total_cost(xs, us):
    xs, us = np.asarray(xs, np.float64), np.asarray(us, np.float64)
    q, r, qf = (np.asarray(m, np.float64) for m in (Q_LQ, R_LQ, QF_LQ))
    stage = np.einsum("ti,ij,tj->", xs[:-1], q, xs[:-1]) + np.einsum("ti,ij,tj->", us, r, us)
    return float(stage + xs[-1] @ qf @ xs[-1])


@jax.jit
def lq_cost_of_controls(us):
    def step(x, u):
        return lq_dynamics(x, u), lq_cost(x, u)

    x_end, c = jax.lax.scan(step, X0_LQ, us)
    return jnp.sum(c) + lq_final(x_end)


def test_linear_quadratic_matches_tvlqr():
    """(a) On an LQ problem one Newton step is exact: converged after 2 iterations."""
    solve = lq_solver(False)
    us_ref, xs_ref, j_ref, _ = lq_reference()
    xs, us, info = solve(X0_LQ, jnp.zeros((H, A_DIM)), 1e-6)
    assert isinstance(info, ILQRInfo)
    assert xs.shape == (H + 1, S) and us.shape == (H, A_DIM)
    assert bool(info.converged) and int(info.iterations) <= 2
    np.testing.assert_allclose(us, us_ref, atol=1e-4)
    np.testing.assert_allclose(xs, xs_ref, atol=1e-4)
    np.testing.assert_allclose(float(info.cost), j_ref, rtol=1e-5)
    assert float(info.initial_cost) > float(info.cost)
    # From the default (strong) regularisation it takes more iterations to the same optimum.
    _, us2, info2 = solve(X0_LQ, jnp.zeros((H, A_DIM)), 1.0)
    assert bool(info2.converged) and int(info2.iterations) > 2
    np.testing.assert_allclose(us2, us_ref, atol=1e-3)


def test_control_regularisation_under_vmap():
    """(a, e) ``reg_type="control"``, batched over initial states: the LQ solution is linear."""
    fn = ilqr(dynamics=lq_dynamics, cost=lq_cost, final_cost=lq_final, horizon=H, act_dim=A_DIM,
              reg_type="control")  # fmt: skip
    us_ref, _, j_ref, _ = lq_reference()
    scales = jnp.array([1.0, -0.5])
    solve = jax.jit(jax.vmap(fn, in_axes=(0, None, None)))
    _, us, info = solve(scales[:, None] * X0_LQ, jnp.zeros((H, A_DIM)), 1e-6)
    assert info.cost.shape == (2,) and bool(jnp.all(info.converged))
    assert int(jnp.max(info.iterations)) <= 2
    for i, c in enumerate(np.asarray(scales)):
        np.testing.assert_allclose(us[i], c * us_ref, atol=1e-4)
        np.testing.assert_allclose(float(info.cost[i]), c**2 * j_ref, rtol=1e-5)


def test_box_constraints():
    """(b) Controls stay in the box; the constrained optimum beats clipped LQR; KKT holds."""
    us_ref, _, _, Ks = lq_reference()
    assert float(jnp.max(jnp.abs(us_ref))) > 1.5 * BOUND  # the bound is active
    solve = lq_solver(True)
    xs, us, info = solve(X0_LQ, jnp.zeros((H, A_DIM)), 1.0)
    assert bool(info.converged)
    assert bool(jnp.all(jnp.abs(us) <= BOUND))
    np.testing.assert_allclose(total_cost(xs, us), float(info.cost), rtol=1e-5)

    def clipped_lqr(x, K):
        u = jnp.clip(-K @ x, -BOUND, BOUND)
        return lq_dynamics(x, u), u

    _, us_clip = jax.jit(lambda: jax.lax.scan(clipped_lqr, X0_LQ, Ks))()
    assert float(info.cost) < float(lq_cost_of_controls(us_clip)) - 0.1
    assert float(info.cost) < float(info.initial_cost)
    # Projected-gradient optimality: zero gradient inside the box, pointing outwards at a bound.
    g = np.asarray(jax.jit(jax.grad(lq_cost_of_controls))(us))
    at_low, at_high = np.asarray(us) <= -BOUND + 1e-6, np.asarray(us) >= BOUND - 1e-6
    assert (at_low | at_high).any()
    scale = np.max(np.abs(g))
    assert np.all(np.abs(g[~at_low & ~at_high]) < 1e-3 * scale + 1e-4)
    assert np.all(g[at_low] > -1e-4) and np.all(g[at_high] < 1e-4)
    # An infeasible initial guess is clipped into the box.
    _, us_far, _ = solve(X0_LQ, 5.0 * jnp.ones((H, A_DIM)), 1.0)
    assert bool(jnp.all(jnp.abs(us_far) <= BOUND))


def test_box_qp_matches_scipy():
    rng = np.random.default_rng(3)
    n, m = 3, 16
    M = rng.normal(size=(m, n, n))
    Hs = M @ np.swapaxes(M, 1, 2) + 0.1 * np.eye(n)
    gs = 3.0 * rng.normal(size=(m, n))
    lo, hi = -np.ones(n), np.array([1.0, 0.5, 2.0])
    x0 = np.clip(-np.linalg.solve(Hs, gs[..., None])[..., 0], lo, hi)
    qp = jax.jit(jax.vmap(lambda h, g, x: box_qp(h, g, jnp.asarray(lo), jnp.asarray(hi), x, 10)))
    xs, free, _ = qp(*(jnp.asarray(v, jnp.float32) for v in (Hs, gs, x0)))
    for h, g, x, f in zip(Hs, gs, np.asarray(xs), np.asarray(free), strict=True):
        ref = scipy.optimize.minimize(
            lambda z, h=h, g=g: 0.5 * z @ h @ z + g @ z, np.zeros(n),
            jac=lambda z, h=h, g=g: h @ z + g, bounds=list(zip(lo, hi, strict=True)),
            method="L-BFGS-B", options=dict(ftol=1e-14, gtol=1e-10),
        )  # fmt: skip
        np.testing.assert_allclose(x, ref.x, atol=2e-4)
        inside = (x > lo + 1e-4) & (x < hi - 1e-4)
        assert np.all(f[inside])


PENDULUM_H = 100


def pendulum_cost(x, u):
    return 0.1 * (1.0 + jnp.cos(x[0])) + 0.01 * x[1] ** 2 + 0.1 * u[0] ** 2


def pendulum_final(x):
    return 100.0 * (1.0 + jnp.cos(x[0])) + 10.0 * x[1] ** 2


def test_pendulum_swing_up():
    """(c) From hanging down at rest, the optimised 5 s trajectory ends upright."""
    task = tasks.make("pendulum-swingup")
    solve = jax.jit(
        ilqr(dynamics=task.dynamics, cost=pendulum_cost, final_cost=pendulum_final,
             horizon=PENDULUM_H, act_dim=1, low=-1.0, high=1.0, iterations=150)
    )  # fmt: skip
    # A constant small torque breaks the symmetry (at rest with zero torque the gradient is 0).
    xs, us, info = solve(jnp.zeros(2), 0.1 * jnp.ones((PENDULUM_H, 1)))
    assert bool(jnp.all(jnp.abs(us) <= 1.0))
    assert float(jnp.max(jnp.abs(us))) > 0.99  # it has to use the full torque: pumping
    err = np.angle(np.exp(1j * (float(xs[-1, 0]) - np.pi)))
    assert abs(err) < 0.05 and abs(float(xs[-1, 1])) < 0.2, xs[-1]
    assert float(jnp.min(xs[:, 0])) < -0.5 < 0.5 < float(jnp.max(xs[:, 0]))  # swung both ways
    # xs is the rollout of us under the true dynamics
    x, rolled = jnp.zeros(2), [jnp.zeros(2)]
    step = jax.jit(task.dynamics)
    for u in us:
        x = step(x, u)
        rolled.append(x)
    np.testing.assert_allclose(jnp.stack(rolled), xs, atol=1e-4)
    assert float(info.cost) < 0.2 * float(info.initial_cost)


def cartpole_cost(x, u):
    """Quadratic on [p, v, theta - pi, omega] (not wrapped: no full turns) plus a control cost."""
    return (
        x[0] ** 2 + 0.1 * x[1] ** 2 + 5.0 * (x[2] - jnp.pi) ** 2 + 0.1 * x[3] ** 2
        + 0.01 * u[0] ** 2
    )  # fmt: skip


def cartpole_final(x):
    return 10.0 * cartpole_cost(x, jnp.zeros(1))


def test_mpc_balances_cartpole():
    """(d) Receding-horizon iLQR inside lax.scan balances the cart-pole from theta = pi - 0.2,
    with every state perturbed (std 1e-3): the feedback warm start keeps the guess near the
    plan, where the open-loop replay of an upright plan would fall."""
    task = tasks.make("cartpole-swingup")
    horizon = 30
    mpc = ilqr_mpc(dynamics=task.dynamics, cost=cartpole_cost, final_cost=cartpole_final,
                   horizon=horizon, act_dim=1, state_dim=4, low=[-1.0], high=[1.0],
                   iterations=3)  # fmt: skip

    @jax.jit
    def episode(x0, key):
        def body(carry, k):
            x, s = carry
            u, s, info = mpc.step(s, x)
            x_next = task.dynamics(x, u) + 1e-3 * jax.random.normal(k, x.shape)
            return (x_next, s), (x, u, info.iterations)

        keys = jax.random.split(key, 100)
        (x, _), (xs, us, its) = jax.lax.scan(body, (x0, mpc.init()), keys)
        return x, xs, us, its

    x, xs, us, its = episode(jnp.array([0.0, 0.0, jnp.pi - 0.2, 0.0]), jax.random.PRNGKey(0))
    assert abs(float(x[2]) - np.pi) < 0.05, x
    assert float(jnp.max(jnp.abs(xs[50:, 2] - jnp.pi))) < 0.05  # balanced, no full turn
    assert float(jnp.max(jnp.abs(us))) <= 1.0
    assert int(jnp.max(its)) <= 3


def test_mpc_warm_start_is_the_shifted_solution():
    mpc = ilqr_mpc(dynamics=lq_dynamics, cost=lq_cost, final_cost=lq_final, horizon=H,
                   act_dim=A_DIM, low=-BOUND, high=BOUND, iterations=50,
                   warm_start="open")  # fmt: skip
    s0 = mpc.init()
    assert s0.us.shape == (H, A_DIM) and float(jnp.max(jnp.abs(s0.us))) == 0.0
    u, s1, info = jax.jit(mpc.step)(s0, X0_LQ)
    _, plan, ref_info = lq_solver(True)(X0_LQ, s0.us, s0.reg)  # same problem, same start
    np.testing.assert_allclose(u, plan[0], atol=1e-5)
    np.testing.assert_allclose(s1.us, shift(plan), atol=1e-5)
    np.testing.assert_allclose(float(info.cost), float(ref_info.cost), rtol=1e-5)
    assert 1e-6 <= float(s1.reg) <= 1.0  # the regularisation carried over, within its range
    with pytest.raises(ValueError, match="us"):
        mpc.init(jnp.zeros((H + 1, A_DIM)))


def test_mpc_feedback_warm_start_is_the_shorter_optimal_plan():
    """On an LQ problem the previous plan run under its TVLQR gains from a perturbed state is the
    optimal plan of one step less from that state (time-invariant LQ: the gain ``t + 1`` steps
    in equals the shorter problem's at ``t``), however far the state moved."""
    mpc = ilqr_mpc(dynamics=lq_dynamics, cost=lq_cost, final_cost=lq_final, horizon=H,
                   act_dim=A_DIM, state_dim=S, iterations=5)  # fmt: skip
    u, s1, _ = jax.jit(mpc.step)(mpc.init(), X0_LQ)
    x1 = lq_dynamics(X0_LQ, u) + jnp.array([0.3, -0.2, 0.4])
    guess = jax.jit(mpc.warm_start)(s1, x1)
    Ks, _ = tvlqr(jnp.broadcast_to(A_LQ, (H - 1, S, S)), jnp.broadcast_to(B_LQ, (H - 1, S, A_DIM)),
                  Q_LQ, R_LQ, QF_LQ)  # fmt: skip

    def step(x, K):
        return lq_dynamics(x, -K @ x), -K @ x

    _, best = jax.lax.scan(step, x1, Ks)
    scale = float(jnp.max(jnp.abs(best)))
    np.testing.assert_allclose(guess[: H - 1], best, atol=1e-4 * scale)
    # the open-loop replay is not: the perturbation is not corrected
    assert float(jnp.max(jnp.abs(s1.us[: H - 1] - best))) > 0.1 * scale
    with pytest.raises(ValueError, match="state_dim"):
        ilqr_mpc(dynamics=lq_dynamics, cost=lq_cost, horizon=H, act_dim=A_DIM)


def test_learned_model_as_dynamics():
    """Any differentiable function works as the model: here a small random residual MLP."""
    keys = jax.random.split(jax.random.key(0), 2)
    params = (0.5 * jax.random.normal(keys[0], (16, 4)), 0.5 * jax.random.normal(keys[1], (3, 16)))
    target = jnp.array([0.5, -0.5, 0.2])

    @jax.jit
    def run(params, x0):
        w1, w2 = params
        dyn = lambda x, u: x + 0.2 * w2 @ jnp.tanh(w1 @ jnp.concatenate([x, u]))
        cost = lambda x, u: jnp.sum((x - target) ** 2) + 0.01 * u @ u
        solve = ilqr(dynamics=dyn, cost=cost, horizon=10, act_dim=1, low=-1.0, high=1.0,
                     iterations=30)  # fmt: skip
        return solve(x0, jnp.zeros((10, 1)))

    xs, us, info = run(params, jnp.zeros(3))
    assert bool(jnp.all(jnp.isfinite(xs))) and bool(jnp.all(jnp.abs(us) <= 1.0))
    assert bool(info.converged)
    assert float(info.cost) < 0.8 * float(info.initial_cost)


def test_deterministic():
    """(e) The jitted solve gives bit-identical results on repeated calls."""
    solve = lq_solver(True)
    u0 = 0.1 * jnp.ones((H, A_DIM))
    a = solve(X0_LQ, u0, 1.0)
    b = solve(X0_LQ, u0, 1.0)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)


def test_invalid_arguments():
    kw = dict(dynamics=lq_dynamics, cost=lq_cost, horizon=H, act_dim=A_DIM)
    with pytest.raises(ValueError):
        ilqr(**{**kw, "horizon": 0})
    with pytest.raises(ValueError):
        ilqr(**kw, low=1.0, high=-1.0)
    with pytest.raises(ValueError):
        ilqr(**kw, line_search=(1.0, 0.0))
    with pytest.raises(ValueError):
        ilqr(**kw, reg_factor=1.0)
    with pytest.raises(ValueError):
        ilqr(**kw, reg_type="both")
    with pytest.raises(ValueError, match="u_init"):
        ilqr(**kw)(X0_LQ, jnp.zeros((H + 1, A_DIM)))


def test_state_constraints_stop_short_of_the_wall():
    """The wall task: the quadratic cost pulls the point to the goal past the wall; with the
    wall as a state constraint (augmented Lagrangian) iLQR stops short of it."""
    from mbrax.tasks.wall import EPS, GOAL, wall_constraints

    task = tasks.make("wall")
    cost = lambda x, u: (x[0] - GOAL) ** 2 + 0.1 * x[1] ** 2 + 0.01 * jnp.sum(u**2)
    common = dict(dynamics=task.dynamics, cost=cost, horizon=60, act_dim=1, low=-1.0, high=1.0,
                  iterations=30)  # fmt: skip
    free = jax.jit(ilqr(**common))
    safe = jax.jit(ilqr(**common, constraints=wall_constraints))
    x0, u0 = jnp.array([-1.0, 0.0]), jnp.zeros((60, 1))
    xs_f, _, info_f = free(x0, u0)
    xs_s, us_s, info_s = safe(x0, u0)
    assert float(xs_f[:, 0].max()) > 0.3  # crosses the wall towards the goal
    assert float(info_f.violation) == 0.0  # nothing to report without constraints
    p = np.asarray(xs_s[:, 0])
    assert p.max() <= -EPS + 2e-3, p.max()  # stops short (to the penalty's tolerance)
    assert p[-1] > -EPS - 0.05  # ... and gets as close as it may
    assert float(info_s.violation) < 2e-3
    assert np.all(np.abs(np.asarray(us_s)) <= 1.0)
    # the constrained solve's cost is the plain cost of its trajectory, higher than the free one
    assert float(info_s.cost) > float(info_f.cost)
