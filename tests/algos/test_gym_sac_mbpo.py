"""SAC and MBPO on a Gymnasium task, stepped in Python: the loop runs without recompiling, the
real buffer's termination and truncation flags around episode ends, an evaluation in an
environment of its own, checkpoints that resume (a new episode), and the command's refusals."""

import json
from pathlib import Path

import jax
import numpy as np
import pytest

from conftest import metrics_rows
from mbrax import tasks
from mbrax.algos.mbpo import MBPO
from mbrax.algos.mbpo_config import MBPOConfig
from mbrax.cli import main
from mbrax.models.ensemble import ModelConfig
from mbrax.models.fit import FitConfig
from mbrax.policies.sac import SAC, SACConfig, evaluate

ENV = "InvertedPendulum-v5"
EP = 8  # a short time limit, so that random actions end episodes both ways
SAC_TINY = SACConfig(hidden=(16, 16), batch_size=32, buffer_capacity=1000, warmup_steps=50,
                     chunk_steps=50)  # fmt: skip
MBPO_TINY = MBPOConfig(
    sac=SACConfig(
        hidden=(16, 16), batch_size=32, buffer_capacity=1000, warmup_steps=0, chunk_steps=50
    ),  # fmt: skip
    ensemble=ModelConfig(kind="gaussian", members=3, hidden=(16, 16)),
    fitting=FitConfig(elites=2, max_epochs=3),
    epoch_length=50,
    model_train_freq=50,
    rollout_batch_size=20,
    rollout_schedule=(0, 2, 1, 3),
    updates_per_step=2,
    init_steps=50,
)


def gym(episode_len=None):
    return tasks.make_gym_task(ENV, episode_len=episode_len)


@pytest.fixture(scope="module")
def sac_run():
    env = gym(EP)
    sac = SAC(env, SAC_TINY)
    state = sac.init(jax.random.PRNGKey(0))
    stepper = sac.stepper(env, state)
    ms = []
    for _ in range(3):
        state, m = sac.gym_chunk(state, stepper)
        ms.append(m)
    return sac, env, stepper, state, ms


def test_sac_learns_from_the_warm_up_on_and_compiles_once(sac_run):
    sac, _, _, state, ms = sac_run
    assert int(state.env_steps) == 150 and int(state.buffer.size) == 150
    # one update after every step from the 50th (the one that completes the warm-up) on
    assert [int(m["updates"]) for m in ms] == [1, 51, 101]
    assert [m["learned"] for m in ms] == [1, 50, 50]
    assert all(np.isfinite(m["critic_loss"]) for m in ms)
    assert sac.gym_act._cache_size() == 1 and sac.gym_learn._cache_size() == 1


def test_the_buffer_flags_a_termination_and_a_time_limit_apart(sac_run):
    sac, env, _, state, _ = sac_run
    d = jax.tree.map(lambda x: np.asarray(x)[: int(state.buffer.size)], state.buffer.data)
    term, trunc, ep = d.terminated, d.truncated, d.episode
    ends = np.flatnonzero(term | trunc)
    assert term.any() and trunc.any()  # random actions end episodes both ways
    # a termination is the registry's termination of the observation reached
    jax_term = np.asarray(jax.vmap(env.terminated)(d.next_obs))
    np.testing.assert_array_equal(term, jax_term)
    start = 0
    for e in ends:
        length = e - start + 1
        assert np.all(ep[start : e + 1] == ep[start])
        assert not np.any((term | trunc)[start:e])
        assert bool(trunc[e]) == (length == EP) and length <= EP  # a truncation: the limit
        # within an episode each step starts where the last ended
        np.testing.assert_array_equal(d.obs[start + 1 : e + 1], d.next_obs[start:e])
        if e + 1 < len(ep):  # the next transition starts a new episode from a reset
            assert ep[e + 1] == ep[e] + 1
            assert not np.array_equal(d.obs[e + 1], d.next_obs[e])
        start = e + 1
    # the critic bootstraps through a truncation: only terminated stops it
    assert not np.any(term[trunc & ~jax_term])


def test_evaluation_runs_in_its_own_environment(sac_run):
    sac, env, stepper, state, _ = sac_run
    t_before, obs_before = env._t, None if stepper.obs is None else stepper.obs.copy()
    other = gym()
    rets = np.asarray(evaluate(state, other, jax.random.PRNGKey(3), 2))
    again = np.asarray(evaluate(state, other, jax.random.PRNGKey(3), 2))
    assert rets.shape == (2,) and np.all(rets >= 1) and np.array_equal(rets, again)
    assert env._t == t_before  # the training environment was not touched
    if obs_before is not None:
        np.testing.assert_array_equal(stepper.obs, obs_before)


