"""Terminal values, closed-loop (policy) candidates and a policy's proposals in the planners."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from conftest import count_compiles
from mbrax.models.ensemble import ModelConfig, make_model
from mbrax.planners import make_planner
from mbrax.planners.lqr import dlqr
from mbrax.policy_rollout import oracle_policy_candidates, policy_candidates
from mbrax.rollout import model_objective, oracle_objective, policy_objective, propagate
from mbrax.tasks.point_mass import ACT_WEIGHT, POS_WEIGHT, VEL_WEIGHT, point_mass

DT = 0.1
TASK = point_mass(dt=DT)
A = np.array([[1.0, DT], [0.0, 1.0]])
B = np.array([[0.5 * DT**2], [DT]])
Q, R = np.diag([POS_WEIGHT, VEL_WEIGHT]), np.array([[ACT_WEIGHT]])
K, P = dlqr(A, B, Q, R)
MODEL = make_model(ModelConfig(members=2, hidden=(8,)), 2, 1)
REWARD = lambda o, a, o2: -(o2 @ o2) - 0.1 * a @ a  # noqa: E731
KEY = jax.random.PRNGKey(0)


def value(p, o):
    return -o @ p @ o


def qvalue(p, o, a):  # the true Q of the point mass: stage reward, then the value
    return TASK.reward(o, a, o) + value(p, TASK.dynamics(o, a))


def lqr_policy(k, o, z):
    return jnp.clip(-k @ o + z, -1.0, 1.0)


def test_discount_one_and_zero_value_give_the_plain_returns_exactly():
    params = MODEL.init(jax.random.PRNGKey(1))
    acts = jax.random.uniform(KEY, (6, 4, 1), minval=-1, maxval=1)
    obs = jnp.array([0.3, -0.2])
    zero = lambda p, o: jnp.zeros(())  # noqa: E731

    @jax.jit  # every pair in one program
    def pairs(params, obs, acts):
        out = []
        for method in ("tsinf", "ts1", "mean"):
            kw = dict(reward_fn=REWARD, method=method, particles=2)
            plain = model_objective(MODEL, params, obs, **kw)(KEY, acts)
            closed = model_objective(MODEL, params, obs, terminal_value=zero, discount=1.0, **kw)
            out.append((plain[0], closed(KEY, acts)[0]))
        oracle = dict(reward_fn=TASK.reward)
        plain = oracle_objective(TASK.dynamics, TASK.observe, obs, **oracle)(KEY, acts)[0]
        closed = oracle_objective(TASK.dynamics, TASK.observe, obs, terminal_value=zero, **oracle)
        out.append((plain, closed(KEY, acts)[0]))
        return out

    for plain, closed in pairs(params, obs, acts):
        np.testing.assert_array_equal(plain, closed)


def test_the_value_enters_once_discounted_and_not_after_a_termination():
    """Unit rewards and V = 5: sum_{t<H} g^t + g^H 5; with Q = 5 the last reward is replaced
    by g^(H-1) 5; a termination at the first step keeps its reward and no bootstrap."""
    params, g, h = MODEL.init(jax.random.PRNGKey(1)), 0.9, 4
    acts, obs = jnp.zeros((3, h, 1)), jnp.zeros(2)
    one = lambda o, a, o2: jnp.ones(())  # noqa: E731
    kw = dict(reward_fn=one, method="tsinf", particles=2, discount=g)
    v = model_objective(MODEL, params, obs, terminal_value=lambda p, o: p, value_params=5.0, **kw)
    q = model_objective(MODEL, params, obs, terminal_value=lambda p, o, a: p, value_params=5.0,
                        value_kind="q", **kw)  # fmt: skip
    geo = sum(g**t for t in range(h))
    ended = model_objective(MODEL, params, obs, terminal_value=lambda p, o: p, value_params=5.0,
                            terminated_fn=lambda o2: jnp.ones((), bool), **kw)  # fmt: skip
    end_o = oracle_objective(TASK.dynamics, TASK.observe, obs, reward_fn=one, discount=g,
                             terminated_fn=lambda o2: jnp.ones((), bool),
                             terminal_value=lambda p, o: p, value_params=5.0)  # fmt: skip
    # the four objectives in one program
    got_v, got_q, got_ended, got_end_o = jax.jit(
        lambda acts: [f(KEY, acts)[0] for f in (v, q, ended, end_o)]
    )(acts)
    np.testing.assert_allclose(got_v, geo + g**h * 5.0, rtol=1e-6)
    np.testing.assert_allclose(got_q, geo - g ** (h - 1) + g ** (h - 1) * 5.0, rtol=1e-6)
    np.testing.assert_allclose(got_ended, 1.0, rtol=1e-6)
    np.testing.assert_allclose(got_end_o, 1.0, rtol=1e-6)


def test_a_short_horizon_with_the_true_value_ranks_like_the_long_horizon():
    """Point mass (LQR): 3 steps plus V = -x'Px (or the true Q) against 3 steps followed by the
    optimal feedback for 200 steps (the long horizon's best continuation of every candidate)."""
    x0 = jnp.array([0.04, -0.01])  # small enough that the feedback stays inside the bounds
    short = jax.random.uniform(KEY, (16, 3, 1), minval=-0.1, maxval=0.1)
    x3 = jax.jit(
        jax.vmap(lambda s: jax.lax.scan(lambda x, a: (TASK.dynamics(x, a), None), x0, s)[0])
    )(short)
    k = jnp.asarray(K, jnp.float32)
    tail = oracle_policy_candidates(TASK.dynamics, TASK.observe, x0, lqr_policy, k,
                                    jnp.zeros((1, 200, 1)))  # fmt: skip
    zeros = jnp.zeros((1, 200, 1))
    tails = jax.jit(jax.vmap(lambda x: oracle_policy_candidates(TASK.dynamics, TASK.observe, x,
                                                         lqr_policy, k, zeros)[0]))(x3)  # fmt: skip
    assert tail.shape == (1, 200, 1)
    long = jnp.concatenate([short, tails], 1)
    oracle = lambda **kw: oracle_objective(TASK.dynamics, TASK.observe, x0,  # noqa: E731
                                           reward_fn=TASK.reward, **kw)  # fmt: skip
    ref = np.asarray(oracle()(KEY, long)[0])
    p = jnp.asarray(P, jnp.float32)
    for kw in (dict(terminal_value=value), dict(terminal_value=qvalue, value_kind="q")):
        got = np.asarray(oracle(value_params=p, **kw)(KEY, short)[0])
        np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-7)
        assert list(np.argsort(got)) == list(np.argsort(ref))
    plain = np.asarray(oracle()(KEY, short)[0])
    assert list(np.argsort(plain)) != list(np.argsort(ref))  # without V the ranking differs


