"""mbrax.optim.minimise: L-BFGS reaches the minimiser, Adam is Adam, the early stop follows its
documented rule, and a step into a non-finite region keeps the best finite iterate.

Every objective is one branch of a ``lax.switch`` on a traced index, so each method compiles
its while loop once for all the problems here (float64 throughout).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from mbrax.optim import minimise

N = 4  # dimension of every problem
QUAD, ROSEN, BARRIER = 0, 1, 2
ITERATIONS = 200
EPS = float(np.finfo(np.float64).eps)

# the barrier problem's evaluations outside its domain (counted at run time)
_outside: list[int] = []


def _record_outside(bad):
    _outside.append(int(bad))


def _problems(A, x_star):
    def quad(x):  # strictly convex, minimiser x_star, minimum 0
        d = x - x_star
        return 0.5 * d @ A @ d

    def rosen(x):  # two uncoupled 2-D Rosenbrock functions: unique minimiser (1, 1, 1, 1)
        a, b = x[0::2], x[1::2]
        return jnp.sum(100.0 * (b - a**2) ** 2 + (1.0 - a) ** 2)

    def barrier(x):  # defined for x < 2 only: NaN value and gradient beyond
        f = jnp.sum((x - 3.0) ** 2 - jnp.sqrt(2.0 - x))
        jax.debug.callback(_record_outside, jnp.any(x > 2.0))
        return f

    return quad, rosen, barrier


def _loss(k, A, x_star):
    fs = _problems(A, x_star)
    return lambda x: lax.switch(k, fs, x)


@jax.jit
def _lbfgs(k, x0, A, x_star):
    return minimise(_loss(k, A, x_star), x0, iterations=ITERATIONS, method="lbfgs",
                    patience=10, tol=0.0)  # fmt: skip


def _adam_fn(relative, on_nonfinite):
    @jax.jit
    def run(k, x0, A, x_star, lr, patience, tol):
        return minimise(_loss(k, A, x_star), x0, iterations=ITERATIONS, method="adam", lr=lr,
                        patience=patience, tol=tol, relative=relative,
                        on_nonfinite=on_nonfinite)  # fmt: skip

    return run


_ADAM = {(r, nf): _adam_fn(r, nf) for r in (False, True) for nf in ("restart", "stop")}


@pytest.fixture(autouse=True)
def x64():
    with jax.enable_x64(True):
        yield


def _quadratic():
    """A with eigenvalues 1..100 (condition number 100) in a random basis; a random minimiser."""
    rng = np.random.default_rng(0)
    Q, _ = np.linalg.qr(rng.standard_normal((N, N)))
    lam = np.logspace(0, 2, N)
    return jnp.asarray(Q @ np.diag(lam) @ Q.T), jnp.asarray(rng.standard_normal(N)), lam[0]


def _taken(vals):
    """Steps taken: the loop fills values from the front; NaN marks the steps not taken (or a
    step whose loss was NaN, which the problems below only produce where stated)."""
    v = np.asarray(vals)
    return int(np.flatnonzero(~np.isnan(v)).max()) + 1


def _barrier_minimiser():
    """The root in (-inf, 2) of the barrier problem's derivative 2 (x - 3) + 1/(2 sqrt(2 - x)),
    increasing there (the function is strictly convex), by bisection."""
    lo, hi = 0.0, 2.0 - 1e-12
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if 2.0 * (mid - 3.0) + 0.5 / np.sqrt(2.0 - mid) < 0.0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def test_lbfgs_reaches_the_minimiser_of_a_strictly_convex_quadratic():
    A, x_star, lam_min = _quadratic()
    f = _loss(QUAD, A, x_star)
    x0 = jnp.zeros(N)
    x, vals = _lbfgs(QUAD, x0, A, x_star)
    g0 = float(jnp.linalg.norm(jax.grad(f)(x0)))
    g = float(jnp.linalg.norm(jax.grad(f)(x)))
    # L-BFGS converges superlinearly on a strictly convex quadratic; float64 limits the relative
    # gradient to about cond * eps = 2e-14, far below 1e-8
    assert g <= 1e-8 * g0, (g, g0)
    # strong convexity: |x - x*| <= |grad f(x)| / lambda_min
    assert float(jnp.linalg.norm(x - x_star)) <= 1e-8 * g0 / lam_min
    # it stopped early (no gain for `patience` steps once converged), and returned the best
    # iterate seen
    assert _taken(vals) < ITERATIONS, vals
    assert float(f(x)) <= np.nanmin(np.asarray(vals))


def test_lbfgs_solves_rosenbrock():
    A, x_star, _ = _quadratic()
    f = _loss(ROSEN, A, x_star)
    x0 = jnp.array([-1.2, 1.0, 1.5, -0.5])
    x, vals = _lbfgs(ROSEN, x0, A, x_star)
    g = float(jnp.linalg.norm(jax.grad(f)(x)))
    # a gradient of 1e-6 is far above the float64 floor (cond * eps ~ 1e-13); the Hessian at
    # (1, 1) has eigenvalues 0.4 and 1001.6 per pair, so |x - 1| ~ |g| / 0.4 = 2.5e-6 there
    assert g <= 1e-6, (x, g)
    assert float(jnp.max(jnp.abs(x - 1.0))) <= 1e-5, x
    assert _taken(vals) < ITERATIONS
    assert float(f(x)) <= np.nanmin(np.asarray(vals))


def test_lbfgs_converges_inside_the_domain_after_stepping_outside_it():
    A, x_star, _ = _quadratic()
    f = _loss(BARRIER, A, x_star)
    _outside.clear()
    x, vals = _lbfgs(BARRIER, jnp.zeros(N), A, x_star)
    jax.effects_barrier()
    assert sum(_outside) > 0  # some evaluation was outside the domain (NaN value, gradient)
    assert bool(jnp.all(jnp.isfinite(x))) and np.isfinite(float(f(x)))
    xs = _barrier_minimiser()
    g = float(jnp.max(jnp.abs(jax.grad(f)(x))))
    # the second derivative is at least 2: |x - x*| <= |f'(x)| / 2 per coordinate
    assert g <= 1e-8, (x, g)
    assert float(jnp.max(jnp.abs(x - xs))) <= g / 2 + 1e-12, (x, xs)
    assert float(f(x)) <= np.nanmin(np.asarray(vals))


def test_adam_takes_adams_first_step_and_lowers_the_objective():
    A, x_star, _ = _quadratic()
    f = _loss(QUAD, A, x_star)
    x0, lr = jnp.zeros(N), 0.05
    x, vals = _ADAM[False, "restart"](QUAD, x0, A, x_star, lr, 10, 0.0)
    v = np.asarray(vals)
    assert v[0] == float(f(x0))  # the value recorded for a step is that of its start
    # Adam's bias-corrected first step is lr * g / (|g| + 1e-8): lr * sign(g) up to a relative
    # 1e-8 / |g| of the step
    g0 = jax.grad(f)(x0)
    assert float(jnp.min(jnp.abs(g0))) > 1e-3
    np.testing.assert_allclose(v[1], float(f(x0 - lr * jnp.sign(g0))), rtol=1e-6)
    assert float(f(x)) < v[0] and float(f(x)) <= np.nanmin(v)


def _expected_steps(vals, patience, tol, relative):
    """Steps the documented rule takes given the losses: stop once ``patience`` steps in a row
    gained less than ``tol`` (``tol (1 + |best|)`` if relative) on the best value so far; the
    first finite step gains."""
    best, stall = np.inf, 0
    for i, val in enumerate(np.asarray(vals)):
        if not np.isfinite(best):
            gained = np.isfinite(val)
        else:
            margin = tol * (1.0 + abs(best)) if relative else tol
            gained = bool(val < best - margin)
        if np.isfinite(val) and val < best:
            best = val
        stall = 0 if gained else stall + 1
        if stall >= patience:
            return i + 1
    return len(vals)


@pytest.mark.parametrize("relative", [False, True])
def test_adam_stops_early_by_the_patience_rule(relative):
    A, x_star, _ = _quadratic()
    patience, tol = 3, 1e-3
    _, vals = _ADAM[relative, "restart"](QUAD, jnp.zeros(N), A, x_star, 0.05, patience, tol)
    taken = _taken(vals)
    assert taken < ITERATIONS, vals  # the gains fell below tol before the cap
    assert taken == _expected_steps(vals, patience, tol, relative), np.asarray(vals)[:taken]
    # the last `patience` steps gained less than tol each on the best value before them
    v = np.asarray(vals)[:taken]
    for i in range(taken - patience, taken):
        best = np.min(v[:i])
        margin = tol * (1.0 + abs(best)) if relative else tol
        assert not v[i] < best - margin, (i, v)


@pytest.mark.parametrize(
    "relative",
    [False, True],
)
def test_the_first_finite_step_gains(relative):
    """With a tolerance no step can beat, the first step gains and then ``patience`` steps do
    not: 1 + patience steps."""
    A, x_star, _ = _quadratic()
    patience = 3
    _, vals = _ADAM[relative, "restart"](QUAD, jnp.zeros(N), A, x_star, 0.05, patience, 1e9)
    assert _taken(vals) == 1 + patience, vals


@pytest.mark.parametrize("on_nonfinite", ["restart", "stop"])
def test_a_step_into_the_nan_region_keeps_the_best_finite_iterate(on_nonfinite):
    """Adam with a large step from 0 on the barrier problem: its third step lands beyond
    x = 2, where the loss and its gradient are NaN, so the next iterate is NaN."""
    A, x_star, _ = _quadratic()
    f = _loss(BARRIER, A, x_star)
    patience = 4
    x, vals = _ADAM[False, on_nonfinite](BARRIER, jnp.zeros(N), A, x_star, 0.7, patience, 0.0)
    v = np.asarray(vals)
    k = int(np.flatnonzero(np.isnan(v))[0])  # the step evaluated outside the domain
    assert k >= 1 and np.all(np.isfinite(v[:k])), v
    best = np.min(v[:k])
    # the result is the best finite iterate, not the NaN one
    assert bool(jnp.all(jnp.isfinite(x)) & jnp.all(x < 2.0)), x
    np.testing.assert_allclose(float(f(x)), best, rtol=1e-12)
    if on_nonfinite == "stop":
        assert np.all(np.isnan(v[k:])), v  # no step after the non-finite iterate
    else:
        # the next step starts from the best iterate; it runs until `patience` steps without
        # a gain
        np.testing.assert_allclose(v[k + 1], best, rtol=1e-12)
        assert k + 1 < _taken(vals) <= ITERATIONS