def test_a_new_stepper_starts_a_new_episode_after_the_buffers_newest(sac_run):
    sac, env, _, state, _ = sac_run
    newest = int(np.asarray(state.buffer.data.episode)[int(state.buffer.ptr) - 1])
    stepper = sac.stepper(env, state)
    assert stepper.obs is None and stepper.episode == newest + 1
    state2, _ = sac.gym_chunk(state, stepper)
    assert int(np.asarray(state2.buffer.data.episode)[150]) == newest + 1
    assert int(state.env_steps) == 150  # the input state stays valid


def test_sac_refuses_parallel_environments_on_a_gym_task():
    with pytest.raises(ValueError, match="one environment"):
        SAC(gym(), SACConfig(n_envs=2))


def test_mbpo_refits_rolls_out_and_updates_on_a_gym_task():
    mbpo = MBPO(gym(EP), MBPO_TINY)
    state = mbpo.init(jax.random.PRNGKey(0))
    assert state.envs is None  # the environment lives outside the state
    out = []
    for _ in range(3):
        state, m = mbpo.iterate(state)
        out.append(m)
    assert int(state.sac.env_steps) == 150 and int(state.refits) == 2
    assert [int(m["updates"]) for m in out] == [0, 100, 200]  # G = 2 after the first fit
    assert "fit_epochs" not in out[0] and "fit_epochs" in out[1]
    assert int(state.model_buffer.size) > 0
    assert mbpo.gym_learn._cache_size() == 1 and mbpo.sac.gym_act._cache_size() == 1
    rets = np.asarray(mbpo.evaluate(state, jax.random.PRNGKey(1), 2))
    assert rets.shape == (2,) and np.all(rets >= 1)
    assert mbpo.eval_task is not mbpo.task


def test_mbpo_refuses_planning_on_a_gym_task():
    with pytest.raises(ValueError, match="pure-JAX"):
        MBPO(gym(), MBPOConfig(act="plan"))


# -- the commands -----------------------------------------------------------------------------

SAC_CLI = ["--task", ENV, "--hidden", "16", "--batch-size", "32", "--buffer-capacity", "1000",
           "--warmup-steps", "50", "--chunk-steps", "50", "--eval-every", "100",
           "--quiet"]  # fmt: skip
MBPO_CLI = ["--task", ENV, "--preset", "inverted-pendulum", "--sac.hidden", "16",
            "--sac.batch-size", "32", "--sac.buffer-capacity", "1000", "--ensemble.members", "3",
            "--ensemble.hidden", "16", "--fitting.elites", "2", "--fitting.max-epochs", "3",
            "--epoch-length", "50", "--model-train-freq", "50", "--rollout-batch-size", "20",
            "--rollout-schedule", "0", "2", "1", "3", "--updates-per-step", "2",
            "--init-steps", "50", "--eval-every", "100", "--quiet"]  # fmt: skip


def header(path: Path) -> dict:
    with np.load(path) as z:
        return json.loads(z["__header__"].tobytes().decode())


@pytest.mark.parametrize(("algo", "argv"), [("sac", SAC_CLI), ("mbpo", MBPO_CLI)])
def test_a_gym_run_resumes_from_its_checkpoint(tmp_path, algo, argv):
    out = tmp_path / "run"
    assert main(["train", algo, *argv, "--steps", "100", "--out", str(out)]) == 0
    config = json.loads((out / "config.json").read_text())
    assert config["task"] == ENV and config["task_spec"]["episode_len"] == 1000
    assert main(["train", algo, "--resume", str(out), "--steps", "200", "--quiet"]) == 0
    rows = metrics_rows(out)
    assert [int(r["env_steps"]) for r in rows] == [100, 200]
    assert all(float(r["return"]) >= 1 for r in rows)
    assert header(out / "checkpoint.npz")["episode"] == 2


@pytest.mark.parametrize("algo", ["sac", "mbpo"])
@pytest.mark.parametrize(("task", "fragment"), [
    ("Acrobot-v1", "no JAX reward registered for Gymnasium id 'Acrobot-v1'"),
    ("CartPole-v1", "needs continuous actions"),
    ("NoSuchEnv-v0", "unknown task 'NoSuchEnv-v0'"),
])  # fmt: skip
def test_an_unusable_gym_id_is_one_line_and_status_2(tmp_path, capsys, algo, task, fragment):
    capsys.readouterr()
    code = main(["train", algo, "--task", task, "--steps", "1000", "--out", str(tmp_path / "r"),
                 "--quiet"])  # fmt: skip
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert code == 2 and len(err) == 1 and err[0].startswith("mbrax: error: "), err
    assert fragment in err[0]
    assert not (tmp_path / "r").exists()
