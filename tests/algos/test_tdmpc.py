"""The TD-MPC2-style agent: SimNorm, the consistency loss, the planned return's terminal value,
the policy's trajectories in MPPI's population, no recompiles, the CLI run and its resume."""

import dataclasses
import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import assert_same_rows, count_compiles, metrics_rows
from mbrax import tasks
from mbrax.algos.tdmpc import PAPER, TDMPC, TDMPCConfig, simnorm
from mbrax.cli import main
from mbrax.cli.tdmpc import parse_args
from mbrax.runs.rundir import rewrite_metrics, to_jsonable
from mbrax.types import Transition

# The CLI's flags below build this config (but its episodes), so the run directories' programs
# are the fixture's, found in the persistent compilation cache.
TINY = TDMPCConfig(episodes=3, action_repeat=2, latent=16, hidden=32, enc_hidden=32, num_q=2,
                   samples=8, policy_trajs=4, elites=4, iterations=2, batch=8,
                   seed_steps=200)  # fmt: skip
CLI = ["train", "tdmpc", "--latent", "16", "--hidden", "32", "--enc-hidden", "32", "--num-q", "2",
       "--samples", "8", "--policy-trajs", "4", "--elites", "4", "--iterations", "2", "--batch",
       "8", "--seed-steps", "200", "--action-repeat", "2", "--quiet"]  # fmt: skip

# Only the policy's trajectories in the population (the plan tests).
POLICY_ONLY = dataclasses.replace(TINY, action_repeat=1, samples=0, elites=2, seed_steps=20)


@pytest.fixture(scope="module")
def tiny():
    """Two episodes: one of random actions, then the first updates and a planning episode."""
    agent = TDMPC(tasks.make("cartpole-swingup"), TINY, seed=0)
    state, rows = agent.state, []
    for _ in range(2):
        state, row = agent.iterate(state)
        rows.append(row)
    return agent, state, rows


@pytest.fixture(scope="module")
def third(tiny):
    """The third episode after ``tiny``'s two, and the XLA compilations it made."""
    agent, state, _ = tiny
    with count_compiles() as compiled:
        state3, row = agent.iterate(state)
    return state3, row, compiled


@pytest.fixture(scope="module")
def policy_only():
    return TDMPC(tasks.make("cartpole-swingup", episode_len=20), POLICY_ONLY, seed=1)


def deterministic(agent: TDMPC, pi):
    """``pi`` with its log std at the floor (std e^-10): its draws are its mode tanh(mu)."""
    out = pi.out
    a = agent.A
    w = out.weight.at[a:].set(0.0)
    b = out.bias.at[a:].set(-100.0)
    return eqx.tree_at(lambda p: (p.out.weight, p.out.bias), pi, (w, b))


@jax.jit
def perturbed(world, key):
    """Every leaf of ``world`` moved by 0.5 N(0, 1) (the zero-initialised reward and Q heads
    then predict values away from 0)."""
    leaves, tree = jax.tree.flatten(world)
    keys = jax.random.split(key, len(leaves))
    moved = [x + 0.5 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys, strict=True)]
    return jax.tree.unflatten(tree, moved)


def test_simnorm_rows_sum_to_one_per_group(tiny):
    x = 3.0 * jax.random.normal(jax.random.PRNGKey(0), (4, 24))
    y = np.asarray(simnorm(x, 8)).reshape(4, 3, 8)
    np.testing.assert_allclose(y.sum(-1), 1.0, rtol=1e-6)
    assert (y > 0).all()
    agent, state, _ = tiny
    obs = jax.random.normal(jax.random.PRNGKey(1), (5, agent.spec.obs_dim))
    z = np.asarray(agent.encode(state.world, obs)).reshape(5, -1, TINY.simnorm)
    np.testing.assert_allclose(z.sum(-1), 1.0, rtol=1e-5)


