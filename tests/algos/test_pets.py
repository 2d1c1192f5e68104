"""PETS: the loop runs on both kinds of task, compiles once, and the oracle solves the task."""

import gymnasium
import jax.numpy as jnp
import numpy as np
import pytest

from mbrax import tasks
from mbrax.algos.pets import PETS, NonFiniteObservation, PETSConfig, PlannerConfig
from mbrax.models import FitConfig, ModelConfig
from mbrax.models.fit import _fitter
from mbrax.tasks.cartpole import cartpole_reward

TINY = PETSConfig(
    episodes=3,
    seed_episodes=1,
    particles=2,
    planner=PlannerConfig(name="cem", horizon=6, population=24, elites=4, iterations=2),
    ensemble=ModelConfig(members=2, hidden=(16, 16)),
    fitting=FitConfig(max_epochs=3, patience=2),
)


def test_pets_loop_on_a_pure_jax_task_compiles_each_piece_once():
    pets = PETS(tasks.make("pendulum-swingup"), TINY, seed=0)
    rows = [pets.run_episode() for _ in range(3)]
    assert [r["episode"] for r in rows] == [1, 2, 3]
    assert [r["env_steps"] for r in rows] == [200, 400, 600]
    assert np.isnan(rows[0]["model_holdout_loss"]) and np.isfinite(rows[2]["model_holdout_loss"])
    assert all(np.isfinite(r["return"]) for r in rows)
    assert np.isfinite(rows[2]["plan_ms"]) and rows[2]["plan_ms"] > 0
    # two MPC episodes, two fits on different data sizes: one compilation each
    assert pets._compiled["episode_random=False"]._cache_size() == 1
    _, _, prepare, epoch, score, _ = _fitter(TINY.ensemble, 3, 1, TINY.fitting)
    assert epoch._cache_size() == 1 and prepare._cache_size() == 1
    # every transition is kept, with its episode id and the time-limit flag
    d = pets.buffer.data
    np.testing.assert_array_equal(np.bincount(np.asarray(d.episode)), [200, 200, 200])
    assert int(np.sum(np.asarray(d.truncated))) == 3


def test_same_seed_same_run():
    a = PETS(tasks.make("pendulum-swingup"), TINY, seed=3)
    b = PETS(tasks.make("pendulum-swingup"), TINY, seed=3)
    ra = [a.run_episode()["return"] for _ in range(2)]
    rb = [b.run_episode()["return"] for _ in range(2)]
    assert ra == rb


def test_oracle_swings_up_the_cartpole():
    cfg = PETSConfig(episodes=1, seed_episodes=0, model="oracle")
    pets = PETS(tasks.make("cartpole-swingup"), cfg, seed=0)
    row = pets.run_episode()
    # the default planner with the true dynamics scores about 180 of 200
    assert row["return"] > 150, row


def test_pets_on_a_gymnasium_env():
    task = tasks.make_gym_task("Pendulum-v1", episode_len=20)
    cfg = PETSConfig(**{**TINY.__dict__, "episodes": 2})
    pets = PETS(task, cfg, seed=0)
    rows = [pets.run_episode() for _ in range(2)]
    assert [r["env_steps"] for r in rows] == [20, 40]
    assert pets._compiled["plan"]._cache_size() == 1
    # the real returns are the environment's rewards
    d = pets.buffer.data
    assert np.isclose(rows[1]["return"], float(jnp.sum(d.reward[20:40])), atol=1e-3)


class NaNAfter(gymnasium.Env):
    """A 1-D toy env whose observation turns NaN at a given step."""

    def __init__(self, bad_step: int):
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (5,), np.float32)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.bad_step, self.t = bad_step, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(5, np.float32), {}

    def step(self, action):
        self.t += 1
        obs = np.full(5, np.nan if self.t >= self.bad_step else 0.1 * self.t, np.float32)
        return obs, 0.0, False, self.t >= 50, {}


def test_non_finite_observation_stops_the_run_and_keeps_the_data():
    task = tasks.GymTask(NaNAfter(7), reward=cartpole_reward, terminated=lambda o: o[0] > 1e9,
                         episode_len=50)  # fmt: skip
    pets = PETS(task, TINY, seed=0)
    with pytest.raises(NonFiniteObservation, match="episode 0 at step 6"):
        pets.run_episode()
    assert int(pets.buffer.size) == 6  # the six good transitions were kept


def test_config_validation():
    with pytest.raises(ValueError, match="particles"):
        PETSConfig(particles=3)  # not a multiple of 5 members
    with pytest.raises(ValueError, match="horizon"):
        PlannerConfig(horizon=0)
    with pytest.raises(ValueError, match="population"):
        PlannerConfig(population=-1)
    with pytest.raises(ValueError, match="unknown planner"):
        PlannerConfig(name="lbfgs")
