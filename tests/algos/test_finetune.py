"""Model-free fine-tuning of a distilled policy: SAC's actor starts as the DAgger student's copy,
so fine-tuning starts from the student's return, far above SAC from scratch; the critic warm-up
keeps the actor (and the temperature) where the student left it while the critics learn; and
`mbrax train finetune --distill DIR` (its first evaluation is the student's, a resume gives the
uninterrupted rows, a bad directory is one line and status 2)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import assert_same_rows, metrics_rows
from mbrax import acting, tasks
from mbrax.algos.distill import Distill, DistillConfig, Teacher
from mbrax.algos.finetune import FinetuneConfig, FinetuneSAC, actor_from_student
from mbrax.cli import main
from mbrax.cli.sac import FIELDS
from mbrax.policies import networks as nets
from mbrax.policies.imitation import evaluate_student
from mbrax.policies.sac import SAC, SACConfig, evaluate

T = 50  # the point mass's episode length


def feedback(obs):
    return jnp.clip(-(1.0 * obs[..., :1] + 1.5 * obs[..., 1:2]), -1.0, 1.0)


FEEDBACK = Teacher(lambda p: acting.actor(lambda s, k, obs, ts: (feedback(obs), s, ())), (),
                   "feedback")  # fmt: skip
# tiny SAC: a random 50 steps first (scratch) or the actor's (fine-tuning), then 1 update a step
SMALL_SAC = SACConfig(hidden=(16,), batch_size=32, buffer_capacity=1000, warmup_steps=50,
                      chunk_steps=50, init_temperature=0.01)  # fmt: skip
EPISODES = 10


@pytest.fixture(scope="module")
def student():
    """A DAgger student of the feedback teacher on the point mass (3 iterations)."""
    task = tasks.make("point-mass")
    cfg = DistillConfig(rollouts=4, hidden=(16, 16), batch_size=64, fit_steps=300,
                        learning_rate=3e-3, noise=0.1)  # fmt: skip
    distill = Distill(task, cfg, FEEDBACK, iterations=3)
    state = distill.init(jax.random.PRNGKey(0))
    for _ in range(3):
        state, _ = distill.iterate(state)
    return state.student


def train(agent, state, chunks: int, key):
    """``chunks`` train chunks; the states after each, and the deterministic policy's mean
    return after each."""
    envs = agent.envs_init(jax.random.PRNGKey(2))
    states, rets = [], []
    for _ in range(chunks):
        state, envs, _ = agent.train_chunk(state, envs)
        states.append(state)
        rets.append(float(np.mean(np.asarray(evaluate(state, agent.task, key, EPISODES)))))
    return states, rets


@pytest.fixture(scope="module")
def warm(student):
    """Fine-tuning with a critic warm-up of 100 env steps (two chunks): the agent, its start,
    and :func:`train`'s 4 chunks from it."""
    task = tasks.make("point-mass")
    ft = FinetuneSAC(task, student, SMALL_SAC, FinetuneConfig(critic_warmup_steps=100))
    start = ft.init(jax.random.PRNGKey(3))
    states, rets = train(ft, start, 4, jax.random.PRNGKey(7))
    return ft, start, states, rets


def test_the_copied_actor_acts_as_the_student(student):
    """The actor's mode is the student's action (the input normaliser folded into its first
    layer); its log-std is init_log_std everywhere; its returns are the student's."""
    task = tasks.make("point-mass")
    actor = actor_from_student(student, -1.5)
    obs = 3.0 * jax.random.normal(jax.random.PRNGKey(1), (256, 2))
    mean, log_std = jax.vmap(lambda o: nets.gaussian(actor, o, -20.0, 2.0))(obs)
    mode = nets.squashed_mode(mean, task.spec.act_low, task.spec.act_high)
    np.testing.assert_allclose(mode, jax.vmap(student)(obs), atol=1e-5)
    np.testing.assert_allclose(log_std, -1.5)
    # the normaliser is not the identity (else the fold would be untested)
    assert float(jnp.max(jnp.abs(student.obs_std - 1.0))) > 0.1
    key = jax.random.PRNGKey(7)
    ft = FinetuneSAC(task, student, SMALL_SAC, FinetuneConfig(init_log_std=-1.5))
    state = ft.init(jax.random.PRNGKey(3))
    np.testing.assert_allclose(np.asarray(evaluate(state, task, key, EPISODES)),
                               evaluate_student(task, student, key, EPISODES),
                               rtol=1e-4)  # fmt: skip


