"""The 1-D point mass: exact double-integrator steps, the quadratic reward, clipped actions,
random starts within the bounds, a fixed episode length."""

import jax
import jax.numpy as jnp
import numpy as np

from mbrax import acting, tasks
from mbrax.tasks import point_mass as pm


def test_point_mass_is_registered_and_its_steps_are_exact():
    task = tasks.make("point-mass")
    assert task.spec.obs_dim == 2 and task.spec.act_dim == 1
    dt = task.spec.dt
    x0 = jnp.array([0.3, -0.2])
    # constant acceleration for n steps: p = p0 + v0 t + a t^2 / 2, v = v0 + a t
    a = 0.7
    x = x0
    for _ in range(10):
        x = task.dynamics(x, jnp.array([a]))
    t = 10 * dt
    np.testing.assert_allclose(x, [0.3 - 0.2 * t + 0.5 * a * t**2, -0.2 + a * t], atol=1e-5)


def test_reward_is_the_quadratic_cost_of_the_state_before_the_step_and_actions_are_clipped():
    task = tasks.make("point-mass")
    state, _ = task.reset(jax.random.PRNGKey(0))
    state = state._replace(x=jnp.array([0.5, -1.0]))
    s2, obs2, r, term = task.step(state, jnp.array([3.0]))  # clipped to 1
    expect = -(pm.POS_WEIGHT * 0.25 + pm.VEL_WEIGHT * 1.0 + pm.ACT_WEIGHT * 1.0)
    np.testing.assert_allclose(r, expect, rtol=1e-6)
    np.testing.assert_allclose(obs2, task.dynamics(state.x, jnp.array([1.0])), atol=1e-7)
    assert not bool(term) and int(s2.t) == 1
    assert float(task.reward(jnp.zeros(2), jnp.zeros(1), jnp.zeros(2))) == 0.0


def test_random_starts_and_fixed_episode_length():
    task = tasks.make("point-mass")
    _, obs = jax.vmap(task.reset)(jax.random.split(jax.random.PRNGKey(1), 1000))
    obs = np.asarray(obs)
    assert np.all(np.abs(obs[:, 0]) <= pm.START_POS) and np.all(np.abs(obs[:, 1]) <= pm.START_VEL)
    assert obs[:, 0].std() > 0.4 * pm.START_POS and obs[:, 1].std() > 0.4 * pm.START_VEL
    ep = acting.episode(task, acting.uniform_actor(-1.0, 1.0), jax.random.PRNGKey(2))
    assert int(ep.length) == task.spec.episode_len
    assert bool(ep.transitions.truncated[-1]) and not bool(jnp.any(ep.transitions.terminated))
