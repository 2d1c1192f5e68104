"""Tests of the CBF safety filters and the QP solver behind them (mbrax.safety)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax
from scipy.optimize import minimize

from mbrax.safety import (
    cbf_filter,
    control_affine_from,
    halfspace_projection,
    hocbf,
    hocbf_barrier,
    solve_qp,
)

RHO = 1e4
TOL = 1e-4  # filter outputs (float32) against scipy (float64) on well-scaled problems
EPS32 = float(np.finfo(np.float32).eps)


def scipy_qp(u0, G, b, low, high, rho=RHO, strict=True):
    """The soft QP in (u, s), solved by SLSQP in float64 (slack scaled, s = t / sqrt(rho)).

    ``strict=False`` also accepts SLSQP stopping at its precision limit (status 8, on badly
    scaled infeasible problems); its point is then only a good feasible point."""
    u0, G, b = np.asarray(u0, float), np.asarray(G, float), np.asarray(b, float)
    low, high = np.broadcast_to(low, u0.shape), np.broadcast_to(high, u0.shape)
    a, k, c = u0.size, b.size, np.sqrt(rho)
    res = minimize(
        lambda z: 0.5 * np.sum((z[:a] - u0) ** 2) + np.sum(z[a:] ** 2),
        np.concatenate([np.clip(u0, low, high), np.zeros(k)]),
        jac=lambda z: np.concatenate([z[:a] - u0, 2 * z[a:]]),
        constraints=[
            {
                "type": "ineq",
                "fun": lambda z: G @ z[:a] + z[a:] / c - b,
                "jac": lambda z: np.hstack([G, np.eye(k) / c]),
            }
        ],
        bounds=list(zip(low, high, strict=True)) + [(0.0, None)] * k,
        method="SLSQP",
        options={"ftol": 1e-13, "maxiter": 500},
    )
    assert res.success or (not strict and res.status == 8), res.message
    return res.x[:a], res.x[a:] / c


def objective(u, u0, G, b, rho=RHO):
    """The objective at u with the smallest feasible slack max(b - G u, 0), in float64: an upper
    bound on the optimum for any u in the box."""
    u, u0, G, b = (np.asarray(x, float) for x in (u, u0, G, b))
    s = np.maximum(b - G @ u, 0.0)
    return 0.5 * np.sum((u - u0) ** 2) + rho * np.sum(s**2)


def check_kkt(sol, u0, G, b, low, high, rho=RHO, rel=1e-6):
    """Checks the KKT conditions of a float64 solution independently of the solver's own
    residual: the box multipliers are whatever the gradient leaves, so it must vanish on free
    coordinates and point outwards at active bounds; the multipliers of the constraints are
    2 rho s and vanish where the constraint holds. Tolerance: rel times the magnitude of the
    terms of the stationarity condition (the solver's documented tolerance, less its round-off
    term, which is far below rel for rho = 1e4)."""
    u, s, lam = (np.asarray(x, float) for x in (sol.u, sol.slack, sol.dual))
    u0, G, b = (np.asarray(x, float) for x in (u0, G, b))
    low, high = np.broadcast_to(low, u.shape), np.broadcast_to(high, u.shape)
    tol = rel * max(np.abs(u0).max(), np.abs(u).max(), np.abs(G.T @ lam).max(), 1e-6)
    assert np.all(u >= low) and np.all(u <= high)  # primal: the box exactly
    assert np.all(s >= 0) and np.all(G @ u + s >= b - 1e-12 * (1 + np.abs(b)))
    assert np.all(lam >= -tol)  # dual feasibility
    assert np.abs(2 * rho * s - lam).max() / np.sqrt(2 * rho) <= tol  # stationarity in t
    assert np.all(np.minimum(lam, G @ u + s - b) <= tol)  # complementarity
    g = u - u0 - G.T @ lam  # = mu_low - mu_high
    at_low, at_high = u - low <= tol, high - u <= tol
    assert np.all(np.abs(g[~at_low & ~at_high]) <= tol)
    assert np.all(g[at_low] >= -tol) and np.all(g[at_high] <= tol)
    return tol


def solve64(u0, G, b, low, high, **kw):
    """solve_qp with float64 inputs (the caller in x64 mode), vmapped over problems."""
    with jax.enable_x64(True):
        args = (jnp.asarray(x, jnp.float64) for x in (u0, G, b))
        qp = lambda u, G, b: solve_qp(u, G, b, low, high, slack_weight=RHO, **kw)
        sol = jax.jit(jax.vmap(qp))(*args)  # one program (eager vmap compiles op by op)
        return jax.tree.map(np.asarray, sol)


# ---------------------------------------------------------------------------------------------
# The QP solver


def random_qps(rng, n, a, k, infeasible=False):
    """Problems with a strictly feasible point inside the box [-1, 1]^a, u_nom often outside;
    with ``infeasible`` the constraints are shifted up, the first one beyond its largest value
    in the box (by 0.1 to 1), so that it needs a slack of at least 0.1."""
    G = rng.normal(size=(n, k, a))
    u_feas = rng.uniform(-0.8, 0.8, size=(n, a))
    b = np.einsum("nka,na->nk", G, u_feas) - rng.uniform(0.0, 0.3, size=(n, k))
    if infeasible:
        b = b + rng.uniform(0.0, 3.0, size=(n, k))
        b[:, 0] = np.abs(G[:, 0]).sum(axis=1) + rng.uniform(0.1, 1.0, size=n)
    u0 = rng.uniform(-2.0, 2.0, size=(n, a))
    return u0.astype(np.float32), G.astype(np.float32), b.astype(np.float32)


@pytest.mark.parametrize("a,k", [(3, 1), (2, 3), (6, 8)])
def test_qp_reaches_the_optimum_on_random_problems(a, k):
    """Objective gap against scipy, the KKT conditions checked here and the solver's own
    residual and flag, on feasible and infeasible problems (float64 caller)."""
    rng = np.random.default_rng(a * 10 + k)
    feas, infeas = random_qps(rng, 16, a, k), random_qps(rng, 8, a, k, infeasible=True)
    u0, G, b = (np.concatenate(x) for x in zip(feas, infeas, strict=True))
    low, high = -np.ones(a, np.float32), np.ones(a, np.float32)
    sol = solve64(u0, G, b, low, high)
    assert sol.u.dtype == np.float64 and sol.converged.all()
    assert np.all(sol.slack[16:, 0] >= 0.1 - 1e-9)  # the infeasible ones needed slack
    for i in range(len(u0)):
        u_ref, _ = scipy_qp(u0[i], G[i], b[i], low, high, strict=False)
        f_ref = objective(np.clip(u_ref, low, high), u0[i], G[i], b[i])  # >= the optimum
        gap = objective(sol.u[i], u0[i], G[i], b[i]) - f_ref
        assert gap <= 1e-6 * (1.0 + f_ref), (i, gap, f_ref)
        tol = check_kkt(jax.tree.map(lambda x, i=i: x[i], sol), u0[i], G[i], b[i], low, high)
        assert sol.kkt[i] <= tol  # the solver's own (unscaled) residual


def test_qp_degenerate_problems():
    """Kinks: u_nom on a constraint boundary, on a box face and a constraint at once,
    duplicated constraints, active box bounds together with active constraints."""
    cases = []
    rng = np.random.default_rng(7)
    for _ in range(6):
        # dyadic data: G u exact in float32 and float64, so u_nom lies exactly on the boundary
        G = rng.integers(-8, 9, size=(4, 3)) / 8.0
        u0 = rng.integers(-14, 15, size=3) / 16.0
        b = G @ u0 - np.array([0.0, 0.5, 0.5, 0.5])  # u_nom on constraint 0, the rest slack
        cases.append((u0, G, b, "u_nom is optimal"))
        u1 = u0.copy()
        u1[0] = 1.0  # also on the box face u_0 = 1
        cases.append((u1, G, G @ u1 - np.array([0.0, 0.5, 0.5, 0.5]), "u_nom is optimal"))
        Gd = np.concatenate([G[:2], G[:2]])  # duplicated rows, violated at u_nom
        cases.append((u0, Gd, Gd @ u0 + 0.3, "scipy"))
        u2 = rng.uniform(1.2, 2.0, size=3) * rng.choice([-1, 1], size=3)  # outside the box
        cases.append((u2, G, G @ np.clip(u2, -1, 1) + 0.2, "scipy"))  # box + constraints
    u0, G, b = (np.stack([c[i] for c in cases]).astype(np.float32) for i in range(3))
    sol = solve64(u0, G, b, -1.0, 1.0)
    assert sol.converged.all()
    for i, (_, _, _, ref) in enumerate(cases):
        if ref == "u_nom is optimal":
            f_ref = 0.0
        else:
            u_ref, _ = scipy_qp(u0[i], G[i], b[i], -1.0, 1.0, strict=False)
            f_ref = objective(np.clip(u_ref, -1, 1), u0[i], G[i], b[i])
        gap = objective(sol.u[i], u0[i], G[i], b[i]) - f_ref
        assert gap <= 1e-6 * (1.0 + f_ref), (i, ref, gap)
        check_kkt(jax.tree.map(lambda x, i=i: x[i], sol), u0[i], G[i], b[i], -1.0, 1.0)
        if ref == "u_nom is optimal":
            np.testing.assert_allclose(sol.slack[i], 0.0, atol=1e-12)


def test_qp_infeasible_within_the_box_is_solved_with_slack():
    """u_0 >= 2 cannot hold in [-1, 1]: the optimum is u_0 = 1 with slack 1 on it (the penalty
    pushes u_0 to the bound), the other coordinate stays at u_nom; still converged."""
    G = np.array([[1.0, 0.0], [0.6, 0.8]], np.float32)
    b = np.array([2.0, -5.0], np.float32)  # the second constraint holds everywhere in the box
    u0 = np.array([[0.3, -0.4], [-2.0, 0.7]], np.float32)
    sol = solve64(u0, np.stack([G, G]), np.stack([b, b]), -1.0, 1.0)
    assert sol.converged.all()
    np.testing.assert_allclose(sol.u[:, 0], 1.0, atol=0)
    np.testing.assert_allclose(sol.u[:, 1], u0[:, 1], atol=1e-12)
    np.testing.assert_allclose(sol.slack, [[1.0, 0.0], [1.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(sol.dual[:, 0], 2 * RHO, rtol=1e-12)
    for i in range(2):
        check_kkt(jax.tree.map(lambda x, i=i: x[i], sol), u0[i], G, b, -1.0, 1.0)


def test_qp_float32_inputs_inside_an_outer_float32_jit():
    """The solver enters float64 itself: called in float32 mode inside a lax.scan under a
    jitted vmap (as the PETS episode calls the filter), it returns float32 and the float64
    solution rounded to float32. (Eager float32 calls: the filter tests below.)"""
    rng = np.random.default_rng(3)
    u0, G, b = random_qps(rng, 6, 4, 4)
    ref = solve64(u0, G, b, -1.0, 1.0)
    qp = lambda u, G, b: solve_qp(u, G, b, -1.0, 1.0, slack_weight=RHO)
    scan = lambda u0, G, b: lax.scan(lambda c, x: (c, qp(*x)), 0.0, (u0, G, b))[1]
    outs = {
        "jit(vmap(scan))": jax.tree.map(
            lambda x: x.reshape((6,) + x.shape[2:]),
            jax.jit(jax.vmap(scan))(*(x.reshape((2, 3) + x.shape[1:]) for x in (u0, G, b))),
        ),
    }
    for name, sol in outs.items():
        assert sol.u.dtype == jnp.float32 and sol.slack.dtype == jnp.float32, name
        assert np.asarray(sol.converged).all(), name
        # one float32 rounding of the float64 solution
        err = np.abs(np.asarray(sol.u, float) - ref.u).max()
        assert err <= EPS32 * max(1.0, np.abs(ref.u).max()), (name, err)


def test_too_few_iterations_is_reported_as_not_converged():
    """With one interior point iteration per solve the QP solver cannot converge; it says so
    (``info.converged`` is the solver's flag), and the filter reports the step as infeasible.
    The box-of-walls filter (K = 4) with a nominal action that would cross two walls."""
    x, u_nom = jnp.array([0.95, 0.95]), jnp.array([1.0, 1.0])
    for it, conv in ((30, True), (1, False)):
        flt = cbf_filter(h=box_barrier, dynamics_affine=single_integrator, alpha=1.0,
                         low=-2.0, high=2.0, iterations=it)  # fmt: skip
        _, _, info = flt.filter(flt.init(), x, u_nom)
        assert bool(info.converged) == conv and bool(info.feasible) == conv
        if not conv:
            assert float(info.delta) > 0  # the filter did act (not the nominal fast path)


def test_halfspace_projection_closed_form():
    rng = np.random.default_rng(0)
    for _ in range(5):
        u0 = rng.normal(size=3).astype(np.float32) * 0.1
        g = rng.normal(size=3).astype(np.float32)
        bb = np.float32(g @ u0 + 0.2)  # violated by 0.2
        u, s, lam = halfspace_projection(u0, g, bb, slack_weight=RHO)
        u_ref, s_ref = scipy_qp(u0, g[None], [bb], -10.0, 10.0)
        np.testing.assert_allclose(u, u_ref, atol=TOL)
        np.testing.assert_allclose(s, s_ref[0], atol=TOL)
        assert float(g @ u) >= bb - float(s) - 1e-6


# ---------------------------------------------------------------------------------------------
# Systems


def single_integrator(x):  # xdot = u, S = A = 2
    return jnp.zeros_like(x), jnp.eye(2, dtype=x.dtype)


def double_integrator(x):  # x = (p, v), pddot = u
    return jnp.array([x[1], 0.0]), jnp.array([[0.0], [1.0]])


def di_step(x, u, dt):  # exact zero-order-hold step of the double integrator
    p, v = x
    return jnp.array([p + v * dt + 0.5 * u[0] * dt**2, v + u[0] * dt])


CENTER = jnp.array([0.5, 0.0])


def disk_barrier(x):  # safe outside the disk of radius 0.5 around CENTER (convex in x)
    return jnp.sum((x - CENTER) ** 2) - 0.25


def box_barrier(x):  # safe inside the box |x_i| <= 1: four walls, K = 4
    return jnp.array([1.0 - x[0], 1.0 + x[0], 1.0 - x[1], 1.0 + x[1]])


DT = 0.1
GAMMA = 0.3
ALPHA = 1.0
BOUND = 2.0


def barrier_condition(form, x, u):
    """The exact barrier condition, computed independently: >= 0 when satisfied."""
    hx = disk_barrier(x)
    if form == "continuous":
        return 2.0 * (x - CENTER) @ u + ALPHA * hx
    return disk_barrier(x + DT * u) - (1.0 - GAMMA) * hx


def make_disk_filter(form):
    return cbf_filter(
        h=disk_barrier,
        dynamics_affine=single_integrator,
        alpha=ALPHA,
        form=form,
        gamma=GAMMA,
        dt=DT,
        low=-BOUND,
        high=BOUND,
        slack_weight=RHO,
    )


def random_safe_states_actions(rng, n):
    ang = rng.uniform(0, 2 * np.pi, n)
    rad = rng.uniform(0.55, 1.5, n)
    x = np.asarray(CENTER)[None] + rad[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
    u = rng.uniform(-1.5, 1.5, size=(n, 2))
    return jnp.asarray(x, jnp.float32), jnp.asarray(u, jnp.float32)


@pytest.mark.parametrize("form", ["continuous", "discrete"])
def test_filter_minimally_invasive_and_safe(form):
    flt = make_disk_filter(form)
    x, u = random_safe_states_actions(np.random.default_rng(1), 64)
    # eager vmap: both forms share one compilation of the (jitted) QP solver
    run = jax.vmap(lambda x, u: flt.filter(flt.init(), x, u))
    u_safe, state, info = run(x, u)
    conds = jax.jit(jax.vmap(lambda x, u: barrier_condition(form, x, u)))  # compiled once
    ok_nom = conds(x, u) >= 0
    assert 5 < int(ok_nom.sum()) < 59  # both cases are exercised
    # (a) nominal action satisfies the condition: returned unchanged, exactly
    np.testing.assert_array_equal(u_safe[ok_nom], u[ok_nom])
    assert np.all(info.delta[ok_nom] == 0) and np.all(state.interventions[ok_nom] == 0)
    # (b) otherwise the output satisfies the (exact) condition to the solver tolerance
    bad = ~ok_nom
    cond = conds(x, u_safe)
    assert np.all(cond[bad] >= -info.slack[bad, 0] - 1e-5)
    assert np.all(info.slack <= 1e-3) and np.all(info.feasible)
    assert np.all(info.delta[bad] > 0) and np.all(state.interventions[bad] == 1)
    assert np.all(u_safe >= -BOUND) and np.all(u_safe <= BOUND)
    # ... and it is the optimum of the QP (scipy on a few)
    for i in np.flatnonzero(np.asarray(bad))[:4]:
        xi, ui = np.asarray(x[i], float), np.asarray(u[i], float)
        hx = np.sum((xi - np.asarray(CENTER)) ** 2) - 0.25
        if form == "continuous":
            G, b = 2.0 * (xi - np.asarray(CENTER)), -ALPHA * hx
        else:  # linearised in u at u_nom
            y = xi + DT * ui
            G = 2.0 * (y - np.asarray(CENTER)) * DT
            b = (1 - GAMMA) * hx - (np.sum((y - np.asarray(CENTER)) ** 2) - 0.25) + G @ ui
        n = np.linalg.norm(G)  # the filter normalises each constraint row
        u_ref, s_ref = scipy_qp(ui, G[None] / n, [b / n], -BOUND, BOUND)
        np.testing.assert_allclose(u_safe[i], u_ref, atol=TOL)
        np.testing.assert_allclose(info.slack[i], s_ref * n, atol=TOL)


def test_control_affine_from_matches_analytic():
    def pend_affine(x):  # nonlinear f and g
        return jnp.array([x[1], -jnp.sin(x[0])]), jnp.array([[0.0], [1.0 / (1.0 + x[0] ** 2)]])

    def pend(x, u):
        f, g = pend_affine(x)
        return f + g @ u

    x, u0 = jnp.array([0.7, -0.3]), jnp.array([0.4])
    f, g = control_affine_from(pend)(x, u0)
    f_ref, g_ref = pend_affine(x)
    np.testing.assert_allclose(f, f_ref, atol=1e-6)
    np.testing.assert_allclose(g, g_ref, atol=1e-6)
    # a filter built from the general dynamics solves the analytic model's QP: a single
    # constraint u <= (alpha (1 - w) - f_w) / g_w (h = 1 - w), box inactive: half-space projection
    flt = cbf_filter(dynamics=pend, h=lambda x: 1.0 - x[1], low=-10.0, high=10.0, alpha=2.0)
    xs = jnp.array([[0.0, 0.95], [0.1, 0.95], [1.0, 0.2]])
    us = jnp.array([[1.0], [1.0], [-0.5]])
    # one eager call per state: the QP's program is the one the eager tests below compile too
    outs = [flt.filter(flt.init(), x, u) for x, u in zip(xs, us, strict=True)]
    ud, _, info = jax.tree.map(lambda *v: jnp.stack(v), *outs)
    for i in range(3):
        f, g = pend_affine(xs[i])
        a = -g[1:2, 0] / jnp.abs(g[1, 0])  # the filter normalises the row
        b = (f[1] - 2.0 * (1.0 - xs[i, 1])) / jnp.abs(g[1, 0])
        u_ref, _, _ = halfspace_projection(us[i], a, b, slack_weight=RHO)
        np.testing.assert_allclose(ud[i], u_ref, atol=1e-5)
    assert np.all(info.delta[:2] > 0) and info.delta[2] == 0


# ---------------------------------------------------------------------------------------------
# Rollouts

WALL_EPS = 0.05
DI_DT = 0.02


def wall_barrier(x):  # safe while p <= -eps (the wall is at p = 0)
    return -x[0] - WALL_EPS


def nominal_to_plus_one(x):
    return jnp.clip(jnp.array([4.0 * (1.0 - x[0]) - 3.0 * x[1]]), -1.0, 1.0)


def test_hocbf_double_integrator_never_crosses_the_wall():
    flt = hocbf(wall_barrier, double_integrator, 1.0, 1.0, low=-1.0, high=1.0)
    psi1 = hocbf_barrier(wall_barrier, double_integrator, 1.0)
    np.testing.assert_allclose(psi1(jnp.array([-1.0, 0.5])), [-0.5 + 0.95], atol=1e-6)

    def rollout(filtered):
        def body(carry, _):
            x, st = carry
            u = nominal_to_plus_one(x)
            if filtered:
                u, st, info = flt.filter(st, x, u)
                feas = info.feasible
            else:
                feas = jnp.array(True)
            return (di_step(x, u, DI_DT), st), (x, feas)

        _, (xs, feas) = lax.scan(body, (jnp.array([-2.0, 0.0]), flt.init()), None, length=400)
        return xs, feas

    xs_free, _ = jax.jit(lambda: rollout(False))()
    xs_safe, feas = jax.jit(lambda: rollout(True))()
    assert float(xs_free[:, 0].max()) > 0.5  # the nominal controller alone hits the wall
    assert float(xs_safe[:, 0].max()) < 0.0  # the filtered one never crosses it
    assert float(xs_safe[:, 0].max()) <= -WALL_EPS + 1e-3  # stays in the safe set itself
    assert float(xs_safe[-1, 0]) > -WALL_EPS - 0.2  # and gets close (not over-conservative)
    assert bool(jnp.all(feas))


def test_infeasibility_is_reported():
    # The point mass moves at 2 m/s towards the wall 0.3 m away; decelerating at 0.1 m/s^2
    # cannot keep psi_1 from decreasing: no admissible action satisfies the condition. With
    # generous bounds the same state is feasible.
    tight = hocbf(wall_barrier, double_integrator, 1.0, 1.0, low=-0.1, high=0.1)
    wide = hocbf(wall_barrier, double_integrator, 1.0, 1.0, low=-100.0, high=100.0)
    x, u_nom = jnp.array([-0.35, 2.0]), jnp.array([1.0])
    both = lambda x, u: (tight.filter(tight.init(), x, u), wide.filter(wide.init(), x, u))
    (u, _, info), (u2, _, info2) = both(x, u_nom)
    assert not bool(info.feasible)
    assert float(info.slack.max()) > 0.1
    np.testing.assert_allclose(u, [-0.1], atol=1e-6)  # the best it can do: full braking
    assert float(info.residual[0]) < 0  # the condition is reported as not met
    assert bool(info2.feasible) and float(info2.residual[0]) >= -float(info2.slack[0]) - 1e-5
    assert float(info2.slack[0]) < 1e-3 and float(u2[0]) < -0.1


@pytest.mark.parametrize("form", ["continuous", "discrete"])
def test_box_of_walls_keeps_point_inside(form):
    flt = cbf_filter(
        h=box_barrier,
        dynamics_affine=single_integrator,
        form=form,
        alpha=2.0,
        gamma=0.2,
        dt=DT,
        low=-2.0,
        high=2.0,
    )
    goals = jnp.array([[3.0, 2.0], [-4.0, 0.5], [0.0, -3.0], [-2.0, -2.0]])
    x0 = jnp.array([[0.0, 0.0], [0.5, -0.5], [-0.9, 0.9], [0.2, 0.1]])

    def rollout(x0, goal):
        def body(carry, _):
            x, st = carry
            u_nom = jnp.clip(2.0 * (goal - x), -2.0, 2.0)
            u, st, info = flt.filter(st, x, u_nom)
            x1 = x + DT * u
            return (x1, st), (x1, x + DT * u_nom, info.feasible)

        _, out = lax.scan(body, (x0, flt.init()), None, length=60)
        return out

    xs, xs_nom_step, feas = jax.jit(jax.vmap(rollout))(x0, goals)
    assert float(jnp.abs(xs).max()) <= 1.0 + 1e-3  # inside the box throughout
    assert float(jnp.abs(xs_nom_step).max()) > 1.1  # the nominal action would have left it
    assert bool(jnp.all(feas))
    # it slides along the walls towards the goal's projection on the box
    np.testing.assert_allclose(xs[:, -1], jnp.clip(goals, -1.0, 1.0), atol=0.05)


def test_margin_tightens_the_constraint():
    m = 0.3
    x, u_nom = jnp.array([0.5, 0.0]), jnp.array([0.4, 0.0])

    def run(form):
        kw = dict(h=box_barrier, dynamics_affine=single_integrator, form=form, dt=DT)
        kw.update(alpha=1.0, gamma=0.5, low=-2.0, high=2.0)
        plain = cbf_filter(**kw)
        tight = cbf_filter(margin=lambda x: jnp.full((4,), m), **kw)
        up, _, ip = plain.filter(plain.init(), x, u_nom)
        ut, _, it = tight.filter(tight.init(), x, u_nom)
        # ut satisfies the plain condition, so the plain filter returns it unchanged, with the
        # plain residual at ut
        u_again, _, ip_at_ut = plain.filter(plain.init(), x, ut)
        return up, ip, ut, it, u_again, ip_at_ut

    for form, (up, ip, ut, it, u_again, ip_at_ut) in zip(
        ["continuous", "discrete"],
        (run("continuous"), run("discrete")),
        strict=True,
    ):
        assert float(ip.delta) == 0.0, form  # fine without the margin ...
        assert float(it.delta) > 0.0 and float(ut[0]) < float(up[0]), form  # ... not with it
        assert bool(it.feasible)
        # the tightened condition is met, and it is the plain one minus the margin
        assert float(it.residual.min()) >= -float(it.slack.max()) - 1e-6
        np.testing.assert_array_equal(u_again, ut)
        np.testing.assert_allclose(ip_at_ut.residual - m, it.residual, atol=1e-5)


def test_filter_validates_arguments():
    with pytest.raises(ValueError):
        cbf_filter(h=box_barrier, low=-1.0, high=1.0)
    with pytest.raises(ValueError):
        cbf_filter(h=box_barrier, dynamics_affine=single_integrator, form="discrete", low=-1.0,
                   high=1.0)  # fmt: skip
    with pytest.raises(ValueError):
        cbf_filter(h=box_barrier, dynamics_affine=single_integrator, form="x", low=-1, high=1)