def test_consistency_loss_is_zero_for_dynamics_equal_to_the_next_latent(policy_only):
    """The encoder and the dynamics built to output the same latent (their last LayerNorm's
    scale 0 and the same offset, so ``d(h(s_t), a_t) = h(s_(t+1))`` on any data): the
    consistency loss is 0; with another offset for the dynamics, or as initialised, it is
    positive."""
    agent = policy_only
    st = agent.state
    H, B, D, A = TINY.horizon, 4, agent.spec.obs_dim, agent.A
    ks = jax.random.split(jax.random.PRNGKey(2), 5)
    batch = Transition(obs=jax.random.normal(ks[0], (B, H, D)),
                       action=jax.random.uniform(ks[1], (B, H, A), minval=-1, maxval=1),
                       reward=jax.random.uniform(ks[2], (B, H)),
                       next_obs=jax.random.normal(ks[3], (B, H, D)),
                       terminated=jnp.zeros((B, H), bool), truncated=jnp.zeros((B, H), bool),
                       episode=jnp.zeros((B, H), jnp.int32))  # fmt: skip
    consistency = jax.jit(lambda w: agent.world_loss(w, st.pi, st.target_qs, batch, ks[4])[1][1])
    offset = jax.random.normal(jax.random.PRNGKey(3), (TINY.latent,))

    def with_offsets(enc_b, dyn_b):
        zero = jnp.zeros(TINY.latent)
        return eqx.tree_at(lambda w: (w.encoder.out_norm[0].weight, w.encoder.out_norm[0].bias,
                                      w.dynamics.out_norm[0].weight, w.dynamics.out_norm[0].bias),
                           st.world, (zero, enc_b, zero, dyn_b))  # fmt: skip

    assert float(consistency(with_offsets(offset, offset))) == pytest.approx(0.0, abs=1e-12)
    assert float(consistency(with_offsets(offset, -offset))) > 1e-4
    assert float(consistency(st.world)) > 1e-6


def test_planned_return_adds_the_terminal_q_once_discounted(policy_only):
    """``trajectory_value`` against a sum by hand: the predicted rewards discounted by
    ``gamma^t``, plus ``gamma^H`` times the mean of the (two) Q functions at ``(z_H,
    pi(z_H))``; the terminal term is far above the tolerance, so leaving it out, adding it
    twice or discounting it by another power would fail."""
    agent = policy_only
    world = perturbed(agent.state.world, jax.random.PRNGKey(4))
    pi = deterministic(agent, agent.state.pi)
    H, g = TINY.horizon, agent.gamma
    obs = jax.random.normal(jax.random.PRNGKey(5), (agent.spec.obs_dim,))
    acts = jax.random.uniform(jax.random.PRNGKey(6), (5, H, agent.A), minval=-1, maxval=1)

    @jax.jit
    def by_hand(world, pi):
        z = agent.encode(world, obs)
        got = agent.trajectory_value(world, pi, z, acts, jax.random.PRNGKey(7))
        zz, rewards = jnp.broadcast_to(z, (5, z.shape[0])), []
        for t in range(H):  # unrolled: the rewards one step at a time
            rewards.append(agent.reward(world, zz, acts[:, t]))
            zz = agent.next(world, zz, acts[:, t])
        a_h = jnp.tanh(agent.pi_dist(pi, zz)[0])
        q = jnp.mean(agent.bins.value(agent.q_logits(world.qs, zz, a_h)), axis=0)
        return got, jnp.stack(rewards), q

    got, rewards, q = (np.asarray(x, np.float64) for x in by_hand(world, pi))
    want = sum(g**t * rewards[t] for t in range(H)) + g**H * q
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
    assert np.min(np.abs(g**H * q)) > 1e-2


def test_with_only_the_policys_trajectories_the_plan_is_the_policys_rollout(policy_only):
    """No sampled sequences and a deterministic policy: every candidate, so every elite and
    the executed sequence, is the policy's rollout through the latent dynamics, and without
    exploration the action is its first step."""
    agent = policy_only
    world = perturbed(agent.state.world, jax.random.PRNGKey(8))
    pi = deterministic(agent, agent.state.pi)
    obs = jax.random.normal(jax.random.PRNGKey(9), (agent.spec.obs_dim,))
    warm = jnp.full((TINY.horizon, agent.A), 0.7)

    @jax.jit
    def plan_and_rollout(world, pi):
        a, _, info = agent.plan(world, pi, jax.random.PRNGKey(10), obs, warm, 0.0)
        z, want = agent.encode(world, obs), []
        for _ in range(TINY.horizon):
            want.append(jnp.tanh(agent.pi_dist(pi, z)[0]))
            z = agent.next(world, z, want[-1])
        return a, info["plan"], jnp.stack(want)

    a, plan, want = (np.asarray(x) for x in plan_and_rollout(world, pi))
    np.testing.assert_allclose(plan, want, atol=1e-3)
    np.testing.assert_allclose(a, want[0], atol=1e-3)


def test_episodes_updates_and_no_recompile(tiny, third):
    """The first episode is random, the second follows seed_steps / action_repeat updates (100
    agent steps an episode); a third episode (its updates and its planning) compiles
    nothing."""
    agent, state, rows = tiny
    state3, row, compiled = third
    assert [r["env_steps"] for r in rows] == [200, 400]
    assert [r["updates"] for r in rows] == [0, 100]
    assert np.isnan(rows[0]["loss"]) and np.isnan(rows[0]["plan_ms"])
    assert all(np.isfinite(rows[1][k]) for k in ("loss", "consistency", "value_loss", "plan_ms"))
    assert int(state.buffer.size) == 200
    assert compiled == []
    assert row["updates"] == 200 and row["env_steps"] == 600
    changed = jax.tree.map(lambda a, b: bool(jnp.any(a != b)), state.world, state3.world)
    assert any(jax.tree.leaves(changed))


