"""Dreamer: the lambda-returns, the two-hot critic, imagination, the loop and its CLI."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import count_compiles, metrics_rows
from mbrax import tasks
from mbrax.algos.dreamer import Dreamer, DreamerConfig
from mbrax.cli import main
from mbrax.models.latent.networks import symlog
from mbrax.policies import dreamer as beh


def test_lambda_returns_are_the_recursion_and_its_two_ends():
    r = jnp.array([1.0, 2.0, 3.0])
    c = jnp.array([1.0, 0.5, 1.0])
    v = jnp.array([10.0, 20.0, 30.0, 40.0])
    g, lam = 0.9, 0.7
    want = np.zeros(3)
    nxt = 40.0
    for t in (2, 1, 0):  # R_t = r_t + g c_t ((1 - lam) v_(t+1) + lam R_(t+1)), R_H = v_H
        nxt = float(r[t] + g * c[t] * ((1 - lam) * v[t + 1] + lam * nxt))
        want[t] = nxt
    np.testing.assert_allclose(beh.lambda_returns(r, c, v, g, lam), want, rtol=1e-6)
    td = r + g * c * v[1:]  # lambda = 0: one-step targets
    np.testing.assert_allclose(beh.lambda_returns(r, c, v, g, 0.0), td, rtol=1e-6)
    mc = [1 + 0.9 * (2 + 0.45 * (3 + 0.9 * 40)), 2 + 0.45 * (3 + 0.9 * 40), 3 + 0.9 * 40]
    np.testing.assert_allclose(beh.lambda_returns(r, c, v, g, 1.0), mc, rtol=1e-6)


@pytest.mark.parametrize("y", [-300.0, -1.3, 0.0, 0.27, 7.0, 1e4])
def test_two_hot_weights_average_to_the_symlog_of_the_target(y):
    w = beh.twohot(jnp.float32(y))
    bins = np.linspace(-20.0, 20.0, beh.BINS)
    assert float(jnp.sum(w)) == pytest.approx(1.0, abs=1e-6)
    assert int(jnp.sum(w > 0)) <= 2 and float(jnp.min(w)) >= 0.0
    assert float(jnp.dot(w, bins)) == pytest.approx(float(symlog(jnp.float32(y))), abs=1e-4)
    # a critic whose softmax is the two-hot reads the target back
    logits = jnp.log(jnp.maximum(w, 1e-30))
    critic = lambda s: logits
    got = float(beh.value(critic, None, "twohot"))
    assert got == pytest.approx(y, rel=1e-3, abs=1e-3)


TINY = DreamerConfig(deter=8, stoch=2, hidden=8, horizon=3, episodes=3, seed_episodes=1,
                     train_steps=1, batch=2, length=4, action_repeat=8)  # fmt: skip


@pytest.fixture(scope="module")
def run():
    agent = Dreamer(tasks.make("cartpole-swingup"), TINY, seed=0)
    rows = []
    for _ in range(2):
        agent.state, row = agent.iterate(agent.state)
        rows.append(row)
    with count_compiles() as compiled:
        agent.state, row = agent.iterate(agent.state)
    rows.append(row)
    return agent, rows, compiled


def test_imagination_has_the_stated_shapes_and_the_actor_learns_through_the_dynamics(run):
    agent = run[0]
    wm, b = agent.state.wm, agent.state.behaviour
    s0 = jnp.zeros(agent.rssm.state_size)
    roll = jax.jit(lambda wm, actor: beh.imagine_with(wm, actor, s0, 5, jax.random.PRNGKey(0),
                                                      agent.low, agent.high))  # fmt: skip
    states, ent, reward, cont = roll(wm, b.actor)
    assert states.shape == (6, agent.rssm.state_size) and reward.shape == cont.shape == (5,)
    assert ent.shape == (5,) and bool(jnp.all((cont > 0) & (cont < 1)))

    grads = jax.jit(jax.grad(lambda actor: jnp.sum(roll(wm, actor)[2])))(b.actor)
    norms = [float(jnp.abs(g).max()) for g in jax.tree.leaves(grads)]
    assert np.isfinite(norms).all() and max(norms) > 0.0  # the reward's gradient reaches it


def test_the_loop_trains_after_the_seed_episodes_and_compiles_once(run):
    agent, rows, compiled = run
    assert [r["env_steps"] for r in rows] == [200, 400, 600]
    assert int(agent.state.buffer.size) == 3 * 26 and int(agent.state.updates) == 2
    assert math.isnan(rows[0]["actor_loss"])
    for r in rows[1:]:
        keys = ("nelbo", "actor_loss", "critic_loss", "imag_return", "entropy")
        assert np.isfinite([r[k] for k in keys]).all()
    acts = np.asarray(agent.state.buffer.steps.action[27:52])  # the actor's episode
    assert np.all(np.abs(acts) <= 1.0) and np.unique(np.round(acts, 6)).size > 5
    assert compiled == []


CLI = ["train", "dreamer", "--task", "cartpole-swingup", "--obs", "state", "--deter", "8",
       "--stoch", "2", "--hidden", "8", "--horizon", "3", "--seed-episodes", "1",
       "--train-steps", "1", "--batch", "2", "--length", "4", "--action-repeat", "8",
       "--quiet"]  # fmt: skip


def test_cli_run_its_diagnosis_its_evaluation_and_bad_input(tmp_path, capsys):
    out = tmp_path / "run"
    assert main([*CLI, "--steps", "600", "--out", str(out)]) == 0
    rows = metrics_rows(out)
    assert [r["env_steps"] for r in rows] == ["200", "400", "600"]
    assert main(["diagnose", str(out), "--context", "3", "--horizon", "10"]) == 0
    summary = json.loads((out / "diagnose" / "world_model.json").read_text())
    assert len(summary["error"]) == 10 and np.isfinite(summary["error"]).all()
    assert main(["eval", str(out), "--episodes", "2", "--video"]) == 0  # the actor's mode
    ev = json.loads((out / "eval.json").read_text())
    assert len(ev["returns"]) == 2 and np.isfinite(ev["returns"]).all()
    assert (out / "eval.gif").stat().st_size > 0
    capsys.readouterr()
    assert main([*CLI, "--gamma", "1.5", "--steps", "600", "--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "gamma" in err[0] and not (tmp_path / "a").exists()