def test_closed_loop_candidates_replay_open_loop_only_under_the_same_model():
    params = MODEL.init(jax.random.PRNGKey(1))
    other = jax.tree.map(lambda x: x * 1.5, MODEL.init(jax.random.PRNGKey(2)))
    obs, k = jnp.array([0.3, -0.2]), jnp.asarray(K, jnp.float32)
    noise = 0.3 * jax.random.normal(KEY, (5, 4, 1))
    kw = dict(reward_fn=REWARD, method="mean")

    @jax.jit  # the candidates, their scores and the trajectories in one program
    def scores(params, other):
        acts = policy_candidates(MODEL, params, KEY, obs, lqr_policy, k, noise)
        closed = policy_objective(MODEL, params, obs, lqr_policy, k, **kw)(KEY, noise)[0]
        replay = model_objective(MODEL, params, obs, **kw)(KEY, acts)[0]
        closed2 = policy_objective(MODEL, other, obs, lqr_policy, k, **kw)(KEY, noise)[0]
        replay2 = model_objective(MODEL, other, obs, **kw)(KEY, acts)[0]
        traj = propagate(MODEL, params, KEY, obs, noise, return_obs=True, policy=lqr_policy,
                         policy_params=k, particles=2, **dict(kw, method="tsinf"))  # fmt: skip
        return closed, replay, closed2, replay2, traj.actions

    closed, replay, closed2, replay2, traj_actions = scores(params, other)
    np.testing.assert_allclose(closed, replay, rtol=1e-5, atol=1e-6)
    assert np.max(np.abs(np.asarray(closed2) - np.asarray(replay2))) > 1e-3
    assert traj_actions.shape == (5, 2, 4, 1)


def test_a_planner_ranks_the_extra_candidates_with_its_population():
    """A good extra candidate is returned; without one the planner never finds it exactly."""
    target = jnp.linspace(-0.8, 0.8, 5)[:, None]
    objective = lambda key, a: (-jnp.sum((a - target) ** 2, (1, 2)), jnp.zeros(a.shape[0]))  # noqa: E731
    for name in ("icem", "cem", "mppi", "random"):
        kw = dict(horizon=5, low=(-1.0,), high=(1.0,), population=16)
        if name != "random":
            kw["iterations"] = 1
        if name in ("icem", "cem"):
            kw["elites"] = 4
        planner = make_planner(name, **kw)
        plan = jax.jit(lambda: planner.plan(planner.init(), KEY, None, objective,  # noqa: B023
                                            extra=target[None]))  # fmt: skip
        seq, _, info = plan()
        if name != "mppi":
            np.testing.assert_allclose(seq, target, atol=1e-6)
        assert float(info.best_return) > -1e-6


def test_a_new_value_or_policy_compiles_nothing():
    planner = make_planner("icem", horizon=4, low=(-1.0,), high=(1.0,), population=16, elites=4,
                           iterations=2)  # fmt: skip
    critic = make_model(ModelConfig(members=1, hidden=(8,)), 2, 1)

    def v(cp, o):
        return critic.predict(jax.tree.map(lambda x: x[0], cp), o, jnp.zeros(1)).reward

    @jax.jit
    def step(params, cparams, k, pstate, key, obs):
        noise = 0.1 * jax.random.normal(key, (3, 4, 1))
        extra = policy_candidates(MODEL, params, key, obs, lqr_policy, k, noise)
        objective = model_objective(MODEL, params, obs, reward_fn=REWARD, particles=2,
                                    terminal_value=v, value_params=cparams,
                                    discount=0.99)  # fmt: skip
        seq, pstate, info = planner.plan(pstate, key, obs, objective, extra=extra)
        return seq[0], pstate, info.best_return

    def episode(seed):
        params, cparams = (
            MODEL.init(jax.random.PRNGKey(seed)),
            critic.init(jax.random.PRNGKey(9 + seed)),
        )
        k, obs, pstate = jnp.asarray(K, jnp.float32) * seed, jnp.full(2, 0.1 * seed), planner.init()
        for i in range(2):
            a, pstate, ret = step(params, cparams, k, pstate, jax.random.PRNGKey(i + seed), obs)
        return float(ret)

    with count_compiles() as first:
        r1 = episode(1)
    with count_compiles() as second:
        r2 = episode(2)
    assert len(first) >= 1
    assert len(second) == 0, f"{len(second)} compilations with a new value and policy"
    assert np.isfinite(r1) and np.isfinite(r2)
