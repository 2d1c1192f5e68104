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


@pytest.fixture(scope="module")
def pendulum_pets():
    """A TINY run on the pendulum, seed 0 (the first test runs it; its programs are reused)."""
    return PETS(tasks.make("pendulum-swingup"), TINY, seed=0)


def test_pets_loop_on_a_pure_jax_task_compiles_each_piece_once(pendulum_pets):
    pets = pendulum_pets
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


def test_same_seed_same_run(pendulum_pets):
    """Two runs built with seed 3 give the same returns (both run on the pendulum run's object:
    its compiled episodes and fit are reused, and each run's state is its own)."""

    def returns(state):
        out = []
        for _ in range(2):
            state, row = pendulum_pets.iterate(state)
            out.append(row["return"])
        return out

    a = PETS(tasks.make("pendulum-swingup"), TINY, seed=3)
    b = PETS(tasks.make("pendulum-swingup"), TINY, seed=3)
    assert returns(a.state) == returns(b.state)


def test_oracle_swings_up_the_cartpole():
    cfg = PETSConfig(episodes=1, model="oracle")  # plans from episode 1 (no seed episode)
    pets = PETS(tasks.make("cartpole-swingup"), cfg, seed=0)
    row = pets.run_episode()
    assert np.isfinite(row["plan_ms"]), row  # planned, not a random episode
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


WALL_PLANNER = PlannerConfig(name="cem", horizon=12, population=32, elites=6, iterations=2)


def test_safety_filter_in_the_loop_logs_the_metrics_and_compiles_once():
    """Learned model, tiny and barely trained: the filter runs in the fused episode, reports
    the metrics, and the planner's state and the model params stay arguments (no recompile).
    The counters are checked against what the filter did at every step: the planner's action
    and the filter's output are recorded from inside the compiled episode, and the barrier
    condition is recomputed through the ensemble at the actions in the buffer."""
    import jax

    from mbrax.algos.pets import SafetyConfig

    # no seed episode: the first MPC episode plans with the initial model, the second is fitted.
    # A margin of 30 standard deviations of the two members' disagreement makes the filter of
    # the untrained model act on some steps of the first episode (so the counts are not 0 = 0).
    safety = SafetyConfig(filter="cbf", kappa=30.0, gamma=0.1)
    cfg = PETSConfig(**{**TINY.__dict__, "episodes": 2, "seed_episodes": 0,
                        "planner": WALL_PLANNER, "safety": safety})  # fmt: skip
    pets = PETS(tasks.make("wall"), cfg, seed=0)
    # record (obs, planner action, filtered action, feasible, residual) of every filter call in
    # the compiled episode; the filter's outputs are passed on unchanged
    calls = []
    filt = pets._filter

    def recording_filter(params, members, obs, x, u_nom):
        u, info = filt(params, members, obs, x, u_nom)
        jax.debug.callback(lambda *a: calls.append([np.asarray(v) for v in a]), obs, u_nom, u,
                           info.feasible, info.residual, ordered=True)  # fmt: skip
        return u, info

    pets._filter = recording_filter
    rows, used = [], []
    for _ in range(2):
        rows.append(pets.run_episode())
        used.append((pets.params, pets.elites))  # the model this episode planned and filtered with
    assert len(calls) == 200
    obs, u_nom, u, feasible, residual = (np.stack(c) for c in zip(*calls, strict=True))
    d = pets.buffer.data
    # the recorded calls are the buffer's steps, and the filter's output is the action applied
    np.testing.assert_array_equal(obs, np.asarray(d.obs[:200]))
    np.testing.assert_array_equal(u, np.asarray(d.action[:200]))

    # the barrier condition E[h'] - kappa std[h'] - (1 - gamma)(h - offset) - offset at the
    # applied actions, recomputed from the members' predictions of the next observation
    def condition(params, members, o, a):
        sub = jax.tree.map(lambda p: p[members], params)
        h_next = jax.vmap(lambda p: pets.barrier(pets.model.predict(p, o, a)[0]))(sub)
        req = (1 - safety.gamma) * (pets.barrier(o) - safety.offset) + safety.offset
        return jnp.mean(h_next, 0) - safety.kappa * jnp.std(h_next, 0) - req

    condition = jax.jit(jax.vmap(condition, in_axes=(None, None, 0, 0)))
    # float32 rounding of O(1) barrier values through the 16-unit network is ~1e-6; 1e-4 is a
    # hundred times that, plus the filter's 1e-12 floor under the variance (kappa * 1e-6)
    tol = 1e-4 + safety.kappa * 1e-6
    feas_tol = 1e-3  # the filter's default: a feasible action meets the condition to this
    for e, r in enumerate(rows):
        s = slice(100 * e, 100 * (e + 1))
        assert {"violations", "failed", "min_h", "filter_active", "infeasible"} <= r.keys()
        assert r["failed"] == int(r["violations"] > 0)
        changed = np.any(u[s] != u_nom[s], axis=-1)
        assert r["filter_active"] == int(np.sum(changed)), (e, r)
        assert r["infeasible"] == int(np.sum(~feasible[s])), (e, r)
        c = np.asarray(condition(*used[e], obs[s], u[s]))
        np.testing.assert_allclose(c, residual[s], rtol=0, atol=tol)  # the reported residual
        # the planner's action is kept only where it meets the condition; a feasible step's
        # action meets it to feas_tol; a step missing it by more is counted infeasible
        assert np.all(c[~changed] >= -tol), c[~changed].min()
        assert np.all(c[feasible[s]] >= -feas_tol - tol), c[feasible[s]].min()
        assert r["infeasible"] >= int(np.sum(np.any(c < -feas_tol - tol, axis=-1)))
    assert rows[0]["filter_active"] > 0, rows[0]
    assert np.isfinite(rows[1]["model_holdout_loss"])
    assert pets._compiled["episode_random=False"]._cache_size() == 1
    # the logged min_h is the true constraint along the recorded states
    h = np.asarray(pets.buffer.data.next_obs[100:200, 0])
    assert np.isclose(rows[1]["min_h"], float(np.min(-0.05 - h)), atol=1e-5)


