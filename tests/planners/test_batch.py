"""Batched planning: the planner vmapped over start states plans each as it would alone."""

import jax
import jax.numpy as jnp
import numpy as np

from mbrax.planners import cem
from mbrax.planners.batch import batched, init_batch

H = 5


def objective_of(obs):
    """Every action should equal ``obs[0]`` (the return is minus the squared distance)."""

    def objective(key, actions):  # actions [N, H, 1]
        ret = -jnp.sum((actions[..., 0] - obs[0]) ** 2, axis=-1)
        return ret, jnp.zeros_like(ret)

    return objective


def test_a_batch_plans_each_start_as_it_would_alone():
    planner = cem(horizon=H, low=[-1.0], high=[1.0], population=64, elites=8, iterations=3)
    obs = jnp.array([[0.3, 0.0], [-0.5, 1.0], [0.8, -2.0]])
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    seqs, states, _ = jax.jit(batched(planner, objective_of))(init_batch(planner, 3), keys, obs)
    assert seqs.shape == (3, H, 1)
    assert jax.tree.leaves(states)[0].shape[0] == 3
    one = jax.jit(lambda k, o: planner.plan(planner.init(), k, o, objective_of(o))[0])
    for b in range(3):
        np.testing.assert_allclose(seqs[b], one(keys[b], obs[b]), atol=1e-6)
    # each start was planned for its own target (the optimum: every action obs[0]), not for
    # another start's: its plan is nearest its own
    dist = jnp.mean(jnp.abs(seqs[:, None, :, 0] - obs[None, :, :1]), axis=-1)  # [plan, target]
    np.testing.assert_array_equal(jnp.argmin(dist, axis=1), jnp.arange(3))
