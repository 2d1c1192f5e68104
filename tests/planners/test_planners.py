"""Tests of the sampling planners (random shooting, CEM, iCEM, MPPI).

Every objective here is a ``Problem`` passed to the jitted plan function as an argument, so each
planner configuration is compiled once and reused by the optimum, bound, constraint and warm-start
tests.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbrax.planners import PLANNERS, colored_noise, make_planner
from mbrax.planners._common import shift

LOW = (-1.0, -2.0)
HIGH = (1.0, 0.5)
A = 2
NAMES = ("random", "cem", "icem", "mppi")

# name -> (horizon, hyperparameters). Random shooting cannot resolve a 10-dimensional optimum with
# a modest population, so it gets a shorter horizon.
CONFIGS = {
    "random": (2, dict(population=4000)),
    "cem": (5, dict(population=200, elites=20, iterations=10)),
    "icem": (5, dict(population=300, elites=20, iterations=8)),
    "mppi": (5, dict(population=300, iterations=10, temperature=0.1, noise_std=0.2)),
}
# Max-abs tolerances on the planned actions: interior optimum, optimum on the bound.
TOL_INTERIOR = {"random": 0.3, "cem": 0.05, "icem": 0.15, "mppi": 0.1}
TOL_BOUND = {"random": 0.6, "cem": 0.15, "icem": 0.25, "mppi": 0.1}


class Problem(NamedTuple):
    """Parameters of a test objective, traced through jit.

    return = -quad * sum((a - target)^2) + linear * sum(a) + noise * N(0, 1) per candidate;
    violations = count * (number of steps t with sum_j a[t, j] > limit).
    """

    target: jax.Array  # [H, A]
    quad: jax.Array
    linear: jax.Array
    limit: jax.Array
    count: jax.Array
    noise: jax.Array


def make_problem(target, *, quad=0.0, linear=0.0, limit=np.inf, count=0.0, noise=0.0):
    f = lambda x: jnp.asarray(x, jnp.float32)
    return Problem(f(target), f(quad), f(linear), f(limit), f(count), f(noise))


def objective(p: Problem):
    def fn(key, actions):
        ret = -p.quad * jnp.sum((actions - p.target) ** 2, axis=(1, 2))
        ret = ret + p.linear * jnp.sum(actions, axis=(1, 2))
        ret = ret + p.noise * jax.random.normal(key, ret.shape)
        viol = jnp.sum(jnp.sum(actions, axis=2) > p.limit, axis=1).astype(jnp.float32)
        return ret, p.count * viol

    return fn


def target_at(t0: int, horizon: int) -> np.ndarray:
    """A smooth, time-varying interior maximiser: the optimum for the plan starting at step t0."""
    t = np.arange(t0, t0 + horizon)[:, None]
    j = np.arange(A)[None, :]
    return (0.6 * np.sin(0.4 * t + 2.0 * j) - 0.5 * j).astype(np.float32)


@functools.cache
def build(name: str, **overrides):
    """(planner, jitted plan(state, key, problem), horizon) for a config; compiled once."""
    horizon, kwargs = CONFIGS[name]
    planner = make_planner(name, horizon=horizon, low=LOW, high=HIGH, **{**kwargs, **overrides})
    obs = jnp.zeros(3)
    fn = jax.jit(lambda state, key, problem: planner.plan(state, key, obs, objective(problem)))
    return planner, fn, horizon


def warm_seq(state) -> jax.Array:
    """The warm-start sequence a planner state holds."""
    return state.plan if hasattr(state, "plan") else state.mean


def check_in_bounds(actions):
    assert actions.dtype == jnp.float32
    assert bool(jnp.all(actions >= jnp.asarray(LOW)))
    assert bool(jnp.all(actions <= jnp.asarray(HIGH)))


@pytest.mark.parametrize("name", NAMES)
def test_interior_optimum(name):
    planner, plan, h = build(name)
    target = target_at(0, h)
    assert np.all(target > np.array(LOW) + 0.2) and np.all(target < np.array(HIGH) - 0.2)
    problem = make_problem(target, quad=1.0)
    actions, state, info = plan(planner.init(), jax.random.key(0), problem)
    assert actions.shape == (h, A)
    check_in_bounds(actions)
    err = float(jnp.max(jnp.abs(actions - target)))
    assert err < TOL_INTERIOR[name], err
    ret, viol = objective(problem)(jax.random.key(0), actions[None])
    if name != "mppi":  # these return an evaluated candidate: the info describes it exactly
        np.testing.assert_allclose(info.best_return, ret[0], rtol=1e-5, atol=1e-6)
    assert float(info.mean_return) <= float(info.best_return)
    assert float(info.violations) == 0.0
    # no extra candidates: nothing of the plan is owed to them
    assert info.policy_weight.dtype == jnp.float32 and info.policy_weight.shape == ()
    assert float(info.policy_weight) == 0.0
    # The new state holds the plan shifted one step, last action repeated.
    seq = warm_seq(state)
    np.testing.assert_array_equal(seq[:-1], actions[1:])
    np.testing.assert_array_equal(seq[-1], actions[-1])


@pytest.mark.parametrize("name", NAMES)
def test_optimum_on_bound(name):
    planner, plan, h = build(name)
    problem = make_problem(np.zeros((h, A)), linear=1.0)
    actions, _, _ = plan(planner.init(), jax.random.key(1), problem)
    check_in_bounds(actions)
    err = float(jnp.max(jnp.asarray(HIGH) - actions))
    assert err < TOL_BOUND[name], err


@pytest.mark.parametrize("name", ["cem", "icem", "mppi"])
def test_warm_start_beats_cold_start(name):
    """After planning for step 0, one iteration for step 1 from the shifted state is far better
    than one iteration from scratch."""
    planner, plan, h = build(name)
    _, plan_one, _ = build(name, iterations=1)
    _, state, _ = plan(planner.init(), jax.random.key(2), make_problem(target_at(0, h), quad=1.0))
    problem = make_problem(target_at(1, h), quad=1.0)  # the same task, one step later
    key = jax.random.key(3)
    warm, _, _ = plan_one(state, key, problem)
    cold, _, _ = plan_one(planner.init(), key, problem)
    regret = lambda a: -float(objective(problem)(key, a[None])[0][0])
    assert regret(warm) < 0.25 * regret(cold), (regret(warm), regret(cold))
    # Except for the refilled last step, the warm plan is already near the optimum.
    err = float(jnp.max(jnp.abs(warm[:-1] - target_at(1, h)[:-1])))
    assert err < 2 * TOL_INTERIOR[name], err


def test_random_shooting_keeps_its_warm_start():
    """Random shooting evaluates the warm-start sequence: a good previous plan is never lost."""
    planner, plan, h = build("random")
    target = target_at(0, h)
    problem = make_problem(target, quad=1.0)
    warm = planner.init()._replace(plan=jnp.asarray(target))
    actions, _, _ = plan(warm, jax.random.key(9), problem)
    np.testing.assert_array_equal(actions, target)
    cold, _, _ = plan(planner.init(), jax.random.key(9), problem)
    assert not np.array_equal(cold, target)


@pytest.mark.parametrize("name", NAMES)
def test_prefers_feasible_plans(name):
    """The return wants large actions; a step whose action sum exceeds 0.3 is a violation."""
    planner, plan, h = build(name)
    limit = 0.3
    problem = make_problem(np.zeros((h, A)), linear=1.0, limit=limit, count=1.0)
    actions, _, info = plan(planner.init(), jax.random.key(4), problem)
    check_in_bounds(actions)
    _, viol = objective(problem)(jax.random.key(0), actions[None])
    assert float(viol[0]) == 0.0
    assert float(info.violations) == 0.0
    sums = jnp.sum(actions, axis=1)
    # It uses the slack: the midpoint plan has step sums of -0.75.
    assert float(jnp.mean(sums)) > limit - 0.3, sums
    # Control: with the breaches hidden from the planner, the same problem is violated.
    hidden = problem._replace(count=jnp.float32(0.0))
    actions, _, _ = plan(planner.init(), jax.random.key(4), hidden)
    assert float(jnp.max(jnp.sum(actions, axis=1))) > limit


@pytest.mark.parametrize("name", NAMES)
def test_same_key_same_plan(name):
    planner, plan, h = build(name)
    problem = make_problem(target_at(0, h), quad=1.0, noise=0.1)  # the objective uses its key
    a1, s1, i1 = plan(planner.init(), jax.random.key(5), problem)
    a2, s2, i2 = plan(planner.init(), jax.random.key(5), problem)
    a3, _, _ = plan(planner.init(), jax.random.key(6), problem)
    np.testing.assert_array_equal(a1, a2)
    jax.tree.map(np.testing.assert_array_equal, (s1, i1), (s2, i2))
    assert not np.array_equal(a1, a3)


@pytest.mark.parametrize("name", NAMES)
def test_plan_inside_scan(name):
    """plan runs inside lax.scan over an episode, with the objective built from traced obs."""
    small = {} if name == "random" else dict(iterations=2)  # compiles faster; jit is lazy
    planner, _, h = build(name, **small)

    @jax.jit
    def episode(key):
        def step(carry, k):
            state, obs = carry
            target = jnp.tanh(obs)[None, :A] * jnp.ones((h, A))
            problem = Problem(target, *(jnp.float32(x) for x in (1.0, 0.0, jnp.inf, 0.0, 0.0)))
            actions, state, info = planner.plan(state, k, obs, objective(problem))
            obs = 0.9 * obs + jnp.concatenate([actions[0], jnp.zeros(1)])
            return (state, obs), (actions, info)

        init = (planner.init(), jnp.array([0.5, -0.5, 0.0], jnp.float32))
        return jax.lax.scan(step, init, jax.random.split(key, 3))

    (state, obs), (actions, info) = episode(jax.random.key(7))
    assert actions.shape == (3, h, A)
    assert info.best_return.shape == (3,) and info.violations.shape == (3,)
    check_in_bounds(actions)
    assert bool(jnp.all(jnp.isfinite(actions))) and bool(jnp.all(jnp.isfinite(obs)))
    assert jax.tree.structure(state) == jax.tree.structure(planner.init())


def test_nan_returns_are_never_chosen():
    planner, plan, h = build("cem")

    def obj(key, actions):
        ret = -jnp.sum((actions - 0.2) ** 2, axis=(1, 2))
        ret = jnp.where(actions[:, 0, 0] > 0.5, jnp.nan, ret)  # a broken model region
        return ret, jnp.zeros_like(ret)

    actions, _, info = jax.jit(lambda s, k: planner.plan(s, k, None, obj))(
        planner.init(), jax.random.key(8)
    )
    assert float(actions[0, 0]) <= 0.5
    assert bool(jnp.isfinite(info.best_return))


def test_colored_noise_statistics():
    noise = jax.jit(colored_noise, static_argnums=(1, 2))  # one compile per call, not per op
    white = noise(jax.random.key(0), 0.0, (2000, 16, 1))  # even length
    red = noise(jax.random.key(1), 2.0, (2000, 7, 2))  # odd length, two action dims
    assert white.shape == (2000, 16, 1) and white.dtype == jnp.float32
    for x in (white, red):  # unit variance at every time step and action dim
        np.testing.assert_allclose(np.var(np.asarray(x), axis=0), 1.0, atol=0.15)
    lag1 = lambda x: float(np.mean(np.asarray(x[:, 1:] * x[:, :-1])))
    assert abs(lag1(white)) < 0.05  # beta = 0: uncorrelated in time
    assert lag1(red) > 0.5  # beta = 2: strongly correlated neighbouring steps
    assert abs(float(np.mean(np.asarray(red[..., 0] * red[..., 1])))) < 0.05  # dims independent


def test_shift_repeats_last_action():
    seq = jnp.arange(6.0).reshape(3, 2)
    np.testing.assert_array_equal(shift(seq), [[2.0, 3.0], [4.0, 5.0], [4.0, 5.0]])
    batch = jnp.stack([seq, seq + 10])
    np.testing.assert_array_equal(shift(batch)[1], shift(seq + 10))


def test_unknown_planner_name():
    with pytest.raises(ValueError) as err:
        make_planner("pso", horizon=5, low=LOW, high=HIGH)
    assert str(err.value) == "unknown planner 'pso'; choose one of: cem, icem, mppi, random"
    assert sorted(PLANNERS) == ["cem", "icem", "mppi", "random"]


BAD = (
    [
        (name, kwargs, match)
        for name in NAMES
        for kwargs, match in [
            (dict(horizon=0), "horizon"),
            (dict(horizon=-3), "horizon"),
            (dict(horizon=2.5), "horizon"),
            (dict(population=0), "population"),
            (dict(low=(1.0, 0.0), high=(0.0, 1.0)), "low must be <= high"),
            (dict(low=(-1.0,), high=(1.0, 1.0)), "low and high"),
            (dict(violation_penalty=-1.0), "violation_penalty"),
        ]
    ]
    + [
        (name, kwargs, match)
        for name in ("cem", "icem")
        for kwargs, match in [
            (dict(elites=0), "elites"),
            (dict(population=10, elites=11), "elites"),
            (dict(iterations=0), "iterations"),
            (dict(momentum=1.0), "momentum"),
            (dict(init_std=-0.1), "init_std"),
            (dict(min_std=(0.1, 0.1, 0.1)), "min_std"),
        ]
    ]
    + [
        ("icem", dict(decay=0.5), "decay"),
        ("icem", dict(keep_elites=1.5), "keep_elites"),
        ("icem", dict(beta=float("nan")), "beta"),
        ("mppi", dict(iterations=0), "iterations"),
        ("mppi", dict(temperature=0.0), "temperature"),
        ("mppi", dict(noise_std=(0.1, 0.1, 0.1)), "noise_std"),
        ("mppi", dict(momentum=-0.1), "momentum"),
    ]
)


@pytest.mark.parametrize("name,kwargs,match", BAD)
def test_bad_hyperparameters(name, kwargs, match):
    sizes = {"cem": dict(elites=5), "icem": dict(elites=5)}.get(name, {})
    args = dict(horizon=5, low=LOW, high=HIGH, population=20, **sizes)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        make_planner(name, **args)


def test_unknown_hyperparameter_is_a_type_error():
    with pytest.raises(TypeError, match="temperature"):
        make_planner("cem", horizon=5, low=LOW, high=HIGH, temperature=1.0)


def test_state_from_another_horizon_is_rejected():
    planner, _, _ = build("cem")
    other = make_planner("cem", horizon=3, low=LOW, high=HIGH)
    with pytest.raises(ValueError, match="state.mean"):
        planner.plan(other.init(), jax.random.key(0), None, objective(make_problem(np.zeros(A))))


@pytest.mark.parametrize("name", NAMES)
def test_plan_return_is_the_returned_plan_under_a_draw_of_its_own(name):
    """With noise of std 1 on every candidate's return, the best ranking score is the maximum of
    hundreds of draws (biased upward by about 2-3 std here); ``plan_return`` is one fresh draw."""
    planner, plan, h = build(name)
    problem = make_problem(target_at(0, h), quad=1.0, noise=1.0)
    returns, plan_returns, true = [], [], []
    for seed in range(8):
        actions, _, info = plan(planner.init(), jax.random.key(seed), problem)
        # the re-evaluation is the objective at the returned plan under its own key
        key = jax.random.fold_in(jax.random.key(seed), 0x5EED)
        ret, _ = objective(problem)(key, actions[None])
        np.testing.assert_allclose(info.plan_return, ret[0], rtol=1e-5, atol=1e-5)
        noiseless = objective(problem._replace(noise=jnp.float32(0.0)))
        true.append(float(noiseless(key, actions[None])[0][0]))
        returns.append(float(info.best_return))
        plan_returns.append(float(info.plan_return))
    # fresh draws scatter around the plans' true returns with unit std: the mean of 8 errors
    # has std 1 / sqrt(8), so 4 std is 1.41; the best scores overestimate by more than that
    # for the planners that rank hundreds of candidates (random shooting picks the max of 4000)
    err = np.mean(np.subtract(plan_returns, true))
    assert abs(err) < 4 / np.sqrt(8), err
    assert np.mean(np.subtract(returns, true)) > 1.5


@pytest.mark.parametrize("name", ["cem", "icem"])
def test_execute_mean_returns_the_final_sampling_mean(name):
    planner, plan, h = build(name, execute="mean")
    problem = make_problem(target_at(0, h), quad=1.0)
    actions, state, info = plan(planner.init(), jax.random.key(0), problem)
    check_in_bounds(actions)
    assert float(jnp.max(jnp.abs(actions - target_at(0, h)))) < TOL_INTERIOR[name]
    np.testing.assert_array_equal(warm_seq(state)[:-1], actions[1:])
    ret, _ = objective(problem)(jax.random.key(0), actions[None])
    np.testing.assert_allclose(info.plan_return, ret[0], rtol=1e-5, atol=1e-6)
    assert float(info.policy_weight) == 0.0  # no extra candidates
    # the mean is not one of the ranked candidates: the best of them differs from it
    best, _, _ = build(name)[1](planner.init(), jax.random.key(0), problem)
    assert float(jnp.max(jnp.abs(best - actions))) > 0.0
    with pytest.raises(ValueError, match="execute"):
        make_planner(name, horizon=3, low=LOW, high=HIGH, execute="last")


# -- extra candidates and PlanInfo.policy_weight ----------------------------------------------

M_EXTRA = 2  # the caller's candidates per call in these tests


class Spike(NamedTuple):
    """return = -sum((a - target)^2) + height * [a is exactly ``spike``], traced through jit.

    No sampled candidate hits ``spike`` exactly, so with ``spike`` an extra row its score is
    ``height`` above the smooth part, which lies in ``[-D_MAX(h), 0]`` over the action box."""

    target: jax.Array  # [H, A]
    spike: jax.Array  # [H, A]
    height: jax.Array


def d_max(h: int) -> float:
    """The largest ``sum((a - target)^2)`` of two sequences in the action box."""
    return h * float(np.sum(np.subtract(HIGH, LOW) ** 2))


def spike_objective(p: Spike):
    def fn(key, actions):
        smooth = -jnp.sum((actions - p.target) ** 2, axis=(1, 2))
        hit = jnp.all(actions == p.spike, axis=(1, 2))
        return smooth + p.height * hit, jnp.zeros(actions.shape[0])

    return fn


@functools.cache
def build_extra(name: str, **overrides):
    """(planner, jitted plan(state, key, spike, extra), horizon), compiled once per config."""
    horizon, kwargs = CONFIGS[name]
    planner = make_planner(name, horizon=horizon, low=LOW, high=HIGH, **{**kwargs, **overrides})
    fn = jax.jit(lambda s, k, p, e: planner.plan(s, k, None, spike_objective(p), extra=e))
    return planner, fn, horizon


def extra_rows(h: int) -> np.ndarray:
    """``M_EXTRA`` identical rows at ``target_at(0, h)`` (inside the bounds: unchanged by the
    clipping), away from the planners' first sampling centre, the bounds' midpoint."""
    return np.broadcast_to(target_at(0, h), (M_EXTRA, h, A)).astype(np.float32)


def spike(h, height, target=None):
    target = target_at(0, h) if target is None else target
    f = lambda x: jnp.asarray(x, jnp.float32)
    return Spike(f(target), f(target_at(0, h)), f(height))


def population_size(name: str) -> int:
    return CONFIGS[name][1]["population"]


@pytest.mark.parametrize("name", NAMES)
def test_policy_weight_is_one_when_an_extra_candidate_is_far_better(name):
    """The extra rows score ``gap`` above every sampled candidate (the smooth part is <= 0 for
    those, 0 at the extra rows). Planners that return one candidate return an extra row and
    report 1; MPPI's weight on the samples, each at most ``exp(-gap / temperature)`` of the
    extra rows', is at most ``N exp(-gap / temperature)`` in all."""
    gap = 2.0
    planner, plan, h = build_extra(name)
    extra = extra_rows(h)
    actions, _, info = plan(planner.init(), jax.random.key(10), spike(h, gap), extra)
    assert info.policy_weight.dtype == jnp.float32 and info.policy_weight.shape == ()
    if name == "mppi":
        temperature = CONFIGS[name][1]["temperature"]
        tol = population_size(name) * np.exp(-gap / temperature) + 1e-6  # float32 rounding
        assert float(info.policy_weight) == pytest.approx(1.0, abs=tol)
    else:
        np.testing.assert_array_equal(actions, extra[0])
        assert float(info.policy_weight) == 1.0