def test_oracle_with_filter_never_crosses_the_wall_and_blind_planner_does():
    from mbrax.algos.pets import SafetyConfig

    def run(penalty, filt):
        cfg = PETSConfig(episodes=1, seed_episodes=0, model="oracle",
                         planner=PlannerConfig(**{**WALL_PLANNER.__dict__,
                                                  "violation_penalty": penalty}),
                         safety=SafetyConfig(filter=filt))  # fmt: skip
        pets = PETS(tasks.make("wall"), cfg, seed=0)
        row = pets.run_episode()
        return row, float(np.asarray(pets.buffer.data.next_obs[:100, 0]).max())

    blind, p_blind = run(0.0, "none")
    # no constraints seen: through the wall, and the episode reports it
    assert p_blind > 0.0 and blind["violations"] > 0 and blind["min_h"] < 0
    assert blind["filter_active"] == blind["infeasible"] == 0
    safe, p_safe = run(0.0, "cbf")  # blind planner, filter after it
    assert safe["violations"] == 0 and safe["infeasible"] == 0 and safe["filter_active"] > 0
    assert p_safe <= -0.05 and p_safe > -0.3


def test_safety_filter_needs_a_task_with_constraints():
    from mbrax.algos.pets import SafetyConfig

    cfg = PETSConfig(**{**TINY.__dict__, "safety": SafetyConfig(filter="cbf")})
    with pytest.raises(ValueError, match="needs a pure-JAX task with constraints"):
        PETS(tasks.make("pendulum-swingup"), cfg)
    with pytest.raises(ValueError, match="gamma"):
        SafetyConfig(filter="cbf", gamma=0.0)
    with pytest.raises(ValueError, match="violation penalty"):
        PlannerConfig(violation_penalty=-1.0)