def test_finetuning_starts_from_the_students_return_far_above_scratch(student, warm):
    """After 100 env steps (50 of the imitated policy's, then 50 updates of the critics alone)
    the fine-tuned policy's return is the student's (to 1e-4 relative: the same weights); SAC
    from scratch with the same config is far below it. Without the critic warm-up the same 50
    updates move the actor by a random critic's gradient, and its return leaves the student's."""
    task = tasks.make("point-mass")
    key = jax.random.PRNGKey(7)
    student_ret = float(np.mean(evaluate_student(task, student, key, EPISODES)))
    *_, rets = warm
    assert rets[1] == pytest.approx(student_ret, rel=1e-4)
    assert rets[0] == rets[1]  # the actor moves only after the critic warm-up
    scratch = SAC(task, SMALL_SAC)
    _, scratch_rets = train(scratch, scratch.init(jax.random.PRNGKey(3)), 2, key)
    assert scratch_rets[1] < student_ret - 50.0, (scratch_rets, student_ret)
    # 100 steps of full updates after the warm-up (the critics still crude) cost the fine-tuned
    # policy some return (measured: -6.5 to -10.6), not the gap to scratch (-216): it keeps
    # 95% of it
    gap = student_ret - scratch_rets[1]
    assert min(rets) > student_ret - 0.05 * gap, (rets, student_ret, scratch_rets)
    # no warm-up: the first 50 updates move the actor and its return
    free = FinetuneSAC(task, student, SMALL_SAC, FinetuneConfig(critic_warmup_steps=0))
    _, free_rets = train(free, free.init(jax.random.PRNGKey(3)), 2, key)
    assert abs(free_rets[1] - student_ret) > 1e-2 * abs(student_ret), (free_rets, student_ret)


def test_the_critic_warmup_moves_the_critics_only(warm):
    """Two chunks (100 env steps, the warm-up's, up to its last step) from the start move the
    critics, and leave the actor, the temperature and their optimisers as they were."""
    _, start, states, _ = warm
    state = states[1]
    assert int(state.updates) == 51 and int(state.env_steps) == 100
    for name in ("actor", "log_alpha", "actor_opt", "alpha_opt"):
        for a, b in zip(jax.tree.leaves(getattr(start, name)), jax.tree.leaves(getattr(state,
                        name)), strict=True):  # fmt: skip
            np.testing.assert_array_equal(a, b, err_msg=name)
    moved = jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a - b))), start.critic, state.critic)
    assert max(jax.tree.leaves(moved)) > 1e-3
    # the behaviour policy was the actor from the first step, not uniform actions: the
    # pre-squash actions are the student's plus noise of std exp(init_log_std) = 0.37 (100
    # draws: within 25%)
    buf = state.buffer.data
    u = np.arctanh(np.clip(np.asarray(buf.action[:100, 0]), -1 + 1e-6, 1 - 1e-6))
    mean = np.asarray(jax.vmap(lambda o: start.actor(o)[0])(buf.obs[:100]))
    noise = u - mean
    assert abs(np.std(noise) - np.exp(-1.0)) < 0.25 * np.exp(-1.0), np.std(noise)
    assert abs(np.mean(noise)) < 0.12


def test_the_behaviour_cloning_term_keeps_the_actor_near_the_student(student):
    """100 actor updates after a 50-step critic warm-up: with the BC term the actor's mode on
    the states visited stays closer to the student's action than without it."""
    task = tasks.make("point-mass")
    dist = {}
    for w in (0.0, 4.0):
        ft = FinetuneSAC(task, student, SMALL_SAC,
                         FinetuneConfig(critic_warmup_steps=50, bc_weight=w))  # fmt: skip
        state, envs = ft.init(jax.random.PRNGKey(3)), ft.envs_init(jax.random.PRNGKey(2))
        for _ in range(3):
            state, envs, _ = ft.train_chunk(state, envs)
        obs = state.buffer.data.obs[:150]
        mode = jnp.tanh(jax.vmap(state.actor)(obs)[:, :1])
        dist[w] = float(jnp.mean(jnp.abs(mode - jax.vmap(student)(obs))))
    assert dist[4.0] < 0.5 * dist[0.0], dist


def test_the_behaviour_cloning_weight_decays_after_the_critic_warmup(student):
    task = tasks.make("point-mass")
    cfg = FinetuneConfig(critic_warmup_steps=100, bc_weight=0.4, bc_decay_steps=200)
    ft = FinetuneSAC(task, student, SMALL_SAC, cfg)
    got = [float(ft.bc_weight_at(jnp.int32(t))) for t in (0, 100, 200, 300, 1000)]
    np.testing.assert_allclose(got, [0.4, 0.4, 0.2, 0.0, 0.0], atol=1e-7)
    constant = FinetuneSAC(task, student, SMALL_SAC, FinetuneConfig(bc_weight=0.4))
    assert float(constant.bc_weight_at(jnp.int32(10**6))) == pytest.approx(0.4)


