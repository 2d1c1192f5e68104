"""The moments PILCO's rollout uses (mbrax.moment_rollout) against large Monte-Carlo samples.

Only the cases where the code's moments are exact are compared to a tight bound (5 Monte-Carlo
standard errors of each mean, covariance and cross-covariance entry, with a fixed sample):

* the augmented state ``z = [x, sin, cos]`` of a Gaussian state (exact trigonometric moments);
* the linear controller's output before squashing, a linear map of z, for the cart-pole
  problem itself (exact first two moments although z is not Gaussian);
* the squashed action ``u_max sin(W x + b)`` where ``W x + b`` is Gaussian (controller weights
  on the state only), against the action the real rollouts apply (``policy_action``); only the
  state rows of ``cov(z, u)`` are exact (Stein's lemma needs a linear function on one side);
* the RBF controller's output at a Gaussian input;
* the moment-matched state after one GP step from a Gaussian state with a constant action (the
  GP input is then Gaussian, where moment matching gives the exact mean and covariance of the
  particle step), and after two steps from a known state (its first step's prediction is the
  GP's Gaussian predictive, so the second step again has a Gaussian input).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbrax.models.gp import make_gp
from mbrax.moment_rollout import (
    PILCOProblem,
    _ctrl_apply,
    _ctrl_moments,
    _prepare,
    augment,
    augment_moments,
    cartpole_problem,
    policy_action,
    propagate_mm,
    propagate_particles,
)
from mbrax.policies.controllers import LinearController, rbf_init, sin_squash_moments

N_MC = 200_000
Z = 5.0  # standard errors


@pytest.fixture(autouse=True)
def x64():
    with jax.enable_x64(True):
        yield


def _gaussian(seed, D, scale):
    rng = np.random.default_rng(seed)
    m = jnp.asarray(scale * rng.standard_normal(D))
    B = scale * rng.standard_normal((D, D))
    S = jnp.asarray(B @ B.T + 0.05 * scale**2 * np.eye(D))
    xs = m + jax.random.normal(jax.random.key(seed), (N_MC, D)) @ jnp.linalg.cholesky(S).T
    return m, S, xs


def _se_mean(y):
    return np.std(y, axis=0) / np.sqrt(len(y))


def _cov_and_se(a, b):
    """Sample cross-covariance [da, db] and the standard error of each entry (the standard
    deviation of the centred products over sqrt(n))."""
    a = np.asarray(a) - np.mean(a, axis=0)
    b = np.asarray(b) - np.mean(b, axis=0)
    prod = a[:, :, None] * b[:, None, :]
    return prod.mean(0), prod.std(0) / np.sqrt(len(a))


def _check(M, V, y, cross=None, x=None):
    """Mean M and covariance V of samples y, and cov(x, y) = cross, each entry within Z
    standard errors (1e-12 absolute for exactly degenerate entries)."""
    y = np.asarray(y)
    M, V = np.asarray(M), np.asarray(V)
    assert np.all(np.abs(M - y.mean(0)) <= Z * _se_mean(y) + 1e-12), (M, y.mean(0))
    V_mc, se = _cov_and_se(y, y)
    assert np.all(np.abs(V - V_mc) <= Z * se + 1e-12), (V, V_mc, se)
    if cross is not None:
        C_mc, se = _cov_and_se(x, y)
        assert np.all(np.abs(np.asarray(cross) - C_mc) <= Z * se + 1e-12), (cross, C_mc, se)


def test_augmented_state_moments():
    prob = cartpole_problem()
    m, S, xs = _gaussian(0, 4, 0.7)
    mz, Sz = jax.jit(augment_moments, static_argnums=0)(prob, m, S)
    zs = jax.jit(jax.vmap(lambda x: augment(prob, x)))(xs)
    assert float(jnp.std(xs[:, 2])) > 0.3  # a wide angle: sin and cos far from linear
    _check(mz, Sz, zs)


def test_linear_controller_before_squashing_on_the_cartpole_problem():
    prob = cartpole_problem()
    ip = np.asarray(prob.policy_idx)
    m, S, xs = _gaussian(1, 4, 0.6)
    rng = np.random.default_rng(1)
    ctrl = LinearController(jnp.asarray(rng.standard_normal((1, 5))), jnp.array([0.2]))

    @jax.jit
    def moments(m, S):
        mz, Sz = augment_moments(prob, m, S)
        Mu, Su, Cu = _ctrl_moments(_prepare(ctrl), mz[ip], Sz[np.ix_(ip, ip)])
        return Mu, Su, Sz[:, ip] @ Cu  # cov(z, u~)

    Mu, Su, cov_zu = moments(m, S)
    zs = jax.vmap(lambda x: augment(prob, x))(xs)
    us = jax.vmap(lambda z: _ctrl_apply(_prepare(ctrl), z[ip]))(zs)
    _check(Mu, Su, us, cov_zu, zs)


@pytest.mark.parametrize("seed", [0, 1])
def test_squashed_linear_controller_against_the_applied_action(seed):
    """Weights on p, v, omega only: u~ = W x + b is Gaussian, the sine squashing's moments are
    exact, and so is cov(x, u); the samples are the actions of ``policy_action``."""
    prob = cartpole_problem()
    ip = np.asarray(prob.policy_idx)
    m, S, xs = _gaussian(10 + seed, 4, 0.5)
    rng = np.random.default_rng(seed)
    W = np.zeros((1, 5))
    W[0, :3] = 1.5 * rng.standard_normal(3)  # [p, v, omega]; sin, cos get 0
    ctrl = LinearController(jnp.asarray(W), jnp.array([0.3 - 0.6 * seed]))

    @jax.jit
    def moments(m, S):
        mz, Sz = augment_moments(prob, m, S)
        Mu_, Su_, Cu_ = _ctrl_moments(_prepare(ctrl), mz[ip], Sz[np.ix_(ip, ip)])
        Mu, Su, Csq = sin_squash_moments(Mu_, Su_, jnp.asarray(prob.u_max))
        return Mu, Su, (Sz[:, ip] @ Cu_ @ Csq)[:4]  # the state rows of cov(z, u)

    Mu, Su, cov_xu = moments(m, S)
    us = jax.jit(jax.vmap(lambda x: policy_action(prob, ctrl, x)))(xs)
    assert float(jnp.std(us)) > 0.2  # the squashing is far from linear
    _check(Mu, Su, us, cov_xu, xs)


def test_rbf_controller_at_a_gaussian_input():
    m, S, zs = _gaussian(20, 5, 0.5)
    ctrl = rbf_init(jax.random.key(3), m, S, 2, n=20, target_std=1.0,
                    log_ell=jnp.log(jnp.array([0.8, 1.2, 1.0, 0.9, 1.5])))  # fmt: skip

    @jax.jit
    def moments(m, S):
        M, V, C = _ctrl_moments(_prepare(ctrl), m, S)
        return M, V, S @ C

    M, V, cov_zu = moments(m, S)
    us = jax.jit(jax.vmap(lambda z: _ctrl_apply(_prepare(ctrl), z)))(zs)
    assert float(jnp.min(jnp.std(us, axis=0))) > 0.05  # a non-trivial function of z
    _check(M, V, us, cov_zu, zs)


# A 2-D state, one action; the GP models x' - x from [x, u] (j = [x, sin x_1, cos x_1, u]: the
# angle's sine and cosine are left out of the GP input, which stays Gaussian).
PROB = PILCOProblem(state_dim=2, angles=(1,), policy_idx=(0, 1), gp_idx=(0, 1, 4),
                    u_max=(1.0,), cost_idx=(0,), cost_target=(0.0,), cost_A=((1.0,),),
                    width=1.0)  # fmt: skip


def _gp():
    rng = np.random.default_rng(7)
    X = rng.uniform(-1.5, 1.5, (40, 3))
    Y = np.stack([0.4 * np.sin(2 * X[:, 0]) + 0.3 * X[:, 1] * X[:, 2],
                  -0.5 * X[:, 0] + 0.3 * np.cos(2 * X[:, 1])], 1)  # fmt: skip
    Y = Y + 0.05 * rng.standard_normal(Y.shape)
    log_ell = jnp.log(jnp.array([[0.6, 0.9, 1.0], [0.8, 0.5, 1.2]]))
    return make_gp(log_ell, jnp.log(jnp.array([0.5, 0.6])), jnp.log(jnp.array([0.05, 0.08])),
                   jnp.asarray(X), jnp.asarray(Y))  # fmt: skip


# a constant action: u = u_max sin(b)
CONST = LinearController(jnp.zeros((1, 2)), jnp.array([0.7]))


@pytest.mark.parametrize("start", ["gaussian", "point"])
def test_moment_matched_state_against_particles_through_the_same_gp(start):
    gp = _gp()
    m0 = jnp.array([0.2, -0.3])
    if start == "gaussian":  # one step from a Gaussian state
        S0, steps = jnp.array([[0.3, 0.1], [0.1, 0.2]]), 1
    else:  # two steps from a known state
        S0, steps = jnp.zeros((2, 2)), 2
    ms, Ss, _ = jax.jit(propagate_mm, static_argnums=(0, 5))(PROB, gp, CONST, m0, S0, steps)
    xs, _ = jax.jit(propagate_particles, static_argnums=(0, 6, 7))(
        PROB, gp, CONST, jax.random.key(5), m0, S0, steps, N_MC
    )
    # the states spread over the GP's curvature (the test would be weak for a linear map)
    assert float(jnp.min(jnp.diagonal(Ss[-1]))) > 0.01
    x_prev = xs[-2] if steps == 2 else None
    _check(ms[-1], Ss[-1], xs[-1])
    if x_prev is not None:
        # the first step from a point is Gaussian with the GP's predictive moments
        _check(ms[0], Ss[0], x_prev)
