"""Propagation through an ensemble: shapes, randomness, and returns against hand-rolled loops.

Every propagation is jitted through one wrapper with the functions and options static, and the
tests share model structures, shapes and functions, so each configuration compiles once.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbrax import tasks
from mbrax.models import ModelConfig, make_model, member
from mbrax.rollout import model_objective, oracle_objective, propagate

D, A = 3, 1
N, H = 7, 6
KEY = jax.random.PRNGKey(0)

prop = jax.jit(
    propagate,
    static_argnums=(0,),
    static_argnames=(
        "reward_fn",
        "terminated_fn",
        "constraints_fn",
        "method",
        "particles",
        "sample",
        "assignment",
        "return_obs",
    ),
)


def reward_fn(o, a, o2):
    """Depends on every argument, so a mix-up of obs / next obs / action shows."""
    return -jnp.sum(o2**2) - 0.1 * jnp.sum(a**2) + 0.5 * o[0]


def limit(o):
    """A constraint, safe while obs[0] <= 1."""
    return jnp.array([1.0 - o[0], 1.0])


def zeros_like_init(model):
    """Zero params of the model's structure (traced only, nothing compiled)."""
    shapes = jax.eval_shape(model.init, jax.random.PRNGKey(0))
    return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)


@functools.cache
def gaussian():
    """A 2-member Gaussian ensemble with random weights and biases (drawn with numpy, so no
    initialiser has to compile)."""
    model = make_model(ModelConfig(kind="gaussian", members=2, hidden=(8,)), D, A)
    params = zeros_like_init(model)
    rng = np.random.default_rng(0)
    net = eqx.tree_at(
        lambda n: [x for layer in n.layers for x in (layer.weight, layer.bias)],
        params.net,
        [
            jnp.asarray(rng.normal(0.0, scale, x.shape), jnp.float32)
            for layer in params.net.layers
            for x, scale in (
                (layer.weight, 0.5 / np.sqrt(layer.weight.shape[2])),
                (layer.bias, 0.3),
            )
        ],
    )
    return model, params.replace(
        net=net,
        max_logvar=jnp.full_like(params.max_logvar, 0.5),
        min_logvar=jnp.full_like(params.min_logvar, -10.0),
        in_norm=params.in_norm._replace(std=jnp.ones_like(params.in_norm.std)),
        out_norm=params.out_norm._replace(std=jnp.ones_like(params.out_norm.std)),
    )


@functools.cache
def inputs():
    rng = np.random.default_rng(2)
    obs = jnp.asarray(rng.normal(0.0, 0.5, (D,)), jnp.float32)
    actions = jnp.asarray(rng.uniform(-1.0, 1.0, (N, H, A)), jnp.float32)
    return obs, actions


def constant_delta(deltas, *, learn_reward=False, reward=0.0):
    """A deterministic ensemble whose member e predicts next = obs + deltas[e] exactly: all
    weights zero, identity normalisers, the deltas in the last layer's bias."""
    cfg = ModelConfig(
        kind="deterministic", members=len(deltas), hidden=(8,), learn_reward=learn_reward
    )
    model = make_model(cfg, D, A)
    params = zeros_like_init(model)
    params = params.replace(
        in_norm=params.in_norm._replace(std=jnp.ones_like(params.in_norm.std)),
        out_norm=params.out_norm._replace(std=jnp.ones_like(params.out_norm.std)),
    )
    b = params.net.layers[-1].bias.at[:, :D].set(jnp.asarray(deltas, jnp.float32))
    if learn_reward:
        b = b.at[:, D].set(reward)
    return model, eqx.tree_at(lambda p: p.net.layers[-1].bias, params, b)


@pytest.mark.parametrize(
    ("method", "n_particles"), [("ts1", 4), ("tsinf", 4), ("mean", 1), ("all", 2)]
)
def test_shapes(method, n_particles):
    model, params = gaussian()
    obs, actions = inputs()
    r = prop(
        model,
        params,
        KEY,
        obs,
        actions,
        reward_fn=reward_fn,
        constraints_fn=limit,
        method=method,
        particles=4,
        return_obs=True,
    )
    assert r.returns.shape == (N,)
    assert r.violations.shape == (N,)
    assert r.obs.shape == (N, n_particles, H + 1, D)
    np.testing.assert_allclose(r.obs[:, :, 0], jnp.broadcast_to(obs, (N, n_particles, D)))
    assert np.all(np.isfinite(r.returns))
    assert np.all((r.violations >= 0) & (r.violations <= H))


