"""MPQ(lambda): the blended objective's ends and formula, the soft targets, compilation, the CLI."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import count_compiles, metrics_rows
from mbrax.algos.mpq import MPQ, MPQConfig, lam_schedule
from mbrax.algos.mpq_config import DEFAULT_PLANNER
from mbrax.cli import main
from mbrax.models.ensemble import ModelConfig, make_model
from mbrax.mpq_objective import (
    blend,
    blend_weights,
    blended_model_objective,
    blended_oracle_objective,
    soft_value,
    step_estimates,
)
from mbrax.policies import networks as nets
from mbrax.rollout import model_objective, oracle_objective
from mbrax.tasks import cartpole_swingup

TASK = cartpole_swingup()
LOW, HIGH = TASK.spec.act_low, TASK.spec.act_high
GAMMA = 0.9


def q_fn(critic, o, a):
    return jnp.min(nets.twin_q(critic, o[None], a[None], LOW, HIGH))


@pytest.fixture(scope="module")
def pieces():
    model = make_model(ModelConfig(kind="gaussian", members=2, hidden=(8,)), 5, 1)
    params = model.init(jax.random.PRNGKey(0))
    critic = nets.twin_critic_init(jax.random.PRNGKey(1), 5, 1, (8,), "relu")
    state, obs = TASK.reset(jax.random.PRNGKey(2))
    actions = jax.random.uniform(jax.random.PRNGKey(3), (6, 4, 1), minval=-1.0, maxval=1.0)
    return model, params, critic, state.x, obs, actions


def test_blend_of_a_small_case_is_the_td_lambda_formula():
    r, q = jnp.array([1.0, 2.0, 3.0]), jnp.array([10.0, 20.0, 30.0])
    est = step_estimates(r, jnp.zeros(3, bool), q, GAMMA)
    np.testing.assert_allclose(est, [10.0, 1 + 0.9 * 20, 1 + 0.9 * 2 + 0.81 * 30], rtol=1e-6)
    lam = 0.5
    # (1 - l)(Q_0 + l Q_1) + l^2 Q_2, and the recursion Q^l_i = (1 - l) q_i + l (r_i + g Q^l_i+1)
    by_hand = 0.5 * 10 + 0.25 * 19 + 0.25 * 27.1
    rec = 30.0
    for i in (1, 0):
        rec = (1 - lam) * q[i] + lam * (r[i] + GAMMA * rec)
    np.testing.assert_allclose(blend(est, lam), by_hand, rtol=1e-6)
    np.testing.assert_allclose(blend(est, lam), rec, rtol=1e-6)
    np.testing.assert_allclose(blend_weights(0.3, 4).sum(), 1.0, rtol=1e-6)
    # a termination after step 0 keeps r_0 and drops every Q after it
    est = step_estimates(r, jnp.array([True, False, False]), q, GAMMA)
    np.testing.assert_allclose(est, [10.0, 1.0, 1.0])


def test_lambda_one_is_the_model_return_closed_by_q_and_zero_is_q_alone(pieces):
    model, params, critic, x, obs, actions = pieces
    key = jax.random.PRNGKey(4)
    kw = dict(reward_fn=TASK.reward, terminated_fn=TASK.terminated, particles=2)

    @jax.jit
    def scores(p, lam):  # [blended through the model, its MPC, the same through the oracle]
        okw = dict(q_fn=q_fn, q_params=critic, reward_fn=TASK.reward, discount=GAMMA)
        return (
            blended_model_objective(model, p, obs, q_fn=q_fn, q_params=critic, lam=lam,
                                    discount=GAMMA, **kw)(key, actions)[0],
            model_objective(model, p, obs, terminal_value=q_fn, value_params=critic,
                            value_kind="q", discount=GAMMA, **kw)(key, actions)[0],
            blended_oracle_objective(TASK.dynamics, TASK.observe, x, lam=lam, **okw)(key,
                                                                                     actions)[0],
            oracle_objective(TASK.dynamics, TASK.observe, x, reward_fn=TASK.reward,
                             terminal_value=q_fn, value_params=critic, value_kind="q",
                             discount=GAMMA)(key, actions)[0],
        )  # fmt: skip

    q0 = jax.jit(jax.vmap(q_fn, (None, None, 0)))(critic, obs, actions[:, 0])
    blended, mpc, oracle, oracle_mpc = scores(params, jnp.float32(1.0))
    np.testing.assert_allclose(blended, mpc, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(oracle, oracle_mpc, rtol=1e-5, atol=1e-6)
    other = model.init(jax.random.PRNGKey(9))  # at lambda = 0 the model no longer matters
    for p in (params, other):
        blended, _, oracle, _ = scores(p, jnp.float32(0.0))
        np.testing.assert_allclose(blended, q0, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(oracle, q0, rtol=1e-5, atol=1e-6)


def small_config() -> MPQConfig:
    """The config of the CLI's TINY run of 200 steps (the same programs: compiled once)."""
    planner = dataclasses.replace(DEFAULT_PLANNER, horizon=3, population=8, iterations=1)
    return MPQConfig(episodes=1, model="oracle", planner=planner, q_hidden=(8,), q_rounds=1,
                     q_targets=16, q_updates=2, q_batch=8, target_samples=4)  # fmt: skip


