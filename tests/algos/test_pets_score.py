"""PETS learns: on a task it solves in a few episodes, the learned model comes close to the
oracle (the same planner through the true dynamics), measured against both in the test."""

from mbrax import tasks
from mbrax.algos.pets import PETS, PETSConfig, PlannerConfig
from mbrax.models import FitConfig, ModelConfig

# the wall task as a plain reaching task (no violation penalty): drive a double integrator
# from p = -1 to p = 0.5 and hold it there
PLANNER = PlannerConfig(
    name="cem", horizon=15, population=64, elites=8, iterations=3, violation_penalty=0.0
)


def test_deterministic_ensemble_pets_closes_nine_tenths_of_the_gap_to_the_oracle():
    """One random episode, three MPC episodes through a deterministic ensemble (PETS's DE-TS):
    the last closes at least 90% of the gap between the random episode's return and the
    oracle's. (Measured: about 97-99% on two seeds, for both model kinds.)"""
    cfg = PETSConfig(
        episodes=4,
        seed_episodes=1,
        particles=3,
        planner=PLANNER,
        ensemble=ModelConfig(kind="deterministic", members=3, hidden=(32, 32)),
        fitting=FitConfig(max_epochs=40, patience=5),
    )
    oracle_cfg = PETSConfig(**{**cfg.__dict__, "model": "oracle", "episodes": 1,
                               "seed_episodes": 0})  # fmt: skip
    oracle = PETS(tasks.make("wall"), oracle_cfg, seed=0).run_episode()["return"]
    pets = PETS(tasks.make("wall"), cfg, seed=0)
    returns = [pets.run_episode()["return"] for _ in range(cfg.episodes)]
    random_return, last = returns[0], returns[-1]
    assert oracle > random_return + 100.0, (oracle, random_return)  # a gap worth closing
    assert last >= oracle - 0.1 * (oracle - random_return), (returns, oracle)
