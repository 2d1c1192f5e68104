"""Nothing recompiles after the first planning episode.

Compilations are counted with a ``jax.monitoring`` listener on the backend-compile event, which
fires once for every XLA executable built (jit cache misses, eager ops seen for the first time).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import count_compiles
from mbrax.algos.pets import PETS, PETSConfig, PlannerConfig, build_planner
from mbrax.models.ensemble import ModelConfig, make_model
from mbrax.models.fit import FitConfig
from mbrax.rollout import model_objective
from mbrax.tasks.cartpole import cartpole_swingup
from mbrax.types import TaskSpec


def test_counter_sees_a_new_compilation():
    """The counter itself works: a fresh jitted function compiles once, then is cached."""
    f = jax.jit(lambda x: jnp.sin(x) * 3.0 + 1.0)
    x, y, z = jnp.arange(7.0), jnp.ones(7), jnp.arange(8.0)
    with count_compiles() as first:
        f(x).block_until_ready()
    with count_compiles() as second:
        f(y).block_until_ready()
    with count_compiles() as new_shape:
        f(z).block_until_ready()
    assert len(first) >= 1
    assert len(second) == 0
    assert len(new_shape) >= 1


@pytest.mark.parametrize("name", ["random", "cem", "icem", "mppi"])
def test_second_planning_episode_compiles_nothing(name):
    """An MPC episode through a learned ensemble, then another with new params (a refit model),
    a new start and new keys: the second builds no executable."""
    model = make_model(ModelConfig(members=2, hidden=(8,)), 3, 1)
    spec = TaskSpec("toy", 3, 1, (-1.0,), (1.0,), 3, 0.1)
    planner = build_planner(PlannerConfig(name=name, horizon=4, population=16, iterations=2,
                                          elites=4), spec)  # fmt: skip

    @jax.jit
    def step(params, pstate, key, obs):
        objective = model_objective(model, params, obs, reward_fn=lambda o, a, o2: -o2 @ o2,
                                    method="tsinf", particles=2)  # fmt: skip
        seq, pstate, info = planner.plan(pstate, key, obs, objective)
        return seq[0], pstate, info.best_return

    def episode(seed):
        params = model.init(jax.random.PRNGKey(seed))
        key = jax.random.PRNGKey(100 + seed)
        obs = jnp.full(3, 0.1 * seed, jnp.float32)
        pstate = planner.init()
        for _ in range(3):
            key, k = jax.random.split(key)
            a, pstate, ret = step(params, pstate, k, obs)
            obs = obs + 0.1 * a[0]
        return float(ret)

    with count_compiles() as first:
        r1 = episode(1)
    with count_compiles() as second:
        r2 = episode(2)
    assert len(first) >= 1
    assert len(second) == 0, f"{len(second)} compilations in the second episode"
    assert np.isfinite(r1) and np.isfinite(r2)


def test_second_pets_episode_compiles_nothing():
    """PETS on a short cart-pole swing-up: the first planning episode (model fit, compiled MPC
    episode) compiles; the next one, on more data with refit params, compiles nothing."""
    cfg = PETSConfig(
        episodes=4,
        seed_episodes=1,
        particles=2,
        planner=PlannerConfig(name="cem", horizon=5, population=16, iterations=2, elites=4),
        ensemble=ModelConfig(members=2, hidden=(16,)),
        fitting=FitConfig(max_epochs=2, patience=2),
    )
    pets = PETS(cartpole_swingup(episode_len=20), cfg, seed=0)
    pets.run_episode()  # random actions
    with count_compiles() as first:
        pets.run_episode()
    with count_compiles() as second:
        row = pets.run_episode()
    assert len(first) >= 1
    assert len(second) == 0, f"{len(second)} compilations in the second planning episode"
    assert np.isfinite(row["return"])
