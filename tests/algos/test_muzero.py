"""MuZero: the tree search with a perfect model and value, the unrolled loss and its targets,
the CLI run and its resume."""

import dataclasses

import jax
import jax.numpy as jnp
import mctx
import numpy as np
import pytest

from conftest import metrics_rows
from mbrax import tasks
from mbrax.algos.muzero import MuZero, MuZeroConfig
from mbrax.algos.muzero_search import oracle_recurrent_fn, search
from mbrax.cli import main
from mbrax.tasks.base import make_task
from mbrax.types import TaskSpec

# A chain of 7 cells, actions left / stay / right. Arriving at an end cell pays its payoff and
# terminates; staying pays STAY every step. The payoffs are part of the state [cell, left,
# right], so two mirrored problems share one compiled search.
CELLS, GAMMA, STAY = 7, 0.9, 0.1


def chain_task():
    spec = TaskSpec("chain", 3, 1, (0.0,), (2.0,), 10, 1.0, num_actions=3)

    def dynamics(x, a):
        cell = jnp.clip(x[0] + jnp.round(a[0]) - 1.0, 0.0, CELLS - 1.0)
        return x.at[0].set(cell)

    def reward(obs, a, next_obs):
        c = next_obs[0]
        arrive = jnp.where(c == 0, next_obs[1], jnp.where(c == CELLS - 1, next_obs[2], 0.0))
        return jnp.where(jnp.round(a[0]) == 1, STAY, 0.0) + arrive

    def terminated(next_obs):
        return (next_obs[0] == 0) | (next_obs[0] == CELLS - 1)

    return make_task(spec=spec, dynamics=dynamics, observe=lambda x: x,
                     sample_initial=lambda k: jnp.array([3.0, 1.0, 3.0]), reward=reward,
                     terminated=terminated)  # fmt: skip


def chain_q(left: float, right: float) -> np.ndarray:
    """Q*[cell, action] of the chain by value iteration (numpy)."""
    v = np.zeros(CELLS)
    for _ in range(200):
        q = np.zeros((CELLS, 3))
        for c in range(1, CELLS - 1):
            for a in range(3):
                c2 = c + a - 1
                pay = left if c2 == 0 else right if c2 == CELLS - 1 else 0.0
                end = c2 in (0, CELLS - 1)
                q[c, a] = (STAY if a == 1 else 0.0) + pay + (0.0 if end else GAMMA * v[c2])
        v = q.max(axis=1)
    return q


@pytest.mark.parametrize("kind, simulations", [("gumbel", 8), ("puct", 64)])
def test_search_with_a_perfect_model_and_value_picks_the_optimal_action(kind, simulations):
    """From every inner cell of two mirrored chains, the search through the true transitions
    with V* at its leaves picks argmax Q*, the far end's payoff, although staying pays more now
    (the greedy action). Q*'s gap between the best and the second action is at least 0.09."""
    task = chain_task()
    problems = [(1.0, 3.0), (3.0, 1.0)]
    qs = {p: chain_q(*p) for p in problems}
    x = np.array([[c, *p] for p in problems for c in range(1, CELLS - 1)], np.float32)
    best = np.array([qs[p][c].argmax() for p in problems for c in range(1, CELLS - 1)])
    gaps = [np.diff(np.sort(qs[p][c]))[-1] for p in problems for c in range(1, CELLS - 1)]
    assert min(gaps) >= 0.09 and set(best) == {0, 2}
    v_table = jnp.asarray(np.stack([qs[p].max(axis=1) for p in problems]), jnp.float32)

    def v_star(x):  # V*(cell) of the state's problem (0 at the ends)
        return v_table[jnp.where(x[1] == 1.0, 0, 1), x[0].astype(jnp.int32)]

    def run(value_fn, max_depth):
        rec = oracle_recurrent_fn(task, GAMMA, value_fn=value_fn)
        root = mctx.RootFnOutput(prior_logits=jnp.zeros((len(x), 3)),
                                 value=jax.vmap(value_fn)(jnp.asarray(x)),
                                 embedding=(jnp.asarray(x), jnp.zeros(len(x), bool)))  # fmt: skip
        return search(kind, (), jax.random.PRNGKey(0), root, rec, simulations=simulations,
                      explore=0.0, max_depth=max_depth)[0]  # fmt: skip

    picks = jax.jit(lambda: run(v_star, None))()
    np.testing.assert_array_equal(np.asarray(picks), best)
    if kind == "gumbel":  # without the value a one-step search takes the greedy trap: stay
        greedy = jax.jit(lambda: run(lambda x: jnp.zeros(()), 1))()
        assert np.sum(np.asarray(greedy) == 1) >= 4


