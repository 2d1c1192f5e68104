"""Distilled MPC with DAgger: an iteration labels the states the student itself visits with the
teacher's actions, the mixture executes the teacher's action at the rate beta, the imitation
loss falls, and `mbrax train distill` (resume gives the uninterrupted rows; bad input is one
line and status 2)."""

import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import assert_same_rows, metrics_rows
from mbrax import acting, tasks
from mbrax.algos.distill import Distill, DistillConfig, Teacher
from mbrax.cli import main
from mbrax.cli.distill import FIELDS
from mbrax.policies.imitation import imitation_loss, size_bucket
from mbrax.runs.checkpoint import LATEST

GAINS = (1.0, 1.5)  # the memoryless teacher: a = clip(-(k_p p + k_v v), -1, 1)
T = 30  # episode length of the point mass here


def feedback(obs):
    return jnp.clip(-(GAINS[0] * obs[..., :1] + GAINS[1] * obs[..., 1:2]), -1.0, 1.0)


FEEDBACK = Teacher(lambda p: acting.actor(lambda s, k, obs, ts: (feedback(obs), s, ())), (),
                   "feedback")  # fmt: skip
SMALL = DistillConfig(rollouts=3, hidden=(16, 16), batch_size=64, fit_steps=300,
                      learning_rate=3e-3, noise=0.0)  # fmt: skip


def point_mass():
    return tasks.make("point-mass", episode_len=T)


def chain_residual(task, obs, actions, episode):
    """The largest gap between a stored state and the task's step from the state before it
    under ``actions`` (within an episode): 0 when the states follow those actions."""
    nxt = jax.vmap(task.dynamics)(jnp.asarray(obs[:-1]), jnp.asarray(actions[:-1]))
    same = episode[1:] == episode[:-1]
    return float(np.max(np.abs(np.asarray(nxt) - obs[1:])[same]))


def stored(state):
    n = int(state.data.size)
    return jax.tree.map(lambda a: np.asarray(a)[:n], state.data.data)


def test_an_iteration_labels_the_students_own_states_with_the_teachers_actions():
    """beta = 0: every executed action is the student's, the states stored are the ones its
    actions lead to (the task's step from each to the next), and each is labelled with the
    teacher's action there, not the one executed."""
    task = point_mass()
    distill = Distill(task, DistillConfig(**{**SMALL.__dict__, "beta": 0.0}), FEEDBACK,
                      iterations=2)  # fmt: skip
    state = distill.init(jax.random.PRNGKey(0))
    acted = state.student
    state, row = distill.iterate(state)
    d = stored(state)
    assert d.obs.shape[0] == row["dataset"] == row["labels"] == 3 * T
    assert row["teacher_share"] == 0.0
    student_actions = np.asarray(jax.vmap(acted)(jnp.asarray(d.obs)))
    # the states follow the student's actions (float32 steps of |x| <= 2: 1e-5 absolute)
    assert chain_residual(task, d.obs, student_actions, d.episode) < 1e-5
    np.testing.assert_allclose(d.action, np.asarray(feedback(d.obs)), atol=1e-6)
    # the labels are not what was executed: the student's actions do not follow the teacher's
    assert chain_residual(task, d.obs, d.action, d.episode) > 1e-2
    assert len(np.unique(d.episode)) == 3
    # the second iteration adds its own episodes after the first's
    student2 = state.student
    state, row = distill.iterate(state)
    d2 = stored(state)
    np.testing.assert_array_equal(d2.obs[: 3 * T], d.obs)
    new = slice(3 * T, 6 * T)
    acts2 = np.asarray(jax.vmap(student2)(jnp.asarray(d2.obs[new])))
    assert chain_residual(task, d2.obs[new], acts2, d2.episode[new]) < 1e-5
    assert set(np.unique(d2.episode[new])) == {3, 4, 5}


def test_the_mixture_executes_the_teachers_action_at_the_rate_beta():
    task = point_mass()
    distill = Distill(task, SMALL, FEEDBACK, iterations=1)
    state = distill.init(jax.random.PRNGKey(1))
    for beta in (1.0, 0.5):
        eps = distill.collect(state, beta, jax.random.PRNGKey(2))
        labels, used = (np.asarray(x) for x in eps.extras)
        acts = np.asarray(eps.transitions.action)
        np.testing.assert_array_equal(acts[used], labels[used])
        student = np.asarray(jax.vmap(jax.vmap(state.student))(eps.transitions.obs))
        np.testing.assert_allclose(acts[~used], student[~used], atol=1e-6)
        # the share of teacher steps: 90 Bernoulli(beta) draws, within 4.5 standard errors
        se = np.sqrt(beta * (1 - beta) / used.size)
        assert abs(used.mean() - beta) <= 4.5 * se + 1e-9