@pytest.fixture(scope="module")
def mpq():
    """An oracle MPQ run with one MPC episode in its buffer and one round of Q learning."""
    mpq = MPQ(TASK, small_config(), seed=0)
    trs, plans = mpq.collect(False, 1.0)
    mpq.add(trs, plans)
    mpq.update_q(0.9)
    return mpq


def test_q_target_is_the_soft_value_of_the_planner_samples(mpq):
    np.testing.assert_allclose(
        soft_value(jnp.array([0.0, 1.0, 2.0]), 0.5),
        0.5 * np.log(np.mean(np.exp([0.0, 2.0, 4.0]))),
        rtol=1e-6,
    )
    assert abs(float(soft_value(jnp.array([0.0, 1.0, 2.0]), 1e4)) - 1.0) < 1e-3  # the mean
    assert abs(float(soft_value(jnp.array([0.0, 1.0, 2.0]), 1e-3)) - 2.0) < 1e-2  # the max
    cfg, s = mpq.cfg, mpq.state
    lam, key = jnp.float32(0.7), jax.random.PRNGKey(5)
    batch, y = jax.jit(mpq.targets)(s.critic, s.buffer, s.plans, s.params, s.elites, lam, key)

    @jax.jit
    def by_hand(i, k):  # MPPI's samples around the kept warm start, their free energy
        k_noise, _ = jax.random.split(k)
        noise = jax.random.normal(k_noise, (cfg.target_samples, 3, 1))
        samples = jnp.clip(s.plans[i] + cfg.planner.noise_std * noise, -1.0, 1.0)
        x = TASK.state_from_obs(s.buffer.data.next_obs[i])
        scores = blended_oracle_objective(TASK.dynamics, TASK.observe, x, q_fn=mpq.q_value,
                                          q_params=s.critic, lam=lam, reward_fn=TASK.reward,
                                          discount=cfg.discount)(None, samples)[0]  # fmt: skip
        return scores

    # the indices and keys as drawn
    k_idx, _, k_tgt = jax.random.split(key, 3)
    idx = np.asarray(jax.random.randint(k_idx, (cfg.q_targets,), 0, s.buffer.size))
    beta = cfg.planner.temperature
    for j, k in enumerate(jax.random.split(k_tgt, cfg.q_targets)[:3]):
        scores = np.asarray(by_hand(idx[j], k), np.float64)
        v = beta * np.log(np.mean(np.exp(scores / beta)))
        want = float(s.buffer.data.reward[idx[j]]) + cfg.discount * v
        np.testing.assert_allclose(float(y[j]), want, rtol=1e-4, atol=1e-5)
    assert batch.obs.shape == (cfg.q_targets, 5)


def test_new_critic_params_and_lambda_compile_nothing(mpq):
    with count_compiles() as compiles:
        mpq.state = mpq.state._replace(critic=mpq.new_critic(jax.random.PRNGKey(7)))
        trs, plans = mpq.collect(False, 0.4)
        mpq.add(trs, plans)
        mpq.update_q(0.2)
    assert compiles == []
    assert lam_schedule(1.0, 0.5, 4) == pytest.approx(0.5)
    assert lam_schedule(1.0, 0.5, 4, lam_min=0.6) == pytest.approx(0.6)