TINY = MuZeroConfig(episodes=3, action_repeat=1, latent=8, hidden=(32,), simulations=4,
                    unroll=3, td_steps=3, batch=16, updates=2, bootstrap="search")  # fmt: skip


@pytest.fixture(scope="module")
def tiny():
    task = tasks.make("cartpole-swingup-discrete", episode_len=20)
    mz = MuZero(task, TINY, seed=0)
    state, row = mz.iterate(mz.state)
    return mz, state, row


def test_episode_fills_the_replay_with_the_search_targets(tiny):
    mz, state, row = tiny
    rep = state.replay
    assert int(rep.count) == 1 and int(rep.length[0]) == 20 and not bool(rep.terminal[0])
    np.testing.assert_allclose(np.asarray(rep.policy[0]).sum(-1), 1.0, rtol=1e-5)
    assert set(np.unique(np.asarray(rep.action[0]))) <= set(range(5))
    assert row["env_steps"] == 20 and int(state.updates) == TINY.updates
    assert np.isfinite(row["loss"]) and np.isfinite(row["return"])


def test_value_targets_are_the_n_step_returns(tiny):
    """At step t the value target is sum_i g^i r_{t+i} + g^n v_{t+n} (the stored root value),
    and after the time limit the bootstrap is the networks' value of the last observation."""
    mz, state, _ = tiny
    rep, n, g, u = state.replay, TINY.td_steps, TINY.discount, float(state.unit)
    s = u * mz.value_scale  # the unit of values
    r, v = np.asarray(rep.reward[0], np.float64), np.asarray(rep.value[0], np.float64)
    assert u == pytest.approx(np.std(r), rel=1e-4)  # the reward unit: their std
    targets = jax.jit(mz.targets)
    _, z, v_mask, _, p_mask, r_target, r_mask = targets(state.nets, state.unit, rep, 0, 2)
    want = [sum(g**i * r[t + i] for i in range(n)) + g**n * v[t + n] for t in range(2, 6)]
    np.testing.assert_allclose(np.asarray(z) * s, want, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(r_target) * u, r[2:5], rtol=1e-5)
    assert bool(np.all(v_mask)) and bool(np.all(p_mask)) and bool(np.all(r_mask))
    _, z, v_mask, _, p_mask, _, r_mask = targets(state.nets, state.unit, rep, 0, 18)
    assert np.asarray(v_mask).tolist() == [True, True, False, False]
    assert np.asarray(r_mask).tolist() == [True, True, False]
    from mbrax.algos.muzero import prediction, represent

    v_end = float(prediction(state.nets, represent(state.nets, rep.obs[0, 20]))[1]) * s
    assert float(z[0]) * s == pytest.approx(r[18] + g * r[19] + g**2 * v_end, rel=1e-4, abs=1e-5)