def test_aleatoric_sampling_uses_the_key():
    # (that the same key gives the same returns from a separate trace is checked by
    # test_model_objective_is_propagate)
    model, params = gaussian()
    obs, actions = inputs()

    def returns(method, seed):
        return prop(
            model,
            params,
            jax.random.PRNGKey(seed),
            obs,
            actions,
            reward_fn=reward_fn,
            constraints_fn=limit,
            method=method,
            particles=4,
            return_obs=True,
        ).returns

    for method in ("ts1", "tsinf"):
        diff = np.abs(np.asarray(returns(method, 0) - returns(method, 1)))
        assert np.all(diff > 1e-4), method  # every candidate's sampled return moves
    for method in ("mean", "all"):
        np.testing.assert_array_equal(returns(method, 0), returns(method, 1))


@functools.cache
def _predict(model):
    return jax.jit(lambda p, o, a: model.predict(p, o, a)[0])


_reward = jax.jit(reward_fn)


def reference(model, params, obs, actions, combine):
    """Plain-loop rollouts of the members' means; ``combine`` is 'all' (one trajectory per
    member, returns averaged) or 'mean' (one trajectory through the members' average)."""
    step = _predict(model)
    mems = [member(params, e) for e in range(params.max_logvar.shape[0])]
    returns, trajs = [], []
    for seq in np.asarray(actions):
        if combine == "all":
            rets, tr = [], []
            for p in mems:
                o, ret, traj = obs, 0.0, [obs]
                for a in seq:
                    o2 = step(p, o, a)
                    ret += float(_reward(o, a, o2))
                    o = o2
                    traj.append(o)
                rets.append(ret)
                tr.append(np.stack(traj))
            returns.append(np.mean(rets))
            trajs.append(np.stack(tr))
        else:
            o, ret, traj = obs, 0.0, [obs]
            for a in seq:
                o2 = np.mean([np.asarray(step(p, o, a)) for p in mems], 0)
                ret += float(_reward(o, a, o2))
                o = o2
                traj.append(o)
            returns.append(ret)
            trajs.append(np.stack(traj)[None])
    return np.array(returns), np.stack(trajs)


