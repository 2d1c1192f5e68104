"""Discrete-action tasks: the discretised cart-pole's spec and step, and Discrete spaces through
the Gymnasium bridge both ways."""

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbrax import acting, tasks
from mbrax.tasks.discrete import action_index, discretised, uniform_levels
from mbrax.tasks.gym_bridge import GymTask, JaxTaskEnv


def test_discrete_cartpole_spec():
    task = tasks.make("cartpole-swingup-discrete")
    spec = task.spec
    assert spec.num_actions == 5 and spec.act_dim == 1
    assert spec.act_low == (0.0,) and spec.act_high == (4.0,)
    assert (spec.obs_dim, spec.episode_len, spec.dt) == (5, 200, 0.05)
    assert tasks.make("cartpole-swingup-discrete", levels=3).spec.num_actions == 3
    # a continuous task's spec dict (run configs, their identity) has no num_actions
    assert "num_actions" not in tasks.make("cartpole-swingup").spec._asdict()
    assert spec._asdict()["num_actions"] == 5
    assert task.ilqr_cost is None and task.pilco_problem is None and task.system is None


def test_discrete_step_applies_the_level():
    """Index i steps the continuous task with the force level i: same state, observation and
    reward (the level's action cost) as the continuous task given that level."""
    disc, cont = tasks.make("cartpole-swingup-discrete"), tasks.make("cartpole-swingup")
    state, obs = disc.reset(jax.random.PRNGKey(0))
    levels = np.linspace(-1.0, 1.0, 5)
    for i in range(5):
        s_d, o_d, r_d, t_d = jax.jit(disc.step)(state, jnp.array([float(i)]))
        s_c, o_c, r_c, t_c = jax.jit(cont.step)(state, jnp.array([levels[i]], jnp.float32))
        np.testing.assert_array_equal(np.asarray(s_d.x), np.asarray(s_c.x))
        np.testing.assert_array_equal(np.asarray(o_d), np.asarray(o_c))
        assert float(r_d) == float(r_c) and bool(t_d) == bool(t_c)
        r = disc.reward(obs, jnp.array([float(i)]), o_d)
        assert float(r) == pytest.approx(float(r_c), abs=1e-6)
    # full force moves the cart the other way from the opposite force
    x_lo = disc.dynamics(state.x, jnp.array([0.0]))
    x_hi = disc.dynamics(state.x, jnp.array([4.0]))
    assert float(x_lo[1]) < 0.0 < float(x_hi[1])


def test_action_index_rounds_and_clips():
    idx = [int(action_index(jnp.array([a]), 5)) for a in (-3.0, 0.4, 0.6, 2.5, 3.9, 9.0)]
    assert idx == [0, 0, 1, 2, 4, 4]  # 2.5 rounds half to even


def test_discrete_episode_through_acting():
    """The index travels through ``acting.episode`` and ``Transition.action`` as a float."""
    task = tasks.make("cartpole-swingup-discrete", episode_len=20)

    def act(state, key, obs, task_state):
        a = jax.random.randint(key, (1,), 0, task.spec.num_actions).astype(jnp.float32)
        return a, state, ()

    ep = jax.jit(lambda k: acting.episode(task, acting.actor(act), k))(jax.random.PRNGKey(1))
    a = np.asarray(ep.transitions.action)
    assert a.shape == (20, 1) and a.dtype == np.float32
    assert set(np.unique(a)) <= {0.0, 1.0, 2.0, 3.0, 4.0}


def test_discretised_refuses_bad_levels():
    with pytest.raises(ValueError, match="within the action bounds"):
        discretised(tasks.make("cartpole-swingup"), [[-2.0], [1.0]], "x")
    with pytest.raises(ValueError, match="at least 2"):
        uniform_levels(1)


def test_gym_discrete_cartpole():
    """CartPole-v1 through the bridge: Discrete(2) becomes num_actions 2, a float index steps
    it, and the registered JAX reward and termination agree with the environment."""
    task = GymTask("CartPole-v1")
    try:
        spec = task.spec
        assert spec.num_actions == 2 and spec.act_dim == 1 and spec.act_high == (1.0,)
        obs = task.reset(seed=0)
        for t in range(200):
            a = np.array([float(t % 3 == 0)], np.float32)
            obs2, r, term, trunc = task.step(a)
            assert float(task.reward(obs, a, obs2)) == r
            assert bool(task.terminated(obs2)) == term
            obs = obs2
            if term:
                break
        assert term, "alternating pushes should drop the pole within 200 steps"
    finally:
        task.close()


def test_jax_env_discrete_space():
    env = JaxTaskEnv(tasks.make("cartpole-swingup-discrete", episode_len=5))
    assert env.action_space == gymnasium.spaces.Discrete(5)
    obs, _ = env.reset(seed=0)
    obs2, r, term, trunc, _ = env.step(4)
    assert obs2.shape == (5,) and np.isfinite(r) and not term and not trunc
