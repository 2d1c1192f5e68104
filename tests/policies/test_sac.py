"""SAC: the squashed Gaussian's density, the critic target, a pure update, config checks, and
the compiled loop learning the 1-D point mass against its clipped LQR controller."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbrax import acting, tasks
from mbrax.data.buffer import buffer_add
from mbrax.planners.lqr import dlqr, linearize
from mbrax.policies import networks as nets
from mbrax.policies.sac import SAC, SACConfig, critic_target, evaluate
from mbrax.tasks import point_mass as pm
from mbrax.types import Transition

# The learning run: 3000 env steps (4 environments x 750 steps, in two calls of train_chunk),
# 500 of them uniformly random, 4 updates per transition on minibatches of 128, 64x64 networks,
# discount 0.95 for the 50-step episodes. LQR cost / SAC cost at 3000 steps, seeds 0-5:
# 0.93, 0.96, 0.88, 0.94, 0.91, 0.96 (at discount 0.99, seeds 0-3: 0.90, 0.93, 0.84, 0.93):
# the assertion keeps the margin below the worst seed.
LEARN = SACConfig(
    hidden=(64, 64),
    discount=0.95,
    actor_lr=1e-3,
    critic_lr=1e-3,
    alpha_lr=1e-3,
    batch_size=128,
    buffer_capacity=3000,
    warmup_steps=500,
    updates_per_step=4.0,
    n_envs=4,
    chunk_steps=375,
)
SEED = 0
EVAL_EPISODES = 64
EVAL_KEY = jax.random.PRNGKey(12345)


def lqr_actor(task):
    """Clipped infinite-horizon LQR: ``u = clip(-K x, -1, 1)`` with ``K`` from ``dlqr`` on the
    task's exact linear dynamics (``linearize`` at the origin: the double integrator is linear)
    and the reward's weights ``Q = diag(POS_WEIGHT, VEL_WEIGHT)``, ``R = ACT_WEIGHT`` (the
    reward is ``-(x'Q x + u'R u)`` on the state before the step, the LQR stage cost)."""
    lin = linearize(task.dynamics, jnp.zeros(2), jnp.zeros(1))
    q = np.diag([pm.POS_WEIGHT, pm.VEL_WEIGHT])
    k, _ = dlqr(lin.A, lin.B, q, np.array([[pm.ACT_WEIGHT]]))
    k = jnp.asarray(k, jnp.float32)
    return acting.actor(lambda s, key, obs, ts: (jnp.clip(-k @ obs, -1.0, 1.0), s, ()))


@pytest.fixture(scope="module")
def trained():
    task = tasks.make("point-mass")
    sac = SAC(task, LEARN)
    key = jax.random.PRNGKey(SEED)
    state, envs = sac.init(key), sac.envs_init(jax.random.fold_in(key, 1))
    state, envs, m1 = sac.train_chunk(state, envs)
    size_after_first = sac.train_chunk._cache_size()
    state, envs, m2 = sac.train_chunk(state, envs)
    return task, sac, state, (m1, m2), (size_after_first, sac.train_chunk._cache_size())


def test_sac_approaches_the_clipped_lqr_return_in_3k_steps(trained):
    task, _, state, (m1, m2), (first, second) = trained
    assert first == second == 1  # the second chunk did not recompile
    assert int(m2["env_steps"]) == 3000
    # updates follow every step from the one that completes the warm-up on
    assert int(m2["updates"]) == LEARN.updates_per_env_step * ((3000 - 500) // 4 + 1)
    sac_ret = float(jnp.mean(evaluate(state, task, EVAL_KEY, EVAL_EPISODES)))
    # the same start states: evaluate runs episode i with split(EVAL_KEY, episodes)[i]
    keys = jax.random.split(EVAL_KEY, EVAL_EPISODES)
    lqr_ret = float(
        jnp.mean(jax.vmap(lambda k: acting.episode(task, lqr_actor(task), k).ret)(keys))
    )
    assert lqr_ret < 0 and sac_ret < 0
    ratio = lqr_ret / sac_ret  # returns are negated costs: the LQR cost over SAC's
    assert ratio >= 0.85, (sac_ret, lqr_ret)


def test_train_chunk_does_not_recompile():
    """Two calls of the compiled loop on a small config (the learning run above checks the
    same at its own size): one compilation. The config of the tiny `mbrax train sac` runs
    (tests/cli/test_train_sac.py, tests/runs/test_faults.py): the suite compiles it once."""
    cfg = SACConfig(hidden=(16,), batch_size=32, buffer_capacity=400, warmup_steps=50,
                    chunk_steps=50)  # fmt: skip
    sac = SAC(tasks.make("point-mass"), cfg)
    key = jax.random.PRNGKey(0)
    state, envs = sac.init(key), sac.envs_init(jax.random.fold_in(key, 1))
    state, envs, _ = sac.train_chunk(state, envs)
    first = sac.train_chunk._cache_size()
    state, envs, m = sac.train_chunk(state, envs)
    assert int(m["env_steps"]) == 100
    assert first == sac.train_chunk._cache_size() == 1


def test_terminated_transitions_are_not_bootstrapped():
    reward = jnp.array([1.0, 1.0])
    terminated = jnp.array([True, False])
    y = critic_target(reward, terminated, jnp.array([5.0, 5.0]), jnp.array([-2.0, -2.0]), 0.5,
                      0.9)  # fmt: skip
    np.testing.assert_allclose(y, [1.0, 1.0 + 0.9 * (5.0 + 0.5 * 2.0)], rtol=1e-6)


def _density_setup():
    mean, log_std = jnp.array([0.4]), jnp.array([-0.3])
    low, high = (-2.0,), (3.0,)  # not symmetric: the affine scale enters the density
    return mean, log_std, low, high


def test_squashed_log_prob_is_the_density_of_the_samples():
    mean, log_std, low, high = _density_setup()
    n = 200_000
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    a, logp = jax.vmap(lambda k: nets.squashed_sample(k, mean, log_std, low, high))(keys)
    a = np.asarray(a[:, 0])
    assert a.min() > -2.0 and a.max() < 3.0
    # the sample's log-density is the density at the action it returned
    back = jax.vmap(lambda x: nets.squashed_log_prob(x, mean, log_std, low, high))(a[:1000, None])
    np.testing.assert_allclose(back, logp[:1000], atol=2e-3)
    # the density integrates to one and gives every bin its Monte-Carlo frequency
    grid = np.linspace(-2.0, 3.0, 20_001)[1:-1]
    dens = np.exp(np.asarray(jax.vmap(
        lambda x: nets.squashed_log_prob(x, mean, log_std, low, high))(grid[:, None])))  # fmt: skip
    assert abs(np.trapezoid(dens, grid) - 1.0) < 1e-3
    edges = np.linspace(-2.0, 3.0, 21)
    counts, _ = np.histogram(a, edges)
    for lo, hi, c in zip(edges[:-1], edges[1:], counts, strict=True):
        inside = (grid >= lo) & (grid <= hi)
        p = np.trapezoid(dens[inside], grid[inside])
        se = np.sqrt(p * (1 - p) / n)
        assert abs(c / n - p) < 5 * se + 2e-4, (lo, hi, c / n, p)


def _small_state(seed=0):
    task = tasks.make("point-mass")
    sac = SAC(task, SACConfig(hidden=(16, 16), batch_size=32, buffer_capacity=64, warmup_steps=0))
    state = sac.init(jax.random.PRNGKey(seed))
    rng = np.random.default_rng(seed)
    n = 64
    batch = Transition(
        obs=jnp.asarray(rng.normal(size=(n, 2)), jnp.float32),
        action=jnp.asarray(rng.uniform(-1, 1, size=(n, 1)), jnp.float32),
        reward=jnp.asarray(rng.normal(size=n), jnp.float32),
        next_obs=jnp.asarray(rng.normal(size=(n, 2)), jnp.float32),
        terminated=jnp.asarray(rng.random(n) < 0.2),
        truncated=jnp.zeros(n, bool),
        episode=jnp.zeros(n, jnp.int32),
    )
    return sac, state._replace(buffer=buffer_add(state.buffer, batch)), batch


def test_update_is_pure():
    sac, state, batch = _small_state()
    before = jax.tree.map(np.array, state)
    new, metrics = jax.jit(sac.update)(state, batch)
    for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(state), strict=True):
        np.testing.assert_array_equal(a, np.asarray(b))
    assert int(new.updates) == 1 and int(state.updates) == 0
    assert not np.array_equal(before.actor.layers[0].weight, new.actor.layers[0].weight)
    assert not np.array_equal(before.critic.layers[0].weight, new.critic.layers[0].weight)
    assert float(new.log_alpha) != float(state.log_alpha)
    # the targets move by tau toward the updated critics
    w_t = np.asarray(new.target_critic.layers[0].weight)
    w_expect = (
        0.005 * np.asarray(new.critic.layers[0].weight) + 0.995 * before.critic.layers[0].weight
    )
    np.testing.assert_allclose(w_t, w_expect, rtol=1e-5, atol=1e-7)
    assert all(np.isfinite(float(v)) for v in metrics.values())
    again, _ = jax.jit(sac.update)(state, batch)  # the same input gives the same output
    for a, b in zip(jax.tree.leaves(new), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"hidden": ()}, "hidden sizes"),
        ({"hidden": (64, 0)}, "hidden sizes"),
        ({"critic_lr": 0.0}, "critic_lr must be positive"),
        ({"init_temperature": -1.0}, "init_temperature must be positive"),
        ({"batch_size": 0}, "batch size"),
        ({"discount": 1.5}, "discount"),
        ({"tau": 0.0}, "tau"),
        ({"log_std_min": 2.0, "log_std_max": -20.0}, "log_std_min"),
        ({"n_envs": 0}, "n_envs"),
        ({"buffer_capacity": 2, "n_envs": 4}, "buffer capacity"),
        ({"warmup_steps": -1}, "warmup"),
        ({"updates_per_step": 0.3, "n_envs": 2}, "whole number"),
        ({"chunk_steps": 0}, "chunk steps"),
    ],
)
def test_config_validation(kwargs, message):
    with pytest.raises(ValueError, match=message):
        SACConfig(**kwargs)
