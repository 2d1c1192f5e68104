"""PlaNet: action repeat on a task, the loop on a tiny world model, its CLI and resume."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import count_compiles, metrics_rows
from mbrax import tasks
from mbrax.algos.planet import PlaNet, PlaNetConfig
from mbrax.cli import main
from mbrax.models.latent import decode, filter_step, imagine, initial_state
from mbrax.planners.config import PlannerConfig
from mbrax.runs.world_diagnose import episode_steps, open_loop
from mbrax.tasks.repeat import action_repeat


def test_action_repeat_is_k_inner_steps_with_their_rewards_summed():
    inner = tasks.make("cartpole-swingup")
    task = action_repeat(inner, 3)
    assert task.spec.episode_len == math.ceil(inner.spec.episode_len / 3)
    assert task.spec.dt == pytest.approx(3 * inner.spec.dt)
    state, _ = task.reset(jax.random.PRNGKey(0))
    a = jnp.array([0.7])
    st, obs, r, done = jax.jit(task.step)(state, a)
    ref, total = state, 0.0
    inner_step = jax.jit(inner.step)
    for _ in range(3):
        ref, ref_obs, ri, _ = inner_step(ref, a)
        total += float(ri)
    np.testing.assert_allclose(st.x, ref.x, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(obs, ref_obs, rtol=1e-5, atol=1e-6)
    assert float(r) == pytest.approx(total, rel=1e-5) and not bool(done)
    assert int(st.t) == 1  # the counter counts repeated steps: the time limit stays in place
    np.testing.assert_allclose(jax.jit(task.dynamics)(state.x, a), ref.x, rtol=1e-5, atol=1e-6)
    assert action_repeat(inner, 1) is inner
    with pytest.raises(ValueError, match="positive integer"):
        action_repeat(inner, 0)


def test_an_impulse_lands_in_the_repeated_step_that_holds_its_control_step():
    from mbrax.tasks.disturbances import Disturbance, disturbed

    kick = Disturbance("impulse", "dynamics", 1.0, 6, (3,))  # at control step 6
    plain = action_repeat(tasks.make("cartpole-swingup"), 4)
    kicked = action_repeat(disturbed(tasks.make("cartpole-swingup"), kick), 4)
    a = jnp.array([0.0])
    s0, _ = plain.reset(jax.random.PRNGKey(0))
    xs = []
    for task in (plain, kicked):
        step, st = jax.jit(task.step), s0
        xs.append([np.asarray((st := step(st, a)[0]).x) for _ in range(3)])
    np.testing.assert_array_equal(xs[0][0], xs[1][0])  # control steps 0-3: before the kick
    assert np.abs(xs[0][1] - xs[1][1]).max() > 0.1  # steps 4-7 hold step 6


def test_after_a_termination_the_repeated_step_stops_where_it_ended():
    inner = tasks.make("cartpole-track-terminal")
    state, _ = inner.reset(jax.random.PRNGKey(0))
    a = jnp.array([1.0])
    inner_step = jax.jit(inner.step)
    n, st = 0, state  # inner steps of full push until the cart leaves the track
    while True:
        st, _, _, done = inner_step(st, a)
        n += 1
        if bool(done):
            break
        assert n < inner.spec.episode_len
    k = n + 2  # the termination falls inside one repeated step, two steps before its end
    st_k, _, r_k, done_k = jax.jit(action_repeat(inner, k).step)(state, a)
    assert bool(done_k)
    np.testing.assert_allclose(st_k.x, st.x, rtol=1e-5, atol=1e-6)  # not stepped past it
    ref, total = state, 0.0
    for _ in range(n):
        ref, _, ri, _ = inner_step(ref, a)
        total += float(ri)
    assert float(r_k) == pytest.approx(total, rel=1e-5, abs=1e-6)


# the CLI tests' sizes (CLI below): the fixture's programs are then those of the resumed CLI
# run, compiled once for both through the suite's compilation cache
TINY = PlaNetConfig(
    deter=8, stoch=2, hidden=8, episodes=3, seed_episodes=1, train_steps=1, batch=2,
    length=4, action_repeat=8,
    planner=PlannerConfig(name="cem", horizon=2, population=4, elites=2, iterations=1,
                          momentum=0.0, execute="mean"),
)  # fmt: skip


@pytest.fixture(scope="module")
def run():
    agent = PlaNet(tasks.make("cartpole-swingup"), TINY, seed=0)
    rows = []
    for _ in range(2):
        agent.state, row = agent.iterate(agent.state)
        rows.append(row)
    with count_compiles() as compiled:
        agent.state, row = agent.iterate(agent.state)
    rows.append(row)
    return agent, rows, compiled


def test_the_loop_stores_whole_episodes_and_trains_after_the_seed_ones(run):
    agent, rows, _ = run
    assert agent.spec.episode_len == 25  # 200 control steps, action repeat 8
    assert [r["env_steps"] for r in rows] == [200, 400, 600]
    assert int(agent.state.buffer.size) == 3 * 26  # T + 1 steps an episode
    assert int(agent.state.updates) == 2 * TINY.train_steps
    assert math.isnan(rows[0]["nelbo"]) and math.isnan(rows[0]["plan_ms"])
    for r in rows[1:]:
        assert np.isfinite([r["nelbo"], r["recon"], r["kl"], r["predicted_return"]]).all()
        assert r["kl"] >= 0.0
    first = agent.state.buffer.steps
    assert bool(first.is_first[0]) and bool(first.is_first[26]) and bool(first.is_first[52])
    np.testing.assert_array_equal(np.asarray(first.action[0]), 0.0)  # o_0 has no action


def test_a_new_world_model_compiles_nothing(run):
    _, _, compiled = run
    assert compiled == []


def test_planned_actions_stay_within_the_bounds_with_the_exploration_noise(run):
    agent, _, _ = run
    acts = np.asarray(agent.state.buffer.steps.action[27:52])  # a planning episode's
    assert np.all(acts >= -1.0) and np.all(acts <= 1.0)
    assert np.unique(np.round(acts, 6)).size > 5  # planned and noisy, not one constant


def test_the_open_loop_prediction_filters_as_the_agent_does_then_imagines(run):
    agent = run[0]
    wm = agent.state.wm
    ep = episode_steps(agent.state.buffer.steps, np.arange(26, 52))  # the 2nd episode, whole
    ol = open_loop(wm, ep.obs, ep.action, ep.reward, 4, 7)
    s = initial_state(wm.cfg)
    for t in range(4):  # the agent's filter, step by step
        s = filter_step(wm, s, jnp.asarray(ep.action[t]), jnp.asarray(ep.obs[t]), t == 0)
    imag = imagine(wm, s, jnp.asarray(ep.action[4:11]))
    want = np.asarray(jax.vmap(lambda z: decode(wm, z))(imag.states[1:]))
    np.testing.assert_allclose(ol.predicted, want, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(ol.predicted_reward, imag.reward, rtol=1e-4, atol=1e-5)
    rmse = np.sqrt(np.mean((want - ep.obs[4:11]) ** 2, axis=-1))
    np.testing.assert_allclose(ol.error, rmse, rtol=1e-4, atol=1e-6)
    np.testing.assert_array_equal(ol.real_reward, ep.reward[4:11])


def test_pixels_observe_frames_stored_as_uint8():
    agent = PlaNet(tasks.make("cartpole-swingup", obs="pixels"), TINY, seed=0)
    assert agent.pixels and agent.rssm.obs_shape == (64, 64, 3)
    assert agent.state.buffer.steps.obs.dtype == jnp.uint8
    with pytest.raises(ValueError, match="pure-JAX"):
        PlaNet(tasks.make_gym_task("Pendulum-v1"), TINY)


CLI = ["train", "planet", "--task", "cartpole-swingup", "--obs", "state", "--deter", "8",
       "--stoch", "2", "--hidden", "8", "--seed-episodes", "1", "--train-steps", "1",
       "--batch", "2", "--length", "4", "--action-repeat", "8", "--horizon", "2",
       "--planner.population", "4", "--planner.elites", "2", "--planner.iterations", "1",
       "--quiet"]  # fmt: skip


def test_cli_bad_input_is_one_line_and_status_2(tmp_path, capsys):
    assert main([*CLI, "--steps", "300", "--out", str(tmp_path / "a")]) == 2
    assert main([*CLI, "--steps", "200", "--out", str(tmp_path / "b")]) == 2
    assert main([*CLI, "--obs", "sonar", "--steps", "400", "--out", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and "multiple" in err[0] and "seed episodes" in err[1]
    assert "observation mode" in err[2]
    assert not any((tmp_path / n).exists() for n in "abc")


def test_cli_tiny_run_and_its_resume(tmp_path):
    out = tmp_path / "run"
    assert main([*CLI, "--steps", "400", "--out", str(out)]) == 0
    assert main(["train", "planet", "--resume", str(out), "--steps", "600", "--quiet"]) == 0
    rows = metrics_rows(out)
    assert [r["env_steps"] for r in rows] == ["200", "400", "600"]
    assert rows[0]["nelbo"] == "nan" and rows[2]["nelbo"] != "nan"
    assert [r["updates"] for r in rows] == ["0", "1", "2"]
    assert (out / "checkpoint.npz").exists()
    # the open-loop prediction of the last episode (action repeat 8: 26 steps of the model)
    assert main(["diagnose", str(out), "--context", "3", "--horizon", "20"]) == 0
    summary = json.loads((out / "diagnose" / "world_model.json").read_text())
    assert summary["horizon"] == 20 and summary["error_kind"] == "rmse"
    assert len(summary["error"]) == 20 and np.isfinite(summary["error"]).all()
    assert (out / "diagnose" / "open_loop_states.png").stat().st_size > 0
    assert main(["diagnose", str(out), "--context", "20", "--horizon", "20"]) == 2
