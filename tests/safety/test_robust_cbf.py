"""The robust CBF filter (cbf_filter(disturbance=D), SafetyConfig.disturbance): the margin is
the dual norm of dh/dx times D, D = 0 is the filter as it was, and on the wall task with its
exact dynamics a push toward the wall within D at every step never leaves the safe set with
the tightened filter while the nominal one does leave it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbrax import acting
from mbrax.cli.common import UsageError, _parse
from mbrax.cli.train import TrainArgs, _pets_config
from mbrax.safety.cbf import cbf_filter, disturbance_margin
from mbrax.safety.config import SafetyConfig
from mbrax.tasks.disturbances import Disturbance, disturbed
from mbrax.tasks.wall import EPS, WALL, WALL_A_BRAKE, wall_barrier, wall_constraints, wall_task


def test_the_margin_is_the_dual_norm_of_the_gradient_times_the_bound():
    x = jnp.array([-0.4, 0.3])
    # braking barrier: dh/dp = -1, dh/dv = -|v| / a_brake
    m = disturbance_margin(wall_barrier, x, 0.02)
    np.testing.assert_allclose(m, [0.02 * (1 + 0.3 / WALL_A_BRAKE)], rtol=1e-6)
    # a box bound per dim: only the velocity's term
    m = disturbance_margin(wall_barrier, x, jnp.array([0.0, 0.02]))
    np.testing.assert_allclose(m, [0.02 * 0.3 / WALL_A_BRAKE], rtol=1e-6)
    # several barriers, one margin each; for an affine h it is the exact worst case over the box
    a = jnp.array([[1.0, -2.0], [0.5, 0.0]])
    h = lambda z: a @ z + 1.0
    d = jnp.array([0.1, 0.3])
    corners = jnp.array([[sx * d[0], sy * d[1]] for sx in (-1, 1) for sy in (-1, 1)])
    worst = jnp.min(jax.jit(jax.vmap(lambda w: h(x + w)))(corners), axis=0)
    np.testing.assert_allclose(h(x) - disturbance_margin(h, x, d), worst, rtol=1e-6)


def _filters(**kw):
    task = wall_task()
    common = dict(h=wall_barrier, dynamics=task.dynamics, form="discrete", gamma=0.3,
                  low=-1.0, high=1.0)  # fmt: skip
    return cbf_filter(**common), cbf_filter(**common, **kw)


def test_a_zero_bound_is_the_filter_as_it_was():
    plain, zero = _filters(disturbance=0.0)
    xs = jax.random.uniform(jax.random.PRNGKey(0), (32, 2), minval=-0.6, maxval=0.6)
    # eagerly, one state at a time: the QP's program is then the one of the unbatched eager
    # calls of the tests below, compiled once for all of them
    run = lambda f: jnp.stack([f.filter(f.init(), x, jnp.ones(1))[0] for x in xs])
    np.testing.assert_array_equal(run(plain), run(zero))
    with pytest.raises(ValueError, match=">= 0"):
        _filters(disturbance=-0.1)


def test_the_tightened_filter_brakes_by_exactly_the_margin():
    # the wall's discrete dynamics are affine in u: h(F(x, u)) = c + a u exactly up to the
    # braking barrier's v|v| curvature; with v_next > 0 the tightened condition's solution is
    # where h - m at the next state meets (1 - gamma) h(x)
    plain, robust = _filters(disturbance=0.01)
    x = jnp.array([-0.3, 0.6])
    u0, _, i0 = plain.filter(plain.init(), x, jnp.ones(1))
    u1, _, i1 = robust.filter(robust.init(), x, jnp.ones(1))
    assert i0.feasible and i1.feasible and float(u1[0]) < float(u0[0]) < 1.0
    xn = wall_task().dynamics(x, u1)
    lhs = wall_barrier(xn) - disturbance_margin(wall_barrier, xn, 0.01)
    # one linearisation in u: exact to the barrier's curvature, (dt du)^2 / (2 a_brake)
    tol = (0.05 * float(1.0 - u1[0])) ** 2 / (2 * WALL_A_BRAKE) + 1e-5
    np.testing.assert_allclose(lhs, 0.7 * wall_barrier(x), atol=tol)


def test_the_continuous_form_gains_the_margin_on_its_right():
    # xdot = u, h = 1 - x: -u + alpha h >= D |dh/dx| = D, so u <= alpha h - D
    flt = cbf_filter(h=lambda x: 1.0 - x[0], dynamics_affine=lambda x: (jnp.zeros(1),
                     jnp.ones((1, 1))), low=-5.0, high=5.0, alpha=2.0,
                     disturbance=0.3)  # fmt: skip
    u, _, info = flt.filter(flt.init(), jnp.array([0.5]), jnp.array([4.0]))
    np.testing.assert_allclose(u, [2.0 * 0.5 - 0.3], atol=1e-3)


# The guarantee. Wall task, exact dynamics, the greedy action u = +1 (into the wall) filtered
# through the headway barrier h(x) = (WALL - EPS - p) - K v, affine in the state, so the
# discrete condition and the margin are exact: the filter's condition
#   h(F(x, u)) - K D >= (1 - gamma) h(x) + M
# gives h(F(x, u) + w) >= (1 - gamma) h(x) + M - slack >= 0 for every push 0 <= w_v <= D, by
# induction from h(x_0) > 0 (M = 1e-3 covers the QP's slack, at most 1e-5 here: asserted).
# h >= 0 implies the constraint p <= WALL - EPS while v >= 0; when the push leaves v < 0 the
# cart moves away, by at most dt v / 2 past its last point with v >= 0 (K > dt / 2), so the
# constraint holds at every step. Without the margin the filter rides its boundary while the
# push lowers h by K w_v per step: h settles at (M - K w_v) / gamma with v = w_v / 2 > 0,
# where p = WALL - EPS - K v - h > WALL - EPS, a violation, for every w_v > M / (K (1 - gamma/2)).
K, D, M, GAMMA = 1.0, 0.02, 1e-3, 0.3
N_EP, LEN = 48, 150


def headway(x):
    return jnp.stack([WALL - EPS - x[0] - K * x[1]])


@jax.jit
def robust_episodes(keys, pushes, t0s, bound):
    task = wall_task(episode_len=LEN, init_noise=0.05)
    flt = cbf_filter(h=headway, dynamics=task.dynamics, form="discrete", gamma=GAMMA, low=-1.0,
                     high=1.0, margin=lambda x: jnp.full((1,), M),
                     disturbance=jnp.array([0.0, 1.0]) * bound)  # fmt: skip

    def act(s, key, obs, task_state):
        u, _, info = flt.filter(flt.init(), obs, jnp.ones(1))
        return u, s, (info.feasible, info.slack)

    def one(key, push, t0):
        pushed = disturbed(task, Disturbance("step", "dynamics", push, t0, dims=(1,)))
        return acting.episode(pushed, acting.actor(act), key)

    ep = jax.jit(jax.vmap(one))(keys, pushes, t0s)
    hc = jax.jit(jax.vmap(jax.vmap(wall_constraints)))(ep.x[:, 1:])[..., 0]
    hb = jax.jit(jax.vmap(jax.vmap(headway)))(ep.x[:, 1:])[..., 0]
    return hc, hb, *ep.extras


def test_within_the_bound_no_violation_with_the_tightened_filter_and_without_it_all_violate():
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(0), 3)
    keys = jax.random.split(k1, N_EP)
    # a push toward the wall on the velocity from a random step on: the worst case for h is the
    # full D (dh/dv = -K < 0); the magnitudes drawn within [D / 2, D]
    pushes = jax.random.uniform(k2, (N_EP,), minval=D / 2, maxval=D)
    t0s = jax.random.randint(k3, (N_EP,), 0, 30)
    hc, hb, feasible, slack = map(np.asarray, robust_episodes(keys, pushes, t0s, D))
    assert feasible.all() and slack.max() <= 1e-5 < M  # the premises of the guarantee
    assert hb.min() >= 0.0 and hc.min() >= 0.0  # 0 violations over every episode and step
    hc0, hb0, feasible0, _ = map(np.asarray, robust_episodes(keys, pushes, t0s, 0.0))
    assert feasible0.all()  # the nominal filter believes it is safe ...
    assert (hc0.min(axis=1) < 0).all()  # ... and every episode violates the constraint
    # with a push of w >= D / 2 it settles at (M - K w) / gamma (to 10 %) below its boundary
    np.testing.assert_array_less(hb0[:, -1], 0.9 * (M - K * D / 2) / GAMMA)


def test_safety_config_and_both_flags():
    assert SafetyConfig().disturbance == 0.0
    with pytest.raises(ValueError, match="disturbance"):
        SafetyConfig(disturbance=-0.01)
    for flags in (["--safety.disturbance", "0.05"], ["--safety-disturbance", "0.05"]):
        args = _parse(TrainArgs, ["--task", "wall", "--safety", "cbf", *flags],
                      prog="mbrax train pets")  # fmt: skip
        assert _pets_config(args).safety.disturbance == 0.05
    with pytest.raises(UsageError, match="disturbance"):
        _pets_config(_parse(TrainArgs, ["--safety-disturbance", "-1"], prog="mbrax train pets"))


def test_the_learned_model_filters_lower_the_next_barrier_by_the_robust_margin():
    from mbrax.models import ModelConfig
    from mbrax.models.ensemble import make_model
    from mbrax.safety.learned import ensemble_cbf_filter, model_filter

    model = make_model(ModelConfig(members=3, hidden=(16,)), 3, 1)
    params = model.init(jax.random.PRNGKey(0))
    c = jnp.asarray([1.0, -2.0, 0.5])
    barrier = lambda o: jnp.stack([c @ o + 10.0, -(c @ o) + 10.0])  # affine, far from 0
    obs, u, d = jnp.asarray([0.3, -0.2, 0.5]), jnp.asarray([0.1]), 0.02
    margin = float(jnp.sum(jnp.abs(c))) * d  # |dh/dx|_1 D, the same for both barriers
    for make in (
        lambda **kw: ensemble_cbf_filter(model, params, barrier=barrier, **kw),
        lambda **kw: model_filter(lambda o, a: o + 0.1 * a, barrier=barrier, **kw),
    ):
        # the bound traced (as the filters take it): one compilation for both bounds
        @jax.jit
        def h_next(dist, make=make):
            flt = make(low=-1.0, high=1.0, disturbance=dist, sqp_steps=1)
            return flt.filter(flt.init(), obs, u)[2].h_next

        h = [np.asarray(h_next(jnp.float32(dist))) for dist in (0.0, d)]
        np.testing.assert_allclose(h[0] - h[1], margin, rtol=1e-4)


def test_pets_passes_the_disturbance_bound_to_its_filter():
    from mbrax import tasks
    from mbrax.algos.pets import PETS, PETSConfig
    from mbrax.models import ModelConfig

    task = tasks.make("wall")
    h = []
    for d in (0.0, 0.01):
        cfg = PETSConfig(episodes=1, ensemble=ModelConfig(members=2, hidden=(8,)),
                         safety=SafetyConfig(filter="cbf", disturbance=d))  # fmt: skip
        pets = PETS(task, cfg, seed=0)
        obs = jnp.asarray(task.observe(jnp.asarray([0.5, 0.2])))
        # eagerly: its QP is the one compiled for the eager filter calls above
        _, info = pets._filter(pets.params, pets.elites, obs, None, jnp.zeros(1))
        h.append(np.asarray(info.h_next))
    assert np.all(h[1] < h[0])  # the next barrier values are lowered by the robust margin