def test_loss_falls_on_a_tiny_batch(tiny):
    """Adam on one fixed batch: the loss above its floor (the policy targets' entropy, which
    no network can go below) falls to under half."""
    mz, state, _ = tiny
    key, unit = jax.random.PRNGKey(3), state.unit
    tx = mz.tx

    @jax.jit
    def fit(nets):
        def one(carry, _):
            nets, opt = carry
            loss, grads = jax.value_and_grad(lambda n: mz.loss(n, unit, state.replay, key)[0])(nets)
            upd, opt = tx.update(grads, opt, nets)
            return (jax.tree.map(lambda p, u: p + u, nets, upd), opt), loss

        (nets, _), losses = jax.lax.scan(one, (nets, tx.init(nets)), None, length=150)
        return losses[0], mz.loss(nets, unit, state.replay, key)[0]

    floor = policy_entropy_floor(mz, state, key)
    first, last = (float(v) for v in fit(state.nets))
    assert first - floor > 0.0
    assert last - floor < 0.5 * (first - floor)


def policy_entropy_floor(mz, state, key):
    """The mean over the batch of sum_k mask_k H(pi_k) / (K + 1): the loss's lower bound."""
    cfg = mz.cfg
    rep = state.replay
    k_e, k_t = jax.random.split(key)
    e = jax.random.randint(k_e, (cfg.batch,), 0, 1)
    t = jnp.floor(jax.random.uniform(k_t, (cfg.batch,)) * rep.length[e]).astype(jnp.int32)
    # jitted: one compilation instead of one per eager primitive
    tg = jax.jit(jax.vmap(mz.targets, (None, None, None, 0, 0)))(state.nets, state.unit, rep, e, t)
    pi, mask = tg[3], tg[4]
    ent = -jnp.sum(pi * jnp.log(jnp.maximum(pi, 1e-30)), axis=-1)
    return float(jnp.mean(jnp.sum(ent * mask, axis=-1) / (cfg.unroll + 1)))


def test_muzero_refuses_a_continuous_task():
    with pytest.raises(ValueError, match="discrete-action task"):
        MuZero(tasks.make("cartpole-swingup"), TINY)


CLI = ["train", "muzero", "--simulations", "4", "--latent", "8", "--hidden", "32", "--unroll",
       "2", "--td-steps", "2", "--updates", "2", "--batch", "8", "--quiet"]  # fmt: skip


