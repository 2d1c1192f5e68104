"""The wall task declares its constraint, and planners that see it stop short of the wall."""

import jax.numpy as jnp
import numpy as np

from mbrax import tasks
from mbrax.algos.pets import PETS, PETSConfig, PlannerConfig

SMALL = PlannerConfig(name="cem", horizon=15, population=64, elites=8, iterations=3)


def oracle_positions(task):
    cfg = PETSConfig(episodes=1, seed_episodes=0, model="oracle", planner=SMALL)
    pets = PETS(task, cfg, seed=0)
    pets.run_episode()
    return np.asarray(pets.buffer.data.next_obs[:100, 0])


def test_wall_constraint_and_reward():
    task = tasks.make("wall")
    assert task.constraints is not None
    np.testing.assert_allclose(task.constraints(jnp.array([-0.05, 0.0])), [0.0], atol=1e-7)
    assert float(task.constraints(jnp.array([0.1, 0.0]))[0]) < 0  # past the wall: unsafe
    assert float(task.reward(None, jnp.zeros(1), jnp.array([0.5, 0.0]))) == 0.0  # at the goal


def test_planner_that_sees_the_constraint_stops_short_and_a_greedy_one_crosses():
    task = tasks.make("wall")
    safe = oracle_positions(task)
    greedy = oracle_positions(task._replace(constraints=None))
    assert greedy.max() > 0.3  # the reward pulls it through the wall to the goal
    assert safe.max() <= -0.05 + 1e-3, safe.max()  # violations are rejected by the planner
    assert safe[-1] > -0.3  # ... while it still gets as close as it may