def test_all_and_noise_free_tsinf_match_a_plain_loop():
    model, params = gaussian()
    obs, actions = inputs()
    ref_ret, ref_obs = reference(model, params, obs, actions, "all")
    assert np.ptp(ref_ret) > 1e-2  # candidates differ, so a mix-up of candidates would show
    assert np.abs(ref_obs[:, 0] - ref_obs[:, 1]).max() > 1e-2  # and so do the members

    kw = dict(reward_fn=reward_fn, constraints_fn=limit, particles=4, return_obs=True)
    r = prop(model, params, KEY, obs, actions, method="all", **kw)
    np.testing.assert_allclose(r.returns, ref_ret, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(r.obs, ref_obs, rtol=1e-5, atol=1e-5)

    # stratified tsinf without sampling: particle p keeps member p % 2 throughout
    r = prop(
        model,
        params,
        KEY,
        obs,
        actions,
        method="tsinf",
        sample=False,
        assignment="stratified",
        **kw,
    )
    np.testing.assert_allclose(r.returns, ref_ret, rtol=1e-5, atol=1e-5)
    for p in range(4):
        np.testing.assert_allclose(r.obs[:, p], ref_obs[:, p % 2], rtol=1e-5, atol=1e-5)


def test_aleatoric_noise_is_common_to_candidates_whatever_the_population():
    """Common random numbers: the noise of candidate n's particle p does not depend on the
    other candidates or on how many there are (stratified, so members are common too)."""
    model, params = gaussian()
    obs, actions = inputs()
    kw = dict(reward_fn=reward_fn, method="tsinf", particles=4, assignment="stratified")
    full = prop(model, params, KEY, obs, actions, **kw).returns
    part = prop(model, params, KEY, obs, actions[2:5], **kw).returns
    np.testing.assert_allclose(part, full[2:5], rtol=1e-5, atol=1e-5)
    # identical candidates get identical returns; the noise does act (the means differ)
    same = prop(model, params, KEY, obs, jnp.broadcast_to(actions[:1], actions.shape), **kw)
    np.testing.assert_allclose(same.returns, same.returns[0], rtol=1e-6)
    mean_only = prop(model, params, KEY, obs, actions, **{**kw, "sample": False}).returns
    assert np.max(np.abs(full - mean_only)) > 1e-2


def test_deterministic_ensemble_samples_no_noise_unless_asked():
    """PETS's DE-TS: a deterministic ensemble's particles follow the members' means."""
    model, params = constant_delta(DELTAS)
    params = params.replace(noise_logvar=jnp.zeros_like(params.noise_logvar))  # var 1
    kw = dict(reward_fn=reward_fn, method="tsinf", particles=2, return_obs=True)
    actions = jnp.zeros((N, H, A))
    de = prop(model, params, KEY, jnp.zeros(D), actions, assignment="stratified", **kw)
    inc = np.diff(np.asarray(de.obs[..., 0]), axis=-1)  # [N, P, H]
    np.testing.assert_allclose(inc[:, 0], 0.25, rtol=1e-6)
    np.testing.assert_allclose(inc[:, 1], 0.5, rtol=1e-6)
    noisy = prop(model, params, KEY, jnp.zeros(D), actions, sample=True, **kw)
    assert np.std(np.diff(np.asarray(noisy.obs[..., 0]), axis=-1)) > 0.5  # unit-variance noise


def test_mean_matches_a_plain_loop_over_the_members_average():
    model, params = gaussian()
    obs, actions = inputs()
    ref_ret, ref_obs = reference(model, params, obs, actions, "mean")
    all_ret, _ = reference(model, params, obs, actions, "all")
    assert np.max(np.abs(ref_ret - all_ret)) > 1e-3  # 'mean' is not the same as 'all' here
    r = prop(
        model,
        params,
        KEY,
        obs,
        actions,
        reward_fn=reward_fn,
        constraints_fn=limit,
        method="mean",
        particles=4,
        return_obs=True,
    )
    np.testing.assert_allclose(r.returns, ref_ret, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(r.obs, ref_obs, rtol=1e-5, atol=1e-5)


# The known-prediction tests share one set of functions. Only obs[0] moves (obs[1:] stay
# constant), so the termination window (obs[1], obs[2]) is set by the initial observation.
def ones(o, a, o2):
    return jnp.ones(())


def in_window(o):
    return (o[0] > o[1]) & (o[0] < o[2])


NEVER = jnp.array([0.0, 1e9, 1e9])


def known(method, deltas, obs=NEVER, members=None, assignment="stratified", key=KEY):
    model, params = constant_delta(deltas)
    return prop(
        model,
        params,
        key,
        obs,
        jnp.zeros((N, H, A)),
        reward_fn=ones,
        terminated_fn=in_window,
        constraints_fn=limit,
        method=method,
        particles=4,
        members=members,
        sample=False,
        assignment=assignment,
        return_obs=True,
    )


def increments(method, assignment="stratified", key=KEY):
    """obs[0] increments [N, P, H] of each particle; member 0 adds 0 and member 1 adds 1."""
    r = known(method, [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], assignment=assignment, key=key)
    return np.diff(np.asarray(r.obs[..., 0]), axis=-1)


def test_ts1_mixes_members_within_a_particle():
    inc = increments("ts1")
    assert set(np.unique(inc)) == {0.0, 1.0}
    # the permutation sends exactly half of all states to each member at every step
    np.testing.assert_array_equal(inc.sum((0, 1)), N * 4 / 2)
    mixed = (inc.min(-1) == 0.0) & (inc.max(-1) == 1.0)  # [N, P]
    # a particle stays with one member for 6 steps with probability 1 / 32
    assert mixed.sum() >= N * 4 - 4
    # and the draws differ between particles (not one member schedule shared by all)
    assert len({tuple(row) for row in inc.reshape(-1, H)}) > 10


def test_stratified_tsinf_keeps_particle_p_on_member_p_mod_k():
    inc = increments("tsinf")
    for p in range(4):
        np.testing.assert_array_equal(inc[:, p], float(p % 2))


def test_random_tsinf_keeps_each_particle_on_a_random_member():
    inc = increments("tsinf", assignment="random")  # [N, P, H]
    # every particle keeps one member for the whole horizon
    np.testing.assert_array_equal(inc, inc[..., :1].repeat(H, -1))
    on_1 = inc[..., 0]  # [N, P]: 1 where the particle uses member 1
    # balanced over the batch: each member computes half of all N * P particles
    assert on_1.sum() == N * 4 / 2
    # but not per candidate (all 7 candidates split 2 / 2 has probability
    # C(4, 2)^7 / C(28, 14) ~ 7e-3; the draw is fixed by the key, so this is deterministic)
    assert len(set(on_1.sum(1))) > 1
    # and the assignment is drawn anew in every call (another key, another assignment)
    other = increments("tsinf", assignment="random", key=jax.random.PRNGKey(1))[..., 0]
    assert np.any(other != on_1)


# member 0 adds 0.25 to obs[0] per step, member 1 adds 0.5; their average adds 0.375
DELTAS = [[0.25, 0.0, 0.0], [0.5, 0.0, 0.0]]


@pytest.mark.parametrize(
    ("method", "expected"),
    [
        # obs[0] > 1.1 first at step 5 (1.25) for member 0, at step 3 (1.5) for member 1
        ("all", 4.0),
        ("tsinf", 4.0),  # stratified: two particles on each member
        ("mean", 3.0),  # 1.125 at step 3
    ],
)
def test_termination_stops_the_reward_after_the_terminating_step(method, expected):
    np.testing.assert_array_equal(known(method, DELTAS).returns, H)  # never terminates
    r = known(method, DELTAS, obs=jnp.array([0.0, 1.1, 1e9]))
    np.testing.assert_array_equal(r.returns, expected)
    # a termination that holds at one step only still ends the rollout there (sticky)
    r = known(method, DELTAS, obs=jnp.array([0.0, 1.1, 1.6]))
    np.testing.assert_array_equal(r.returns, expected)
    # terminating at the first step keeps exactly that step's reward
    r = known(method, DELTAS, obs=jnp.array([0.0, 0.0, 1e9]))
    np.testing.assert_array_equal(r.returns, 1.0)


def test_ts1_termination_lies_between_the_members():
    r = known("ts1", DELTAS, obs=jnp.array([0.0, 1.1, 1e9]))
    assert np.all(r.returns >= 3.0) and np.all(r.returns <= 5.0)
    assert np.any(r.returns != 4.0)  # particles do switch members
    np.testing.assert_array_equal(np.asarray(r.returns) * 4 % 1, 0.0)  # mean of 4 particles


def test_random_tsinf_termination_averages_the_members_over_the_batch():
    r = known("tsinf", DELTAS, obs=jnp.array([0.0, 1.1, 1e9]), assignment="random")
    # each particle ends at step 5 (member 0) or 3 (member 1), half of them on each member
    assert np.all(r.returns >= 3.0) and np.all(r.returns <= 5.0)
    np.testing.assert_allclose(np.mean(r.returns), 4.0, rtol=1e-6)


def test_violations_count_steps_past_the_constraint():
    # member 0: obs[0] = 0.25 t > 1 at t = 5, 6 (h = 0 at t = 4 is safe); member 1: t = 3..6;
    # their average: 0.375 t > 1 at t = 3..6
    for method, expected in [("all", 3.0), ("tsinf", 3.0), ("mean", 4.0)]:
        np.testing.assert_array_equal(known(method, DELTAS).violations, expected, method)
    # the elites: member 0 only, two violating steps
    r = known("all", DELTAS, members=jnp.array([0]))
    np.testing.assert_array_equal(r.violations, 2.0)
    np.testing.assert_array_equal(r.returns, H)
    # violations after a predicted termination are not counted (member 0 ends at t = 5)
    r = known("all", DELTAS, obs=jnp.array([0.0, 1.1, 1e9]), members=jnp.array([0]))
    np.testing.assert_array_equal(r.violations, 1.0)
    np.testing.assert_array_equal(r.returns, 5.0)


def test_learned_reward_head_is_used_without_a_reward_fn():
    model, params = constant_delta(DELTAS, learn_reward=True, reward=2.0)
    r = prop(
        model,
        params,
        KEY,
        jnp.zeros(D),
        jnp.zeros((N, H, A)),
        reward_fn=None,
        method="tsinf",
        particles=2,
        sample=False,
    )
    np.testing.assert_allclose(r.returns, 2.0 * H)
    assert r.obs is None  # predicted observations only when asked for


def test_oracle_objective_matches_a_loop_over_the_true_dynamics():
    task = tasks.make("pendulum-swingup")
    x = jnp.array([2.5, 1.0])
    actions = jnp.asarray(np.random.default_rng(0).uniform(-1.0, 1.0, (3, 8, 1)), jnp.float32)
    h_fn = lambda o: jnp.array([0.6 - jnp.abs(o[2])])  # |omega| <= 0.6
    objective = oracle_objective(
        task.dynamics, task.observe, x, reward_fn=task.reward, constraints_fn=h_fn
    )
    ret, viol = jax.jit(objective)(jax.random.PRNGKey(1), actions)
    dyn = jax.jit(task.dynamics)
    rew = jax.jit(lambda s, a, s2: task.reward(task.observe(s), a, task.observe(s2)))
    ref_ret, ref_viol = [], []
    for seq in actions:
        s, total, count = x, 0.0, 0
        for a in seq:
            s2 = dyn(s, a)
            total += float(rew(s, a, s2))
            count += int(abs(float(s2[1])) > 0.6)
            s = s2
        ref_ret.append(total)
        ref_viol.append(count)
    np.testing.assert_allclose(ret, ref_ret, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(viol, ref_viol)
    assert 0 < max(ref_viol) < 8  # the constraint is active for some steps only


def slot_order_reference(model, params, key, obs, actions, particles, method):
    """Sampled TS1 / random TS-inf written slot by slot, as the module docstring states it:
    the assignment ``perm`` (group g computes the slots ``perm[g M : (g + 1) M]``), one key per
    step from a split chain (its noise key and its assignment key), noise per particle and
    step; every slot steps through its own member's prediction, in slot order."""
    n, h, _ = actions.shape
    k, s = params.max_logvar.shape[0], n * particles
    m = s // k
    if method == "tsinf":
        key, k_assign = jax.random.split(key)
        fixed = jax.random.permutation(k_assign, s)
    predict = jax.vmap(model.predict, (0, 0, 0))
    o = jnp.broadcast_to(obs, (s, D))
    ret = jnp.zeros(s)
    for t in range(h):
        key, k_step = jax.random.split(key)
        k_noise, k_perm = jax.random.split(k_step)
        perm = fixed if method == "tsinf" else jax.random.permutation(k_perm, s)
        group_of_slot = jnp.argsort(perm) // m  # slot perm[j] is computed by group j // m
        slot_params = jax.tree.map(lambda x: x[group_of_slot], params)
        a = jnp.repeat(actions[:, t], particles, 0)
        z = jax.random.normal(k_noise, (particles, D))[jnp.arange(s) % particles]
        pred = predict(slot_params, o, a)
        o2 = pred.mean + jnp.sqrt(pred.var) * z
        ret = ret + jax.vmap(reward_fn)(o, a, o2)
        o = o2
    return ret.reshape(n, particles).mean(1)


@pytest.mark.parametrize("method", ["tsinf", "ts1"])
def test_sampled_rollout_matches_a_slot_by_slot_reference(method):
    """The scan keeps TS-inf's rows in member-group order (and draws every step's noise before
    the loop); the returns are those of every slot stepped on its own, in slot order."""
    model, params = gaussian()
    obs, actions = inputs()
    key = jax.random.PRNGKey(3)
    ref = slot_order_reference(model, params, key, obs, actions, 4, method)
    got = prop(model, params, key, obs, actions, reward_fn=reward_fn, method=method, particles=4)
    # float32 sums of six rewards of order one: agreement to rounding
    np.testing.assert_allclose(got.returns, ref, rtol=1e-5, atol=1e-5)
    assert np.ptp(np.asarray(ref)) > 1e-2  # candidates differ, so a mix-up would show


def test_model_objective_is_propagate():
    model, params = gaussian()
    obs, actions = inputs()
    kw = dict(reward_fn=reward_fn, constraints_fn=limit, method="ts1", particles=4)
    key = jax.random.PRNGKey(5)
    # built inside a jitted call from params passed as an argument, as its docstring says; a
    # separate trace from `prop`, so this also checks that the same key gives the same returns
    objective = jax.jit(lambda p, k, acts: model_objective(model, p, obs, **kw)(k, acts))
    ret, viol = objective(params, key, actions)
    ref = prop(model, params, key, obs, actions, return_obs=True, **kw)
    np.testing.assert_allclose(ret, ref.returns, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(viol, ref.violations)
    assert np.any(ref.violations > 0)  # the constraint is active, so violations are compared


def test_bad_inputs_raise():
    model, params = gaussian()
    obs, actions = inputs()
    with pytest.raises(ValueError, match="unknown propagation 'bogus'"):
        propagate(model, params, KEY, obs, actions, reward_fn=reward_fn, method="bogus")
    for method in ("ts1", "tsinf"):
        with pytest.raises(ValueError, match="multiple of the members"):
            propagate(
                model, params, KEY, obs, actions, reward_fn=reward_fn, method=method, particles=3
            )
    with pytest.raises(ValueError, match="multiple of the members"):  # 4 particles, 3 elites
        propagate(
            model,
            params,
            KEY,
            obs,
            actions,
            reward_fn=reward_fn,
            particles=4,
            members=jnp.array([0, 1, 0]),
        )
    with pytest.raises(ValueError, match="reward head"):
        propagate(model, params, KEY, obs, actions, reward_fn=None, particles=4)
