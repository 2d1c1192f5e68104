"""Propagation through an ensemble: shapes, randomness, and returns against hand-rolled loops."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbrax import tasks
from mbrax.models import ModelConfig, make_model, member
from mbrax.rollout import METHODS, model_objective, oracle_objective, propagate

D, A = 3, 1
N, H = 7, 6


def reward_fn(o, a, o2):
    """Depends on every argument, so a mix-up of obs / next obs / action shows."""
    return -jnp.sum(o2**2) - 0.1 * jnp.sum(a**2) + 0.5 * o[0]


def gaussian(members=2, hidden=(8,), seed=0):
    model = make_model(ModelConfig(kind="gaussian", members=members, hidden=hidden), D, A)
    params = model.init(jax.random.PRNGKey(seed))
    # non-zero biases, so the members' means move away from the input
    layers = tuple(
        (w, 0.3 * jax.random.normal(jax.random.PRNGKey(10 + i), b.shape))
        for i, (w, b) in enumerate(params.layers)
    )
    return model, params._replace(layers=layers)


def constant_delta(deltas, *, learn_reward=False, reward=0.0):
    """A deterministic ensemble whose member e predicts next = obs + deltas[e] exactly."""
    deltas = np.asarray(deltas, np.float32)
    cfg = ModelConfig(
        kind="deterministic", members=len(deltas), hidden=(8,), learn_reward=learn_reward
    )
    model = make_model(cfg, D, A)
    params = model.init(jax.random.PRNGKey(0))
    layers = [(jnp.zeros_like(w), jnp.zeros_like(b)) for w, b in params.layers]
    w, b = layers[-1]
    b = b.at[:, :D].set(jnp.asarray(deltas))
    if learn_reward:
        b = b.at[:, D].set(reward)
    layers[-1] = (w, b)
    return model, params._replace(layers=tuple(layers))


def inputs(n=N, h=H, seed=1):
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    obs = 0.5 * jax.random.normal(k1, (D,))
    actions = jax.random.uniform(k2, (n, h, A), minval=-1.0, maxval=1.0)
    return obs, actions


@pytest.mark.parametrize(
    ("method", "n_particles"), [("ts1", 4), ("tsinf", 4), ("mean", 1), ("all", 2)]
)
def test_shapes(method, n_particles):
    model, params = gaussian(members=2)
    obs, actions = inputs()
    r = propagate(
        model,
        params,
        jax.random.PRNGKey(0),
        obs,
        actions,
        reward_fn=reward_fn,
        method=method,
        particles=4,
        return_obs=True,
    )
    assert r.returns.shape == (N,)
    assert r.violations.shape == (N,)
    assert r.obs.shape == (N, n_particles, H + 1, D)
    np.testing.assert_allclose(r.obs[:, :, 0], jnp.broadcast_to(obs, (N, n_particles, D)))
    assert np.all(np.isfinite(r.returns))
    np.testing.assert_array_equal(r.violations, 0.0)  # no constraints
    assert (
        propagate(
            model,
            params,
            jax.random.PRNGKey(0),
            obs,
            actions,
            reward_fn=reward_fn,
            method=method,
            particles=4,
        ).obs
        is None
    )


def test_same_key_same_returns_and_aleatoric_sampling_uses_the_key():
    model, params = gaussian(members=2)
    obs, actions = inputs()

    def returns(method, seed):
        return propagate(
            model,
            params,
            jax.random.PRNGKey(seed),
            obs,
            actions,
            reward_fn=reward_fn,
            method=method,
            particles=4,
        ).returns

    for method in METHODS:
        np.testing.assert_array_equal(returns(method, 0), returns(method, 0))
    for method in ("ts1", "tsinf"):
        diff = np.abs(np.asarray(returns(method, 0) - returns(method, 1)))
        assert np.all(diff > 1e-4), method  # every candidate's sampled return moves
    for method in ("mean", "all"):
        np.testing.assert_array_equal(returns(method, 0), returns(method, 1))


def reference(model, params, obs, actions, combine):
    """Plain-loop rollouts of each member's mean; ``combine`` = 'all' or 'mean'."""
    step = jax.jit(lambda p, o, a: model.predict(p, o, a)[0])
    n_members = params.max_logvar.shape[0]
    mems = [member(params, e) for e in range(n_members)]
    returns, trajs = [], []
    for seq in actions:
        if combine == "all":
            rets, tr = [], []
            for p in mems:
                o, ret, traj = obs, 0.0, [obs]
                for a in seq:
                    o2 = step(p, o, a)
                    ret += float(reward_fn(o, a, o2))
                    o = o2
                    traj.append(o)
                rets.append(ret)
                tr.append(jnp.stack(traj))
            returns.append(np.mean(rets))
            trajs.append(jnp.stack(tr))
        else:
            o, ret, traj = obs, 0.0, [obs]
            for a in seq:
                o2 = jnp.mean(jnp.stack([step(p, o, a) for p in mems]), 0)
                ret += float(reward_fn(o, a, o2))
                o = o2
                traj.append(o)
            returns.append(ret)
            trajs.append(jnp.stack(traj)[None])
    return np.array(returns), np.stack(trajs)