def test_cli_bad_input_is_one_line_and_status_2(tmp_path, capsys):
    assert main([*CLI, "--task", "cartpole-swingup", "--out", str(tmp_path / "a")]) == 2
    assert main([*CLI, "--steps", "300", "--out", str(tmp_path / "b")]) == 2
    assert main([*CLI, "--discount", "1.0", "--out", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and "discrete actions" in err[0] and "multiple" in err[1]
    assert "discount must be in (0, 1)" in err[2]
    assert not any((tmp_path / d).exists() for d in "abc")


def test_cli_two_episodes_and_their_resume(tmp_path):
    """The run's rows and files, and a resume's rows after them; without the evaluation after
    the last episode (the command's default), a third of the work here: the command's
    evaluation is test_cli_evaluation_on_a_gymnasium_task's."""
    out = tmp_path / "run"
    assert main([*CLI, "--steps", "400", "--eval-every", "0", "--out", str(out)]) == 0
    rows = metrics_rows(out)
    assert [r["env_steps"] for r in rows] == ["200", "400"]
    for name in ("config.json", "metrics.csv", "checkpoint.npz", "learning_curve.png"):
        assert (out / name).exists()
    assert main(["train", "muzero", "--resume", str(out), "--steps", "600", "--quiet"]) == 0
    rows = metrics_rows(out)
    assert [r["env_steps"] for r in rows] == ["200", "400", "600"]
    assert [r["updates"] for r in rows] == ["2", "4", "6"]


def test_config_checks():
    with pytest.raises(ValueError, match="unknown search"):
        dataclasses.replace(TINY, search="bfs")
    with pytest.raises(ValueError, match="td steps must be positive"):
        dataclasses.replace(TINY, td_steps=0)


def test_a_gymnasium_episode_is_the_environments_own_steps_with_the_actions_held():
    """On CartPole-v1 with each action held 2 steps: the replay's observations are what the
    environment gives when the stored actions are replayed twice each from the first one, the
    rewards are the sums over the held steps, and the env steps count the environment's."""
    import gymnasium

    from mbrax.tasks import make_gym_task

    task = make_gym_task("CartPole-v1")
    mz = MuZero(task, dataclasses.replace(TINY, action_repeat=2), seed=0)
    assert mz.spec.episode_len == 250
    state, row = mz.iterate(mz.state)
    rep = state.replay
    n = int(rep.length[0])
    assert 0 < n < 250 and bool(rep.terminal[0])  # an untrained search drops the pole
    env = gymnasium.make("CartPole-v1").unwrapped
    env.reset(seed=0)
    env.state = np.asarray(rep.obs[0, 0], np.float64)
    steps, obs = 0, [np.asarray(rep.obs[0, 0])]
    for t in range(n):
        reward, done = 0.0, False
        for _ in range(2):
            o, r, done, _, _ = env.step(int(rep.action[0, t]))
            reward, steps = reward + r, steps + 1
            if done:
                break
        obs.append(o)
        assert float(rep.reward[0, t]) == pytest.approx(reward)
        assert done == (t == n - 1)
    np.testing.assert_allclose(np.asarray(rep.obs[0, : n + 1]), np.stack(obs), rtol=1e-5,
                               atol=1e-6)  # fmt: skip
    assert row["env_steps"] == steps and int(state.env_steps) == steps
    np.testing.assert_allclose(np.asarray(rep.policy[0, :n]).sum(-1), 1.0, rtol=1e-5)
    assert np.isfinite(row["loss"])


def test_the_reward_unit_is_the_std_or_for_constant_rewards_their_scale():
    """Rewards of varied size: their standard deviation over the valid steps (padding and
    unstored episodes left out). CartPole's 1 a step: std 0 says nothing of the scale, the unit
    is their root mean square, 1 (it was the 1e-4 floor, which made the targets 10^4)."""
    from mbrax.algos.muzero_replay import replay_init, reward_unit

    rep = replay_init(3, 4, 2, 2)
    varied = jnp.asarray([[0.0, 2.0, 4.0, 99.0], [1.0, 3.0, 99.0, 99.0], [99.0] * 4])
    rep = rep._replace(reward=varied, length=jnp.asarray([3, 2, 4], jnp.int32),
                       count=jnp.asarray(2, jnp.int32))  # fmt: skip
    np.testing.assert_allclose(float(reward_unit(rep)), np.std([0.0, 2.0, 4.0, 1.0, 3.0]),
                               rtol=1e-6)  # fmt: skip
    ones = rep._replace(reward=jnp.where(varied == 99.0, 99.0, 1.0))
    np.testing.assert_allclose(float(reward_unit(ones)), 1.0, rtol=1e-6)
    np.testing.assert_allclose(float(reward_unit(rep._replace(reward=jnp.zeros((3, 4))))), 1e-4)


def _training(mz, state, rows):
    """What the training made: the rows' training columns, the replay, networks and key."""
    keys = ("episode", "env_steps", "return", "root_value", "loss", "updates", "unit")
    return ([[r[k] for k in keys] for r in rows],
            jax.tree.leaves((state.replay, state.nets, state.key)))  # fmt: skip


def test_evaluation_leaves_the_training_unchanged_and_reports_its_returns(tiny):
    """Three episodes evaluated after each (eval every 20 env steps, the episode's length): the
    training's rows, replay, networks and key are those of a run without evaluation (the
    fixture's, on to 3 episodes); each row has the mean and std of 3 evaluation returns, finite;
    and with the search's noise off the evaluation's returns are the greedy search's (with it on
    they differ on the same keys)."""
    plain, state, row = tiny
    assert plain.cfg.eval_every == 0
    rows = [row]
    for _ in range(2):
        state, row = plain.iterate(state)
        rows.append(row)
    runs = {0: (plain, state, rows)}
    mz = MuZero(plain.task, dataclasses.replace(TINY, eval_every=20, eval_episodes=3), seed=0)
    state, rows = mz.state, []
    for _ in range(3):
        state, row = mz.iterate(state)
        rows.append(row)
    runs[20] = (mz, state, rows)
    (rows0, leaves0), (rows1, leaves1) = (_training(*runs[e]) for e in (0, 20))
    assert rows0 == rows1
    for a, b in zip(leaves0, leaves1, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert "eval_return" not in runs[0][2][0]
    mz, state, rows = runs[20]
    assert all(np.isfinite(r["eval_return"]) and np.isfinite(r["eval_return_std"]) for r in rows)
    greedy = mz.evaluate(state, mz.eval_key, 3)
    assert rows[-1]["eval_return"] == pytest.approx(np.mean(greedy), rel=1e-6)
    assert rows[-1]["eval_return_std"] == pytest.approx(np.std(greedy), rel=1e-5, abs=1e-7)
    noisy = mz.evaluate(state, mz.eval_key, 3, explore=1.0)
    assert not np.allclose(noisy, greedy)


def test_a_greedy_evaluation_from_one_start_state_is_one_return():
    """The chain starts in one cell: without the Gumbel noise every evaluation episode is the
    same search from the same states, one return whatever the key (whatever the networks too:
    the episode is a warm-up one, so no updates follow it and the training is not compiled)."""
    cfg = dataclasses.replace(TINY, eval_every=10, eval_episodes=4, warmup_episodes=2)
    mz = MuZero(chain_task(), cfg, seed=0)
    state, row = mz.iterate(mz.state)
    rets = mz.evaluate(state, jax.random.PRNGKey(7), 4)
    assert rets.shape == (4,) and np.all(rets == rets[0]) and row["eval_return_std"] == 0.0


def test_evaluation_config_checks():
    with pytest.raises(ValueError, match="eval episodes must be positive, got 0"):
        dataclasses.replace(TINY, eval_episodes=0)
    with pytest.raises(ValueError, match="eval every must be >= 0"):
        dataclasses.replace(TINY, eval_every=-5)


def test_cli_evaluation_on_a_gymnasium_task(tmp_path, capsys):
    """CartPole-v1, 2 episodes evaluated after each on an environment of their own: the
    training columns are those of a run without evaluation, the evaluation's are finite; a bad
    --eval-episodes, and a task with continuous actions, are one line and status 2."""
    keys = ("episode", "env_steps", "return", "loss", "updates")
    runs = {}
    for every in ("0", "1"):
        out = tmp_path / f"every{every}"
        argv = [*CLI, "--task", "CartPole-v1", "--steps", "1000", "--eval-every", every,
                "--eval-episodes", "2", "--out", str(out)]  # fmt: skip
        assert main(argv) == 0
        runs[every] = metrics_rows(out)
    rows = runs["0"]
    assert len(rows) == 2 and 0 < int(rows[0]["env_steps"]) < int(rows[1]["env_steps"]) <= 1000
    assert [[r[k] for k in keys] for r in runs["0"]] == [[r[k] for k in keys] for r in runs["1"]]
    assert "eval_return" not in runs["0"][0]
    for r in runs["1"]:
        assert np.isfinite(float(r["eval_return"])) and np.isfinite(float(r["eval_return_std"]))
        assert float(r["eval_return"]) >= 1.0
    capsys.readouterr()
    for bad in ("0", "-3"):
        argv = [*CLI, "--eval-episodes", bad, "--out", str(tmp_path / f"bad{bad}")]
        assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all("eval episodes must be positive" in e for e in err)
    assert not (tmp_path / "bad0").exists()
    assert main([*CLI, "--task", "Pendulum-v1", "--out", str(tmp_path / "p")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "discrete actions" in err[0] and not (tmp_path / "p").exists()