TINY = ["train", "mpq", "--task", "cartpole-swingup", "--model", "oracle", "--horizon", "3",
        "--planner.population", "8", "--planner.iterations", "1", "--q-hidden", "8",
        "--q-rounds", "1", "--q-targets", "16", "--q-updates", "2", "--q-batch", "8",
        "--target-samples", "4", "--quiet"]  # fmt: skip


def test_cli_bad_input_is_one_line_and_status_2(tmp_path, capsys):
    assert main([*TINY, "--lam", "1.5", "--out", str(tmp_path / "a")]) == 2
    assert main([*TINY, "--steps", "300", "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "lam must be in [0, 1]" in err[0] and "multiple" in err[1]
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_cli_tiny_run_and_its_resume(tmp_path):
    out = tmp_path / "run"
    assert main([*TINY, "--steps", "200", "--lam-decay", "1.0", "--out", str(out)]) == 0
    assert main(["train", "mpq", "--resume", str(out), "--steps", "400", "--quiet"]) == 0
    rows = metrics_rows(out)
    assert [r["env_steps"] for r in rows] == ["200", "400"]
    assert [float(r["lam"]) for r in rows] == [1.0, 0.5]  # lambda_0 / (1 + kappa sqrt t)
    assert rows[0]["q_loss"] == "nan" and rows[1]["q_loss"] != "nan"  # Q learns from the 2nd on
    assert (out / "checkpoint.npz").exists()


# -- MPC with a policy ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def mpq_policy():
    """The small oracle run with a quarter of MPPI's 8 candidates from the student (noise 0)."""
    cfg = dataclasses.replace(small_config(), policy_share=0.25, policy_noise=0.0,
                              policy_steps=5, policy_hidden=(8,))  # fmt: skip
    return MPQ(TASK, cfg, seed=0)


def test_the_policy_share_of_the_population_is_honoured(mpq_policy, mpq):
    assert mpq.planner_cfg.population == 8  # the same config without the policy
    mpq = mpq_policy
    assert mpq.n_policy == 2 and mpq.planner_cfg.population == 6  # 8 in all, as without it
    s = mpq.state
    state, obs = TASK.reset(jax.random.PRNGKey(3))
    extra = jax.jit(mpq.policy_candidates)(s.params, s.elites, jax.random.PRNGKey(4), obs,
                                           state.x, s.policy.student)  # fmt: skip
    assert extra.shape == (2, 3, 1)

    # with noise 0 a candidate is the student's own closed-loop rollout through the dynamics
    def rollout(x, _):
        a = s.policy.student(TASK.observe(x))
        return TASK.dynamics(x, a), a

    want = jax.jit(lambda x: jax.lax.scan(rollout, x, None, length=3)[1])(state.x)
    np.testing.assert_allclose(np.asarray(extra[0]), np.asarray(want), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(extra[1]), np.asarray(want), rtol=1e-5, atol=1e-6)


def test_a_new_student_compiles_nothing_and_its_plans_are_counted(mpq_policy):
    mpq = mpq_policy
    trs, plans, share = mpq.collect_with_share(False, 1.0)
    assert plans.shape == (200, 3, 1) and share.shape == (200,)
    assert np.all((share >= 0) & (share <= 1 + 1e-6)) and share.max() > 0
    mpq.add(trs, plans)
    before = np.asarray(jax.tree.leaves(mpq.state.policy.student)[0]).copy()
    state, row = mpq.iterate(mpq.state)  # the student is refitted on the planned episode
    assert not np.array_equal(before, np.asarray(jax.tree.leaves(state.policy.student)[0]))
    assert 0.0 <= row["policy_plans"] <= 1.0
    with count_compiles() as compiles:
        mpq.collect_with_share(False, 0.5)
    assert compiles == []
    assert mpq._compiled["episode_random=False"]._cache_size() == 1


def test_cli_bad_policy_share_is_one_line_and_status_2(tmp_path, capsys):
    assert main([*TINY, "--policy-share", "1.0", "--out", str(tmp_path / "a")]) == 2
    assert main([*TINY, "--policy-share", "0.01", "--out", str(tmp_path / "b")]) == 2
    assert main([*TINY, "--policy-share", "0.25", "--policy-noise", "-1",
                 "--out", str(tmp_path / "c")]) == 2  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3, err
    assert "policy share must be in [0, 1)" in err[0]
    assert "gives no candidate of the population 8" in err[1]
    assert "policy noise must be >= 0" in err[2]
    assert not any((tmp_path / n).exists() for n in "abc")