def test_cli_bad_input_is_one_line_and_status_2(tmp_path, capsys):
    assert main([*CLI, "--task", "cartpole-swingup-discrete", "--out", str(tmp_path / "a")]) == 2
    assert main([*CLI, "--steps", "300", "--out", str(tmp_path / "b")]) == 2
    assert main([*CLI, "--latent", "20", "--out", str(tmp_path / "c")]) == 2
    assert main([*CLI, "--elites", "13", "--out", str(tmp_path / "d")]) == 2
    assert main([*CLI, "--steps", "200", "--out", str(tmp_path / "e")]) == 2
    assert main([*CLI, "--preset", "gpu", "--out", str(tmp_path / "f")]) == 2
    assert main([*CLI, "--action-repeat", "3", "--out", str(tmp_path / "g")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 7
    assert "continuous actions" in err[0] and "multiple" in err[1]
    assert "multiple of simnorm" in err[2] and "elites" in err[3] and "seed_steps" in err[4]
    assert "unknown preset 'gpu'" in err[5] and "does not divide the episode's 200" in err[6]
    assert not any((tmp_path / d).exists() for d in "abcdefg")


def test_paper_preset_under_the_flags():
    args = parse_args(["--preset", "paper", "--samples", "64"])
    assert args.tdmpc == dataclasses.replace(PAPER, samples=64)
    assert parse_args(["--latent", "32"]).tdmpc == dataclasses.replace(TDMPCConfig(), latent=32)


def test_cli_run_and_its_resume_give_the_uninterrupted_run(tiny, third, tmp_path):
    """A CLI run of 400 steps resumed to 600 gives the rows of the uninterrupted run: the
    fixture's three episodes, of the config and seed the CLI builds (checked in config.json),
    written as the CLI writes them."""
    out, whole = tmp_path / "run", tmp_path / "whole"
    assert main([*CLI, "--steps", "400", "--out", str(out)]) == 0
    for name in ("config.json", "metrics.csv", "checkpoint.npz", "learning_curve.png"):
        assert (out / name).exists()
    assert [r["env_steps"] for r in metrics_rows(out)] == ["200", "400"]
    assert main(["train", "tdmpc", "--resume", str(out), "--steps", "600", "--quiet"]) == 0
    rows = metrics_rows(out)
    assert [r["env_steps"] for r in rows] == ["200", "400", "600"]
    assert [r["updates"] for r in rows] == ["0", "100", "200"]
    assert all(float(r["wall_s"]) > 0 for r in rows)
    stored = json.loads((out / "config.json").read_text())
    assert stored["tdmpc"] == to_jsonable(TINY) and stored["seed"] == 0
    assert stored["task"] == "cartpole-swingup"
    whole.mkdir()
    rewrite_metrics(whole, [*tiny[2], third[1]])
    assert_same_rows(rows, metrics_rows(whole), ("return", "loss", "consistency", "pi_loss"))


def test_a_python_stepped_task_plans_one_call_a_step_without_recompiling():
    """The built-in swing-up through the Gymnasium bridge (stepped in Python, each action held
    for 2 of its steps): the same episodes, updates and replay as the compiled loop's, and a
    third episode compiles nothing."""
    from mbrax.tasks.gym_bridge import register_jax_tasks_with_gymnasium

    register_jax_tasks_with_gymnasium()
    base = tasks.make("cartpole-swingup")
    never = lambda obs: jnp.zeros((), bool)  # noqa: E731
    env = tasks.make_gym_task("mbrax/cartpole-swingup-v0", reward=base.reward, terminated=never,
                              episode_len=200)  # fmt: skip
    try:
        agent = TDMPC(env, TINY, seed=0)
        assert agent.env is env and agent.T == 100
        state, rows = agent.state, []
        for _ in range(2):
            state, row = agent.iterate(state)
            rows.append(row)
        assert [r["env_steps"] for r in rows] == [200, 400]
        assert [r["updates"] for r in rows] == [0, 100]
        assert int(state.buffer.size) == 200 and np.isfinite(rows[1]["plan_value"])
        assert bool(state.buffer.data.truncated[199]) and not bool(state.buffer.data.truncated[0])
        with count_compiles() as compiled:
            state, row = agent.iterate(state)
        assert compiled == [] and row["env_steps"] == 600
    finally:
        env.close()