def test_the_imitation_loss_falls():
    """The student fitted on the aggregated data imitates the teacher better than the one that
    acted: the loss of each iteration's fit falls, by far on the first (a fresh net against a
    smooth, bounded teacher), and the loss on the same states falls iteration by iteration."""
    task = point_mass()
    distill = Distill(task, SMALL, FEEDBACK, iterations=3)
    state = distill.init(jax.random.PRNGKey(3))
    rows, students = [], [state.student]
    for _ in range(3):
        state, row = distill.iterate(state)
        rows.append(row)
        students.append(state.student)
    assert all(r["loss_after"] < r["loss_before"] for r in rows)
    assert rows[0]["loss_after"] < 0.1 * rows[0]["loss_before"]
    # the fit moves the network only: the action box stays the task's
    for s in students[1:]:
        np.testing.assert_array_equal(s.centre, students[0].centre)
        np.testing.assert_array_equal(s.scale, students[0].scale)
    d = stored(state)
    w = jnp.ones(d.obs.shape[0])
    losses = [float(imitation_loss(s, d.obs, d.action, w)) for s in students]
    assert losses[1] < 0.1 * losses[0] and losses[3] < losses[1]
    # the rollouts compile once; the fit once per size bucket of the data (90, 180, 270 states)
    assert distill.collect_fn._cache_size() == 1
    assert distill.train_fn._cache_size() == len({size_bucket(n) for n in (90, 180, 270)}) == 2


# -- the command ------------------------------------------------------------------------------

CLI = ["--task", "point-mass", "--rollouts", "2", "--hidden", "16", "--fit-steps", "50",
       "--batch-size", "32", "--planner.horizon", "5", "--planner.population", "16",
       "--planner.elites", "4", "--planner.iterations", "1", "--teacher-episodes", "2",
       "--quiet"]  # fmt: skip
TIMINGS = ("rollout_s", "fit_s", "wall_s")
COMPARED = tuple(k for k in FIELDS if k not in TIMINGS)


def one_line_error(capsys, argv):
    capsys.readouterr()
    code = main(["train", "distill", *argv])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert code == 2 and len(err) == 1 and err[0].startswith("mbrax: error: "), err
    return err[0]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("distill") / "run"
    assert main(["train", "distill", *CLI, "--iterations", "2", "--out", str(out)]) == 0
    return out


def test_the_run_directory_its_rows_and_summary(reference):
    rows = metrics_rows(reference)
    assert list(rows[0]) == list(FIELDS)
    assert [int(r["labels"]) for r in rows] == [100, 200]  # 2 episodes of 50 per iteration
    assert [float(r["beta"]) for r in rows] == [1.0, 0.5]
    assert float(rows[0]["teacher_share"]) == 1.0
    for r in rows:
        for k in ("return", "loss_before", "loss_after"):
            assert np.isfinite(float(r[k])), k
    summary = json.loads((reference / "summary.json").read_text())
    for k in ("teacher_return", "student_return", "teacher_episode_ms", "student_episode_ms",
              "compute_ratio", "call_ratio"):  # fmt: skip
        assert np.isfinite(summary[k]) and k
    assert summary["student_episode_ms"] > 0 and summary["teacher"] == "oracle"
    cfg = json.loads((reference / "config.json").read_text())
    assert cfg["algo"] == "distill" and cfg["distill"]["rollouts"] == 2
    with np.load(reference / LATEST) as z:
        layout = json.loads(z["__header__"].tobytes().decode())["layout"]
    for path in (".student.net.layers", ".student.obs_mean", ".opt", ".data.data.obs", ".key"):
        assert any(k.startswith(path) for k in layout), path


def test_a_short_run_extended_by_resume_gives_the_uninterrupted_rows(tmp_path, reference):
    out = tmp_path / "run"
    assert main(["train", "distill", *CLI, "--iterations", "1", "--out", str(out)]) == 0
    assert main(["train", "distill", "--resume", str(out), "--iterations", "2", "--quiet",
                 "--teacher-episodes", "0"]) == 0  # fmt: skip
    assert_same_rows(metrics_rows(out), metrics_rows(reference), COMPARED)
    assert "teacher_return" not in json.loads((out / "summary.json").read_text())


def test_resume_to_fewer_iterations_is_refused(tmp_path, reference, capsys):
    out = tmp_path / "run"
    shutil.copytree(reference, out)
    line = one_line_error(capsys, ["--resume", str(out), "--iterations", "1"])
    assert "it has 2 already" in line, line


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["--teacher", "mpc"], "unknown teacher 'mpc'"),
        (["--teacher", "pets"], "teacher pets needs --teacher-run"),
        (["--teacher-run", "somewhere"], "--teacher-run is for teacher pets"),
        (["--teacher", "pets", "--teacher-run", "no-such-run"], "cannot distill from"),
        (["--teacher", "ilqr"], "teacher ilqr needs a task with an iLQR cost"),
        (["--beta", "1.5"], "beta must be in [0, 1]"),
        (["--rollouts", "0"], "rollouts must be positive"),
        (["--iterations", "0"], "iterations must be positive"),
        (["--task", "Pendulum-v1"], "train distill supports the built-in tasks"),
        (["--fit-steps", "x"], "--fit-steps"),
        (["--obs", "pixels"], "unknown obs 'pixels'; choose one of: state"),
    ],
)
def test_a_bad_value_is_one_line_and_status_2(tmp_path, capsys, argv, fragment):
    out = tmp_path / "never"
    line = one_line_error(capsys, [*CLI, *argv, "--out", str(out)])
    assert fragment in line, line
    assert not out.exists()


def test_a_teacher_run_on_another_task_is_refused(tmp_path, capsys):
    run = tmp_path / "pets"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"algo": "pets", "task": "cartpole-swingup",
                                                 "args": {"task": "cartpole-swingup"},
                                                 "pets": {}}))  # fmt: skip
    line = one_line_error(capsys, [*CLI, "--teacher", "pets", "--teacher-run", str(run)])
    assert "is on 'cartpole-swingup', not 'point-mass'" in line, line
