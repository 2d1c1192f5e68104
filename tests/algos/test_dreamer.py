"""Dreamer: the lambda-returns, the two-hot critic, imagination, the loop and its CLI."""

import json
import math

import equinox as eqx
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


def _fixed_actor(mu: float, raw_std: float):
    return lambda s: jnp.array([mu, raw_std], jnp.float32)


@pytest.mark.parametrize("mu,raw_std", [(0.0, -1.0), (1.5, 0.0), (4.0, 0.5)])
def test_squashed_entropy_is_the_actions_entropy(mu, raw_std):
    # the differential entropy of a = tanh(u), u ~ N(mu, std^2), integrated on a grid of u
    # (p(a) da = N(u) du, log p(a) = log N(u) - log(1 - tanh(u)^2))
    low, high = jnp.array([-1.0]), jnp.array([1.0])
    std = float(jax.nn.softplus(raw_std)) + beh.MIN_STD
    u = np.linspace(mu - 10 * std, mu + 10 * std, 200_001)
    pu = np.exp(-0.5 * ((u - mu) / std) ** 2) / (std * np.sqrt(2 * np.pi))
    log_pa = np.log(pu) - 2 * (np.log(2) - np.abs(u) - np.log1p(np.exp(-2 * np.abs(u))))
    want = -np.sum(pu * log_pa) * (u[1] - u[0])
    keys = jax.random.split(jax.random.PRNGKey(0), 20_000)
    draw = jax.vmap(lambda k: beh.draw(_fixed_actor(mu, raw_std), None, k, low, high,
                                       squashed=True)[1])  # fmt: skip
    got = float(jnp.mean(draw(keys)))
    # Monte-Carlo error: the draws' log-Jacobian spreads by ~2 std, over sqrt(20000) draws
    assert got == pytest.approx(want, abs=max(0.02, 6 * 2 * std / np.sqrt(20_000)))
    gauss = float(beh.draw(_fixed_actor(mu, raw_std), None, keys[0], low, high)[1])
    assert gauss == pytest.approx(np.log(std) + 0.5 * np.log(2 * np.pi * np.e), rel=1e-5)


def test_the_squashed_entropy_pulls_a_saturated_actor_back():
    # the pre-tanh Gaussian's entropy does not see the tanh saturate (no gradient in mu); the
    # action's falls as mu grows, so its bonus pushes a saturated mean back towards 0
    low, high = jnp.array([-1.0]), jnp.array([1.0])
    keys = jax.random.split(jax.random.PRNGKey(1), 256)

    def ent(mu, squashed):
        f = lambda k: beh.draw(_fixed_actor(mu, 0.0), None, k, low, high, squashed=squashed)[1]
        return jnp.mean(jax.vmap(f)(keys))

    grad = jax.jit(jax.grad(ent), static_argnums=1)
    assert float(grad(6.0, False)) == 0.0
    g = float(grad(6.0, True))
    assert g == pytest.approx(-2.0, abs=0.05)  # d/du log(1 - tanh(u)^2) -> -2 sign(u)
    assert float(grad(-6.0, True)) == pytest.approx(2.0, abs=0.05)


def test_reinforce_carries_the_actors_gradient_through_the_log_probabilities_only(run):
    agent = run[0]
    wm, b = agent.state.wm, agent.state.behaviour
    s0 = jnp.zeros(agent.rssm.state_size)
    key, low, high = jax.random.PRNGKey(0), agent.low, agent.high
    roll = lambda actor, rf: beh.imagine_with(wm, actor, s0, 5, key, low, high, reinforce=rf,
                                              with_log_prob=True)  # fmt: skip
    norm = lambda g: max(float(jnp.abs(x).max()) for x in jax.tree.leaves(g))

    @jax.jit  # the three gradients and both rolls in one program
    def grads_and_states(actor):
        return (jax.grad(lambda a: jnp.sum(roll(a, True)[2]))(actor),
                jax.grad(lambda a: jnp.sum(roll(a, False)[2]))(actor),
                jax.grad(lambda a: jnp.sum(roll(a, True)[4]))(actor),
                roll(actor, True)[0], roll(actor, False)[0])  # fmt: skip

    reward_rf, reward_path, logp_rf, states_rf, states_path = grads_and_states(b.actor)
    assert norm(reward_rf) == 0.0
    assert norm(reward_path) > 0.0
    assert norm(logp_rf) > 0.0
    # the same draws either way
    np.testing.assert_allclose(states_rf, states_path, atol=1e-6)


def test_the_sigmoid_std_stays_in_its_bounds():
    for raw in (-50.0, 0.0, 50.0):
        _, std = beh.dist(_fixed_actor(0.0, raw), None, "sigmoid")
        assert beh.MIN_STD - 1e-6 <= float(std[0]) <= beh.MAX_STD + 1e-6


def test_the_squashed_update_rewards_the_actions_entropy(run):
    # an actor whose mean sits at 6 (tanh(6) = 0.99999: every draw at the bound) is as random
    # as one at 0 for the pre-tanh Gaussian's entropy; the squashed bonus is the action's, lower
    # by E[-log(1 - tanh(u)^2)] ~ 2 (6 - log 2) ~ 10.6 nats
    agent = run[0]
    cfg = agent.cfg
    b = agent.state.behaviour
    last = b.actor.layers[-1]
    saturated = eqx.tree_at(lambda m: (m.layers[-1].weight, m.layers[-1].bias), b.actor,
                            (jnp.zeros_like(last.weight), jnp.array([6.0, 0.0])))  # fmt: skip
    starts = jnp.zeros((4, agent.rssm.state_size))
    gauss = float(np.log(jax.nn.softplus(0.0) + beh.MIN_STD) + 0.5 * np.log(2 * np.pi * np.e))
    for squashed in (False, True):
        update = beh.make_update(
            horizon=cfg.horizon, gamma=cfg.gamma, lam=cfg.lam, entropy=cfg.entropy,
            critic_kind=cfg.critic, return_norm=cfg.return_norm, slow_rate=cfg.slow_rate,
            actor_tx=agent.actor_tx, critic_tx=agent.critic_tx, low=agent.low, high=agent.high,
            squashed=squashed,
        )  # fmt: skip
        _, m = update(b._replace(actor=saturated), agent.state.wm, starts, jnp.ones(4),
                      jax.random.PRNGKey(0))  # fmt: skip
        if squashed:
            assert float(m["entropy"]) < gauss - 8.0
        else:
            assert float(m["entropy"]) == pytest.approx(gauss, rel=1e-4)