@pytest.mark.parametrize("name", NAMES)
def test_policy_weight_is_zero_when_the_extra_candidates_are_far_worse(name):
    """The extra rows sit ``D_MAX + gap`` below the spike-free objective, so every sampled
    candidate outscores them by at least ``gap``: never returned, and under MPPI each weighs at
    most ``exp(-gap / temperature)`` (the best sample weighs at most 1), so ``M`` of them at most
    ``M exp(-gap / temperature)``."""
    gap = 2.0
    planner, plan, h = build_extra(name)
    problem = spike(h, -(d_max(h) + gap), target=np.zeros((h, A)))
    actions, _, info = plan(planner.init(), jax.random.key(11), problem, extra_rows(h))
    if name == "mppi":
        temperature = CONFIGS[name][1]["temperature"]
        assert 0.0 <= float(info.policy_weight) <= M_EXTRA * np.exp(-gap / temperature) + 1e-7
    else:
        assert float(info.policy_weight) == 0.0
        assert not np.array_equal(actions, extra_rows(h)[0])


@pytest.mark.parametrize("name", ["cem", "icem"])
def test_policy_weight_of_the_mean_is_the_extra_share_of_the_final_elites(name):
    """With ``execute='mean'`` the weight is the share of the last refit's elites that came from
    extra rows. The extra rows outscore every sample: CEM's final elites hold the ``M`` of them;
    iCEM's also hold the kept elites copied from them, ``M`` more per iteration up to
    ``n_keep`` (8 iterations are enough here), so ``(M + n_keep) / K``."""
    planner, plan, h = build_extra(name, execute="mean")
    _, state, info = plan(planner.init(), jax.random.key(12), spike(h, 2.0), extra_rows(h))
    k = CONFIGS[name][1]["elites"]
    from_extra = M_EXTRA
    if name == "icem":
        n_keep = state.elites.shape[0]
        assert n_keep == round(0.3 * k) and CONFIGS[name][1]["iterations"] * M_EXTRA >= n_keep
        from_extra += n_keep
        assert bool(jnp.all(state.elites_extra))  # the kept elites all came from extra rows
    assert float(info.policy_weight) == pytest.approx(from_extra / k, abs=1e-6)
    # and without the extra rows' help: none
    _, _, info = plan(planner.init(), jax.random.key(12), spike(h, -(d_max(h) + 2.0)),
                      extra_rows(h))  # fmt: skip
    assert float(info.policy_weight) == 0.0


def test_icem_elites_kept_from_extra_rows_count_in_the_next_call():
    """iCEM carries the origin of its kept elites: after a call whose extra rows won, the next
    call (with no extra candidates) returns the shifted kept copy of them, and that plan is
    still owed to the extra rows; a fresh state owes them nothing."""
    planner, plan_extra, h = build_extra("icem")
    extra = extra_rows(h)
    _, state, info = plan_extra(planner.init(), jax.random.key(13), spike(h, 2.0), extra)
    assert float(info.policy_weight) == 1.0 and bool(jnp.all(state.elites_extra))
    shifted = shift(jnp.asarray(extra[0]))
    f = lambda x: jnp.asarray(x, jnp.float32)
    problem = Spike(f(shifted), f(shifted), f(2.0))  # the shifted extra row is the optimum
    plan = jax.jit(lambda s, k, p: planner.plan(s, k, None, spike_objective(p)))
    actions, next_state, info = plan(state, jax.random.key(14), problem)
    np.testing.assert_array_equal(actions, shifted)
    assert float(info.policy_weight) == 1.0
    _, _, info = plan(planner.init(), jax.random.key(14), problem)
    assert float(info.policy_weight) == 0.0