# -- the command ------------------------------------------------------------------------------

DISTILL = ["--task", "point-mass", "--rollouts", "2", "--hidden", "16", "--fit-steps", "50",
           "--batch-size", "32", "--planner.horizon", "5", "--planner.population", "16",
           "--planner.elites", "4", "--planner.iterations", "1", "--teacher-episodes", "0",
           "--quiet"]  # fmt: skip
TINY = ["--hidden", "16", "--batch-size", "32", "--buffer-capacity", "400", "--warmup-steps",
        "50", "--critic-warmup-steps", "150", "--chunk-steps", "50", "--eval-every", "100",
        "--quiet"]  # fmt: skip
COMPARED = tuple(k for k in FIELDS if k != "wall_s")


def one_line_error(capsys, argv):
    capsys.readouterr()
    code = main(["train", "finetune", *argv])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert code == 2 and len(err) == 1 and err[0].startswith("mbrax: error: "), err
    return err[0]


@pytest.fixture(scope="module")
def distill_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("distill") / "run"
    assert main(["train", "distill", *DISTILL, "--iterations", "1", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def reference(tmp_path_factory, distill_run):
    out = tmp_path_factory.mktemp("finetune") / "run"
    assert main(["train", "finetune", "--distill", str(distill_run), *TINY, "--steps", "200",
                 "--out", str(out)]) == 0  # fmt: skip
    return out


def test_the_commands_first_evaluation_is_the_students(distill_run, reference):
    """The same seed: the evaluation's start states are the distill run's, and the actor is
    still the student at 100 env steps (critic warm-up to 150), so the return is the one the
    distill run recorded."""
    student_ret = float(metrics_rows(distill_run)[-1]["return"])
    rows = metrics_rows(reference)
    assert [int(r["env_steps"]) for r in rows] == [100, 200]
    assert float(rows[0]["return"]) == pytest.approx(student_ret, rel=1e-4, abs=1e-4)
    cfg = json.loads((reference / "config.json").read_text())
    assert cfg["algo"] == "finetune" and cfg["task"] == "point-mass"
    assert cfg["student"]["run"] == str(distill_run) and cfg["student"]["hidden"] == [16]
    assert cfg["finetune"]["critic_warmup_steps"] == 150 and cfg["sac"]["hidden"] == [16]
    assert cfg["sac"]["init_temperature"] == 0.01  # the command's default


def test_a_short_run_extended_by_resume_gives_the_uninterrupted_rows(tmp_path, distill_run,
                                                                     reference):  # fmt: skip
    out = tmp_path / "run"
    assert main(["train", "finetune", "--distill", str(distill_run), *TINY, "--steps", "100",
                 "--out", str(out)]) == 0  # fmt: skip
    (distill_run / "config.json").rename(distill_run / "config.moved")
    try:  # a resume needs nothing of the distill run
        assert main(["train", "finetune", "--resume", str(out), "--steps", "200",
                     "--quiet"]) == 0  # fmt: skip
    finally:
        (distill_run / "config.moved").rename(distill_run / "config.json")
    assert_same_rows(metrics_rows(out), metrics_rows(reference), COMPARED)


def test_a_bad_distill_directory_is_one_line_and_status_2(tmp_path, capsys, reference):
    assert "needs --distill DIR" in one_line_error(capsys, TINY)
    line = one_line_error(capsys, ["--distill", str(tmp_path / "nowhere"), *TINY])
    assert "no `mbrax train distill` run there" in line, line
    # a run of another algorithm (the finetune run itself)
    line = one_line_error(capsys, ["--distill", str(reference), *TINY])
    assert "holds a 'finetune' run, not a distill run" in line, line
    # a distill run without a checkpoint
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "config.json").write_text(json.dumps({"algo": "distill", "args": {}}))
    line = one_line_error(capsys, ["--distill", str(empty), *TINY])
    assert line.startswith(f"mbrax: error: --distill {empty}: "), line
    assert not (tmp_path / "never").exists()


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["--critic-warmup-steps", "-1"], "critic warmup steps must be non-negative"),
        (["--bc-weight", "-0.5"], "bc weight must be non-negative"),
        (["--warmup-tau", "0"], "warmup tau must be in (0, 1]"),
        (["--bc-decay-steps", "-1"], "bc decay steps must be non-negative"),
        (["--steps", "120"], "--steps (120) must be a multiple of"),
    ],
)
def test_a_bad_value_is_one_line_and_status_2(tmp_path, capsys, distill_run, argv, fragment):
    out = tmp_path / "never"
    line = one_line_error(capsys, ["--distill", str(distill_run), *TINY, *argv, "--out",
                                   str(out)])  # fmt: skip
    assert fragment in line, line
    assert not out.exists()