def test_all_and_noise_free_tsinf_match_a_plain_loop():
    model, params = gaussian(members=2)
    obs, actions = inputs(n=3, h=4)
    ref_ret, ref_obs = reference(model, params, obs, actions, "all")
    assert np.ptp(ref_ret) > 1e-2  # candidates differ, so a mix-up of candidates would show

    r = propagate(
        model,
        params,
        jax.random.PRNGKey(0),
        obs,
        actions,
        reward_fn=reward_fn,
        method="all",
        return_obs=True,
    )
    np.testing.assert_allclose(r.returns, ref_ret, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(r.obs, ref_obs, rtol=1e-5, atol=1e-5)

    # tsinf without sampling: particle p keeps member p % 2 throughout
    r = propagate(
        model,
        params,
        jax.random.PRNGKey(3),
        obs,
        actions,
        reward_fn=reward_fn,
        method="tsinf",
        particles=4,
        sample=False,
        return_obs=True,
    )
    np.testing.assert_allclose(r.returns, ref_ret, rtol=1e-5, atol=1e-5)
    for p in range(4):
        np.testing.assert_allclose(r.obs[:, p], ref_obs[:, p % 2], rtol=1e-5, atol=1e-5)


def test_mean_matches_a_plain_loop_over_the_members_average():
    model, params = gaussian(members=2)
    obs, actions = inputs(n=3, h=4)
    ref_ret, ref_obs = reference(model, params, obs, actions, "mean")
    all_ret, _ = reference(model, params, obs, actions, "all")
    assert np.max(np.abs(ref_ret - all_ret)) > 1e-3  # 'mean' is not the same as 'all' here
    r = propagate(
        model,
        params,
        jax.random.PRNGKey(0),
        obs,
        actions,
        reward_fn=reward_fn,
        method="mean",
        return_obs=True,
    )
    np.testing.assert_allclose(r.returns, ref_ret, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(r.obs, ref_obs, rtol=1e-5, atol=1e-5)


def increments(method, h=10, particles=4):
    """obs[0] increments of each particle, with member 0 adding 0 and member 1 adding 1."""
    model, params = constant_delta([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    obs, actions = inputs(h=h)
    r = propagate(
        model,
        params,
        jax.random.PRNGKey(0),
        obs,
        actions,
        reward_fn=reward_fn,
        method=method,
        particles=particles,
        sample=False,
        return_obs=True,
    )
    return np.diff(np.asarray(r.obs[..., 0]), axis=-1)  # [N, P, h]


def test_ts1_mixes_members_within_a_particle():
    inc = increments("ts1")
    assert set(np.unique(inc)) == {0.0, 1.0}
    # the permutation sends exactly half of all states to each member at every step
    np.testing.assert_array_equal(inc.sum((0, 1)), N * 4 / 2)
    mixed = (inc.min(-1) == 0.0) & (inc.max(-1) == 1.0)  # [N, P]
    # a particle stays with one member for 10 steps with probability 2 / 2**10
    assert mixed.sum() >= N * 4 - 2
    # and the members drawn differ between particles (not one shared member schedule)
    assert len({tuple(row) for row in inc.reshape(-1, inc.shape[-1])}) > 10


def test_tsinf_keeps_each_particle_on_one_member():
    inc = increments("tsinf")
    for p in range(4):
        np.testing.assert_array_equal(inc[:, p], float(p % 2))


def ones(o, a, o2):
    return jnp.ones(())


# member 0 adds 0.25 to obs[0] per step, member 1 adds 0.5; their average adds 0.375
DELTAS = [[0.25, 0.0, 0.0], [0.5, 0.0, 0.0]]


@pytest.mark.parametrize(
    ("method", "expected"),
    [
        # obs[0] > 1.1 first at step 5 (1.25) for member 0, step 3 (1.5) for member 1
        ("all", 4.0),
        ("tsinf", 4.0),
        ("mean", 3.0),  # 1.125 at step 3
    ],
)
def test_termination_stops_the_reward_after_the_terminating_step(method, expected):
    model, params = constant_delta(DELTAS)
    obs, actions = jnp.zeros(D), jnp.zeros((N, H, A))
    kw = dict(reward_fn=ones, method=method, particles=4, sample=False)
    r = propagate(model, params, jax.random.PRNGKey(0), obs, actions, **kw)
    np.testing.assert_array_equal(r.returns, H)  # no termination: every step counts
    r = propagate(
        model, params, jax.random.PRNGKey(0), obs, actions, terminated_fn=lambda o: o[0] > 1.1, **kw
    )
    np.testing.assert_array_equal(r.returns, expected)
    # a termination that holds only at one step still ends the rollout there (sticky)
    window = lambda o: (o[0] > 1.1) & (o[0] < 1.6)
    r = propagate(model, params, jax.random.PRNGKey(0), obs, actions, terminated_fn=window, **kw)
    np.testing.assert_array_equal(r.returns, expected)
    # terminating at the first step keeps exactly that step's reward
    r = propagate(
        model, params, jax.random.PRNGKey(0), obs, actions, terminated_fn=lambda o: o[0] > 0.0, **kw
    )
    np.testing.assert_array_equal(r.returns, 1.0)


def test_ts1_termination_lies_between_the_members():
    model, params = constant_delta(DELTAS)
    r = propagate(
        model,
        params,
        jax.random.PRNGKey(0),
        jnp.zeros(D),
        jnp.zeros((N, H, A)),
        reward_fn=ones,
        terminated_fn=lambda o: o[0] > 1.1,
        method="ts1",
        particles=4,
        sample=False,
    )
    assert np.all(r.returns >= 3.0) and np.all(r.returns <= 5.0)
    np.testing.assert_array_equal(np.asarray(r.returns) * 4 % 1, 0.0)  # mean of 4 particles


def test_violations_count_steps_past_the_constraint():
    model, params = constant_delta(DELTAS)
    obs, actions = jnp.zeros(D), jnp.zeros((N, H, A))
    h_fn = lambda o: jnp.array([1.0 - o[0], 1.0])
    kw = dict(reward_fn=ones, constraints_fn=h_fn, particles=4, sample=False)
    # member 0: obs[0] = 0.25 t > 1 at t = 5, 6 (h = 0 at t = 4 is safe); member 1: t = 3..6
    for method, expected in [("all", 3.0), ("tsinf", 3.0), ("mean", 4.0)]:
        r = propagate(model, params, jax.random.PRNGKey(0), obs, actions, method=method, **kw)
        np.testing.assert_array_equal(r.violations, expected, err_msg=method)
    # only member 0 (the elites): two violating steps
    r = propagate(
        model,
        params,
        jax.random.PRNGKey(0),
        obs,
        actions,
        method="all",
        members=jnp.array([0]),
        **kw,
    )
    np.testing.assert_array_equal(r.violations, 2.0)
    # violations after a predicted termination are not counted (member 0 ends at t = 5)
    r = propagate(
        model,
        params,
        jax.random.PRNGKey(0),
        obs,
        actions,
        method="all",
        members=jnp.array([0]),
        terminated_fn=lambda o: o[0] > 1.1,
        **kw,
    )
    np.testing.assert_array_equal(r.violations, 1.0)
    np.testing.assert_array_equal(r.returns, 5.0)


def test_learned_reward_head_is_used_without_a_reward_fn():
    model, params = constant_delta(DELTAS, learn_reward=True, reward=2.0)
    r = propagate(
        model,
        params,
        jax.random.PRNGKey(0),
        jnp.zeros(D),
        jnp.zeros((N, H, A)),
        reward_fn=None,
        method="tsinf",
        particles=2,
        sample=False,
    )
    np.testing.assert_allclose(r.returns, 2.0 * H)


def test_oracle_objective_matches_a_loop_over_the_true_dynamics():
    task = tasks.make("pendulum-swingup")
    x = jnp.array([2.5, 1.0])
    actions = jax.random.uniform(jax.random.PRNGKey(0), (3, 8, 1), minval=-1.0, maxval=1.0)
    h_fn = lambda o: jnp.array([2.0 - jnp.abs(o[2])])  # |omega| <= 2
    ret, viol = oracle_objective(
        task.dynamics, task.observe, x, reward_fn=task.reward, constraints_fn=h_fn
    )(jax.random.PRNGKey(1), actions)
    dyn = jax.jit(task.dynamics)
    ref_ret, ref_viol = [], []
    for seq in actions:
        s, total, count = x, 0.0, 0
        for a in seq:
            s2 = dyn(s, a)
            total += float(task.reward(task.observe(s), a, task.observe(s2)))
            count += int(abs(float(s2[1])) > 2.0)
            s = s2
        ref_ret.append(total)
        ref_viol.append(count)
    np.testing.assert_allclose(ret, ref_ret, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(viol, ref_viol)
    assert 0 < max(ref_viol) < 8  # the constraint is active for some steps only


def test_model_objective_is_propagate():
    model, params = gaussian(members=2)
    obs, actions = inputs()
    h_fn = lambda o: jnp.array([0.5 - o[0]])
    kw = dict(reward_fn=reward_fn, constraints_fn=h_fn, method="ts1", particles=4)
    key = jax.random.PRNGKey(5)
    ret, viol = model_objective(model, params, obs, **kw)(key, actions)
    ref = propagate(model, params, key, obs, actions, **kw)
    np.testing.assert_allclose(ret, ref.returns, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(viol, ref.violations)
    assert np.any(ref.violations > 0)  # the constraint is active, so violations are compared
    # built inside a jitted call from params passed as an argument
    jitted = jax.jit(lambda p, k, acts: model_objective(model, p, obs, **kw)(k, acts))
    ret_j, viol_j = jitted(params, key, actions)
    np.testing.assert_allclose(ret_j, ref.returns, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(viol_j, ref.violations)


def test_bad_inputs_raise():
    model, params = gaussian(members=2)
    obs, actions = inputs(n=2, h=2)
    key = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="unknown propagation 'bogus'"):
        propagate(model, params, key, obs, actions, reward_fn=reward_fn, method="bogus")
    with pytest.raises(ValueError, match="multiple"):
        propagate(model, params, key, obs, actions, reward_fn=reward_fn, method="ts1", particles=3)
    with pytest.raises(ValueError, match="multiple"):
        propagate(
            model, params, key, obs, actions, reward_fn=reward_fn, method="tsinf", particles=5
        )
    with pytest.raises(ValueError, match="reward head"):
        propagate(model, params, key, obs, actions, reward_fn=None)
