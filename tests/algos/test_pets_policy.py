"""MPC with a policy in PETS: a student imitating the executed actions seeds the planner's
population (algos.pets_act)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbrax import tasks
from mbrax.algos import pets_act
from mbrax.algos.pets import PETS, PETSConfig, PlannerConfig
from mbrax.data.buffer import buffer_add, buffer_init
from mbrax.models import FitConfig, ModelConfig
from mbrax.types import Transition

CFG = PETSConfig(
    episodes=3,
    seed_episodes=1,
    particles=2,
    planner=PlannerConfig(name="cem", horizon=6, population=24, elites=4, iterations=2),
    ensemble=ModelConfig(members=2, hidden=(8,)),
    fitting=FitConfig(max_epochs=2, patience=2),
    policy_share=0.25,
    policy_steps=50,
    policy_hidden=(16,),
)


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def test_the_policy_is_refit_each_episode_and_its_plans_are_counted_without_recompiling():
    pets = PETS(tasks.make("point-mass", episode_len=20), CFG, seed=0)
    # 6 of the 24 candidates are the policy's: the sampled population shrinks to 18
    assert pets_act.policy_count(CFG) == 6
    assert pets_act.planner_config(CFG).population == 18
    same = lambda a, b: all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    before = _leaves(pets.state.policy.student)
    rows = [pets.run_episode()]  # the random seed episode: no policy
    assert "policy_plans" not in rows[0]
    rows.append(pets.run_episode())  # the first planned one: nothing planned to imitate yet
    assert same(before, _leaves(pets.state.policy.student))
    rows.append(pets.run_episode())  # refit on the planned episode before it
    assert not same(before, _leaves(pets.state.policy.student))
    for r in rows[1:]:
        assert 0.0 <= r["policy_plans"] <= 1.0 and np.isfinite(r["return"])
    # a new policy's params are arguments of the compiled episode: one compilation for both
    assert pets._compiled["episode_random=False"]._cache_size() == 1


def test_the_policy_imitates_the_executed_actions():
    """Behaviour cloning on a buffer whose actions are a known function of the observation
    (episode 1) next to random ones (episode 0, the seed episode, left out): the student's
    error falls well below the actions' spread."""
    spec = tasks.make("point-mass").spec
    prior = pets_act.policy_init(jax.random.PRNGKey(0), spec, CFG)
    obs = jax.random.uniform(jax.random.PRNGKey(1), (400, 2), minval=-1.0, maxval=1.0)
    act = jnp.tanh(-1.5 * obs[:, :1] - 0.5 * obs[:, 1:])
    noise = jax.random.uniform(jax.random.PRNGKey(2), (400, 1), minval=-1.0, maxval=1.0)
    episode = (jnp.arange(400) >= 200).astype(jnp.int32)
    z = jnp.zeros(400)
    buf = buffer_add(buffer_init(512, 2, 1), Transition(obs, jnp.where(episode[:, None] == 1,
                     act, noise), z, obs, z > 0, z > 0, episode))  # fmt: skip
    prior = pets_act.fit_policy(prior, buf, jax.random.PRNGKey(3), 400, 1)
    pred = jax.vmap(prior.student)(obs[200:])
    rmse = float(jnp.sqrt(jnp.mean((pred - act[200:]) ** 2)))
    assert rmse < 0.3 * float(jnp.std(act[200:])), (rmse, float(jnp.std(act[200:])))


def test_bad_policy_settings_are_refused():
    with pytest.raises(ValueError, match="policy share"):
        PETSConfig(policy_share=1.0)
    with pytest.raises(ValueError, match="sampling planner"):
        PETSConfig(policy_share=0.2, planner=PlannerConfig(name="random"))
    with pytest.raises(ValueError, match="policy noise"):
        PETSConfig(policy_share=0.2, policy_noise=-0.1)
