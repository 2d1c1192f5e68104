"""Filters through learned models: minimally invasive, the tightened condition holds, and the
margin keeps a model error from walking the system through the wall."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbrax import tasks
from mbrax.models import ModelConfig
from mbrax.models.ensemble import make_model
from mbrax.safety.barriers import wall_barrier
from mbrax.safety.learned import ensemble_cbf_filter, gaussian_cbf_filter, model_filter

GAMMA = 0.3


@pytest.fixture(scope="module")
def ensemble():
    """Untrained members: they disagree, which is all the margin needs."""
    model = make_model(ModelConfig(members=4, hidden=(16,)), 2, 1)
    params = model.init(jax.random.PRNGKey(0))
    return model, params


KAPPA = 1.5  # the margin of the filter checked on random states
N = 300  # random states
LARGER_OBS, LARGER_U = jnp.array([-0.6, 0.5]), jnp.array([1.0])  # one state, three margins
LARGER_KAPPAS = jnp.array([0.0, 1.0, 3.0])


@pytest.fixture(scope="module")
def filtered(ensemble):
    """The ensemble filter on N random states and nominal actions with kappa = KAPPA, then on
    one state with the kappas of LARGER_KAPPAS: one compiled program (kappa traced) for both
    tests below. Returns (obs, u_nom, u_safe, state, info) of the N random ones and
    (u_safe, info) of the others."""
    model, params = ensemble

    def run(obs, u_nom, kappa):
        flt = ensemble_cbf_filter(model, params, barrier=wall_barrier, low=-1.0, high=1.0,
                                  gamma=GAMMA, kappa=kappa)  # fmt: skip
        return flt.filter(flt.init(), obs, u_nom)

    k1, k2 = jax.random.split(jax.random.PRNGKey(1))
    obs = jax.random.uniform(k1, (N, 2), minval=jnp.array([-2.0, -1.0]), maxval=jnp.array(
        [-0.05, 1.0]))  # fmt: skip
    u_nom = jax.random.uniform(k2, (N, 1), minval=-1.0, maxval=1.0)
    n = len(LARGER_KAPPAS)
    u, state, info = jax.jit(jax.vmap(run))(
        jnp.concatenate([obs, jnp.broadcast_to(LARGER_OBS, (n, 2))]),
        jnp.concatenate([u_nom, jnp.broadcast_to(LARGER_U, (n, 1))]),
        jnp.concatenate([jnp.full((N,), KAPPA), LARGER_KAPPAS]),
    )
    u, state, info = (jax.tree.map(np.asarray, x) for x in (u, state, info))
    head, tail = (lambda x: x[:N]), (lambda x: x[N:])
    return (
        (obs, u_nom, head(u), jax.tree.map(head, state), jax.tree.map(head, info)),
        (tail(u), jax.tree.map(tail, info)),
    )


def test_ensemble_filter_is_minimally_invasive_and_enforces_the_margin(ensemble, filtered):
    model, params = ensemble
    kappa = KAPPA
    (obs, u_nom, u, state, info), _ = filtered

    # the condition, recomputed by hand from the members at the returned and nominal actions
    def cond(o, a):
        hs = jax.jit(jax.vmap(lambda p: wall_barrier(model.predict(p, o, a)[0])))(params)
        return hs.mean(0) - kappa * hs.std(0) - (1 - GAMMA) * wall_barrier(o)

    conds = jax.jit(jax.vmap(cond))  # one compiled program for both
    c_nom = np.asarray(conds(obs, u_nom))[:, 0]
    c_safe = np.asarray(conds(obs, jnp.asarray(u)))[:, 0]
    safe_nom = c_nom >= 0
    assert 20 < safe_nom.sum() < 280
    # nominal action already safe: returned exactly, filter inactive
    np.testing.assert_array_equal(u[safe_nom], np.asarray(u_nom)[safe_nom])
    assert not info.active[safe_nom].any()
    # otherwise: the tightened condition holds where it is feasible, infeasibility is reported
    fix = ~safe_nom & info.feasible
    assert fix.sum() >= 5 and info.active[fix].all()
    assert c_safe[fix].min() > -1e-3, c_safe[fix].min()
    np.testing.assert_allclose(info.residual[:, 0], c_safe, atol=1e-4)
    assert (np.abs(u) <= 1.0).all()
    # where it is reported infeasible, the QP needed slack, the condition is missed, or the QP
    # did not converge; the nominal action needs no QP
    bad = ~safe_nom & ~info.feasible
    assert ((info.slack[bad, 0] > 0) | (info.residual[bad, 0] < 0) | ~info.converged[bad]).all()
    assert info.converged[safe_nom].all()
    assert int(np.asarray(state.interventions).sum()) == int(info.active.sum())


def test_larger_margin_is_more_conservative(filtered):
    _, (u, info) = filtered  # LARGER_OBS and LARGER_U filtered with the kappas 0, 1 and 3
    (u0, u1, u2), (m0, m1, m2) = u[:, 0], info.margin[:, 0]
    assert m0 == 0.0 and 0 < m1 < m2
    assert u2 < u1 <= u0


def wall_episode(flt_fn, steps=120):
    """Closed loop on the true wall with a greedy nominal action (full throttle to the goal)."""
    task = tasks.make("wall")
    x0 = jnp.array([-1.0, 0.0])

    def step(x, _):
        u, _, info = flt_fn(x, jnp.array([1.0]))
        x2 = task.dynamics(x, u)
        return x2, (task.constraints(x2)[0], info.feasible)

    return jax.lax.scan(step, x0, None, length=steps)[1]


def test_margin_keeps_a_biased_model_out_of_the_wall():
    """The model believes the point moves slower than it does; its predictive std covers the
    error. Without the margin the filter lets it through the wall, with it it does not."""
    dt, bias = 0.05, 0.5

    def predict(obs, u):  # wrong: positions advance at half the true velocity
        p, v = obs[0], obs[1]
        mean = jnp.stack([p + bias * dt * v + 0.5 * dt**2 * u[0], v + dt * u[0]])
        var = jnp.stack([(0.6 * dt * v) ** 2, jnp.zeros(())])
        return mean, var

    def filt(kappa):
        flt = gaussian_cbf_filter(predict, barrier=wall_barrier, low=-1.0, high=1.0,
                                  gamma=GAMMA, kappa=kappa, offset=1e-3)  # fmt: skip
        return lambda x, u: flt.filter(flt.init(), x, u)

    # kappa traced: one compiled episode for both filters
    run = jax.jit(lambda kappa: wall_episode(filt(kappa)))
    h0, _ = run(jnp.float32(0.0))
    h2, feas2 = run(jnp.float32(1.0))
    assert np.asarray(h0).min() < 0  # model error walks it through the wall
    assert np.asarray(h2).min() >= 0 and np.asarray(feas2).all()
    assert np.asarray(h2)[-1] < 0.3  # ... while it still gets close


def test_a_qp_that_did_not_converge_is_reported_infeasible():
    """One interior point iteration per QP solve: where the filter needs the QP, the step is
    reported as not converged and infeasible; where the nominal action is safe it is returned
    as it is (clipped), converged and feasible. The nominal 1.5 lies outside the bounds, so the
    QP is solved (not the closed form of one constraint)."""
    task = tasks.make("wall")
    obs = jnp.array([[-0.5, 0.64], [-1.5, 0.0]])  # approaching the wall; far away and at rest
    u_nom = jnp.array([[1.5], [1.5]])

    def run(iterations):
        flt = model_filter(task.dynamics, barrier=wall_barrier, low=-1.0, high=1.0, gamma=GAMMA,
                           iterations=iterations)  # fmt: skip
        return jax.jit(jax.vmap(lambda o, u: flt.filter(flt.init(), o, u)[2]))(obs, u_nom)

    full, short = run(30), run(1)
    # far away the clipped nominal action (delta 0.5) is returned; near the wall it is not
    assert float(full.delta[1]) == 0.5 and float(full.delta[0]) > 0.6
    assert np.asarray(full.converged).all() and np.asarray(full.feasible).all()
    assert np.asarray(short.converged).tolist() == [False, True]
    assert np.asarray(short.feasible).tolist() == [False, True]


def test_true_model_filter_never_crosses_the_wall():
    task = tasks.make("wall")
    flt = model_filter(task.dynamics, barrier=wall_barrier, low=-1.0, high=1.0, gamma=GAMMA,
                       offset=1e-3)  # fmt: skip
    h, feas = jax.jit(lambda: wall_episode(lambda x, u: flt.filter(flt.init(), x, u)))()
    assert np.asarray(feas).all() and np.asarray(h).min() >= 0
    assert np.asarray(h)[-1] < 0.05  # it ends up near the wall, stopped
