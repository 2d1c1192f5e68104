"""MBPO: branched rollouts in the model buffer (real starts, chained model steps, at most k
steps, nothing after a predicted termination), the real/model mix of a minibatch, one compiled
chunk and rollout whatever k, the schedule and presets, and `mbrax train mbpo` (resume gives
the uninterrupted rows; bad input is one line and status 2)."""

import dataclasses
import json
import re
import shutil

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import assert_same_rows, count_compiles, metrics_rows
from mbrax import tasks
from mbrax.algos.mbpo import MBPO, add_masked, sample_newest
from mbrax.algos.mbpo_config import PRESETS, MBPOConfig
from mbrax.cli import main
from mbrax.cli.mbpo import FIELDS
from mbrax.data.buffer import buffer_init
from mbrax.models.ensemble import ModelConfig
from mbrax.models.fit import FitConfig
from mbrax.planners.config import PlannerConfig
from mbrax.policies import networks as nets
from mbrax.policies.sac import SACConfig
from mbrax.runs.checkpoint import LATEST
from mbrax.types import Transition

F = 50  # env steps per chunk and between refits
TINY = MBPOConfig(
    sac=SACConfig(hidden=(16,), batch_size=32, buffer_capacity=1000, warmup_steps=0),
    ensemble=ModelConfig(members=3, hidden=(16,)),
    fitting=FitConfig(elites=2, max_epochs=3),
    epoch_length=F,
    model_train_freq=F,
    rollout_batch_size=40,
    rollout_schedule=(0, 2, 1, 3),  # k = 1, 2, 3 at the refits after 50, 100, 150 steps
    real_ratio=0.25,
    updates_per_step=2,
    model_retain_epochs=3,  # room for all three batches: storage order is time order
    init_steps=F,
)
# the point mass (starts in |p| <= 1), its rollouts ending once the predicted position leaves
# [-0.8, 0.8]: from some real states at once, from others not within k
BOUND = 0.8


def bounded_point_mass():
    task = tasks.make("point-mass")
    return task._replace(terminated=lambda next_obs: jnp.abs(next_obs[0]) > BOUND)


@pytest.fixture(scope="module")
def trained():
    """Four iterations (200 env steps: the random one, then three with refits, k = 1, 2, 3)."""
    mbpo = MBPO(bounded_point_mass(), TINY)
    state = mbpo.init(jax.random.PRNGKey(0))
    ks, sizes, metrics = [], [], []
    for _ in range(4):
        state, m = mbpo.iterate(state)
        ks.append(int(state.rollout_length))
        sizes.append(int(state.model_buffer.size))
        metrics.append(m)
    caches = (mbpo.train_chunk._cache_size(), mbpo.rollout._cache_size())
    return mbpo, state, ks, sizes, metrics, caches


def real_obs_set(state):
    n = int(state.sac.buffer.size)
    return {tuple(np.asarray(o)) for o in np.asarray(state.sac.buffer.data.obs[:n])}


def test_the_loop_refits_on_schedule_and_updates_g_times_per_step(trained):
    _, state, ks, sizes, metrics, _ = trained
    assert int(state.sac.env_steps) == 4 * F and int(state.refits) == 3
    assert ks == [0, 1, 2, 3]  # no rollouts before the first fit, then the schedule's k
    assert sizes[0] == 0 and sizes[1] > 0
    assert all(b > a for a, b in zip(sizes[1:], sizes[2:], strict=False))
    # updates follow every env step after the first refit, G of them
    assert int(state.sac.updates) == TINY.updates_per_step * 3 * F
    assert metrics[0]["learned"] == 0 and all(m["learned"] == F for m in metrics[1:])
    assert np.isfinite(float(state.model_loss)) and all(
        np.isfinite(m["critic_loss"]) for m in metrics[1:]
    )


def test_nothing_recompiles_across_chunks_and_rollout_lengths(trained):
    *_, caches = trained
    assert caches == (1, 1)


def test_the_model_buffer_holds_only_branched_rollouts(trained):
    """Every stored transition, grouped by rollout id in storage order, is a chain: the first
    obs a real state of the buffer, each next obs the previous step's next_obs, at most the k of
    its batch, and a predicted termination only as the last step."""
    mbpo, state, ks, sizes, _, _ = trained
    buf = state.model_buffer
    n, m = int(buf.size), TINY.rollout_batch_size
    assert n < buf.capacity  # nothing overwritten yet: storage order is time order
    d = jax.tree.map(lambda x: np.asarray(x)[:n], buf.data)
    real = real_obs_set(state)
    lengths, ended = [], 0
    for rid in np.unique(d.episode):
        rows = np.flatnonzero(d.episode == rid)
        k = ks[1 + rid // m]  # the batch's k (refits 1, 2, 3)
        assert 1 <= len(rows) <= k, (rid, len(rows), k)
        assert tuple(d.obs[rows[0]]) in real
        for a, b in zip(rows[:-1], rows[1:], strict=True):
            np.testing.assert_array_equal(d.obs[b], d.next_obs[a])
        assert not d.terminated[rows[:-1]].any()
        # the task's termination on the predicted observation, stored with the transition
        np.testing.assert_array_equal(d.terminated[rows], np.abs(d.next_obs[rows, 0]) > BOUND)
        ended += bool(d.terminated[rows[-1]])
        lengths.append(len(rows))
    assert len(lengths) == 3 * m  # every rollout started stored its first step
    assert ended > 0 and max(lengths) == 3  # some ended early, some ran the full k
    assert sum(lengths) == n


def test_a_rollout_stops_at_k_and_after_a_predicted_termination(trained):
    mbpo, state, *_ = trained
    start = jnp.asarray(np.linspace(-1.5, 1.5, 64)[:, None] * np.array([1.0, 0.0]), jnp.float32)
    # jitted: one compilation instead of one per eager primitive
    out = jax.jit(mbpo.branch)(state.params, state.elites, state.sac.actor, jax.random.PRNGKey(3),
                               start, jnp.int32(2))  # fmt: skip
    valid, trs = np.asarray(out.valid), jax.tree.map(np.asarray, out.transitions)
    assert valid.shape == (TINY.max_length, 64)
    assert valid[0].all() and not valid[2:].any()  # k = 2 of max_length 3
    np.testing.assert_array_equal(trs.obs[0], np.asarray(start))
    np.testing.assert_array_equal(trs.obs[1], trs.next_obs[0])
    stopped = trs.terminated[0]
    assert stopped.any() and not stopped.all()
    np.testing.assert_array_equal(valid[1], ~stopped)


def test_the_learned_termination_head_ends_rollouts():
    """With ``termination='model'`` a step terminates where the member's logit is positive (one
    member: the draw is always it); the task's own termination is not consulted."""
    cfg = MBPOConfig(sac=TINY.sac, ensemble=ModelConfig(members=1, hidden=(16,),
                     learn_termination=True), fitting=FitConfig(elites=1), epoch_length=F,
                     model_train_freq=F, rollout_batch_size=8, rollout_schedule=(0, 0, 3, 3),
                     termination="model", init_steps=F)  # fmt: skip
    mbpo = MBPO(bounded_point_mass(), cfg)
    state = mbpo.init(jax.random.PRNGKey(1))
    # a network whose termination logit is 16 silu(action): positive where the action is
    net = state.params.net
    first, last = net.layers
    first = eqx.tree_at(lambda ly: (ly.weight, ly.bias), first,
                        (jnp.zeros_like(first.weight).at[:, :, 2].set(1.0),
                         jnp.zeros_like(first.bias)))  # fmt: skip
    last = eqx.tree_at(lambda ly: (ly.weight, ly.bias), last,
                       (jnp.zeros_like(last.weight).at[:, -1, :].set(1.0),
                        jnp.zeros_like(last.bias)))  # fmt: skip
    params = state.params.replace(net=eqx.tree_at(lambda n: n.layers, net, (first, last)))
    start = jnp.zeros((64, 2), jnp.float32)
    out = jax.jit(mbpo.branch)(params, state.elites, state.sac.actor, jax.random.PRNGKey(2),
                               start, jnp.int32(3))  # fmt: skip
    trs, valid = jax.tree.map(np.asarray, out.transitions), np.asarray(out.valid)
    p0 = jax.tree.map(lambda x: x[0], params)
    logit = jax.jit(jax.vmap(lambda o, a: mbpo.model.forward(p0, o, a).term_logit))(
        trs.obs[0], trs.action[0])  # fmt: skip
    np.testing.assert_array_equal(trs.terminated[0], np.asarray(logit) > 0)
    assert trs.terminated[0].any() and not trs.terminated[0].all()
    np.testing.assert_array_equal(valid[1], ~trs.terminated[0])


def test_add_masked_keeps_the_valid_transitions_in_order_around_the_ring():
    # jitted, on host arrays: a few compilations instead of one per eager primitive and shape
    add, newest = jax.jit(add_masked), jax.jit(sample_newest, static_argnums=2)
    buf = buffer_init(5, 1, 1)
    f32 = np.float32
    tr = lambda v: Transition(np.asarray(v, f32)[:, None], np.zeros((len(v), 1), f32),  # noqa: E731
                              np.zeros(len(v), f32), np.zeros((len(v), 1), f32),
                              np.zeros(len(v), bool), np.zeros(len(v), bool),
                              np.zeros(len(v), np.int32))  # fmt: skip
    buf = add(buf, tr([1, 2, 3, 4]), np.array([True, False, True, True]))
    assert int(buf.size) == 3 and int(buf.ptr) == 3
    np.testing.assert_array_equal(np.asarray(buf.data.obs)[:3, 0], [1, 3, 4])
    buf = add(buf, tr([5, 6, 7]), np.array([True, True, True]))
    assert int(buf.size) == 5 and int(buf.ptr) == 1
    np.testing.assert_array_equal(np.asarray(buf.data.obs)[:, 0], [7, 3, 4, 5, 6])
    # the newest 2 are 7 and 6, whatever the draw
    got = np.asarray(newest(buf, jax.random.PRNGKey(0), 200, jnp.int32(2)).obs[:, 0])
    assert set(got) == {6.0, 7.0}


def test_a_minibatch_mixes_real_and_model_data_at_the_real_ratio(trained):
    mbpo, state, *_ = trained
    # mark the sources: real rewards +1, model rewards -1, model entries numbered by age
    real = state.sac.buffer._replace(data=state.sac.buffer.data._replace(
        reward=jnp.ones_like(state.sac.buffer.data.reward)))  # fmt: skip
    mb = state.model_buffer
    age = (mb.ptr - 1 - jnp.arange(mb.capacity)) % mb.capacity  # 0 = newest
    model = mb._replace(data=mb.data._replace(reward=-jnp.ones_like(mb.data.reward),
                                              episode=age.astype(jnp.int32)))  # fmt: skip
    state = state._replace(sac=state.sac._replace(buffer=real), model_buffer=model)
    batch = jax.jit(mbpo.sample_batch)(state, jax.random.PRNGKey(7))
    bs = TINY.sac.batch_size
    assert batch.obs.shape[0] == bs
    n_real = int(np.sum(np.asarray(batch.reward) > 0))
    assert n_real == round(TINY.real_ratio * bs) == 8
    # the model part comes from the newest retained window: one epoch of rollouts at k = 3
    window = TINY.model_retain_epochs * TINY.rollouts_per_epoch * int(state.rollout_length)
    ages = np.asarray(batch.episode)[n_real:]
    assert ages.max() < min(window, int(mb.size))


def test_the_rollout_schedule_and_the_papers_presets():
    cfg = MBPOConfig()  # Hopper's schedule: 1 up to epoch 20, 15 from epoch 150
    assert [cfg.rollout_length(e) for e in (0, 20, 85, 150, 400)] == [1, 1, 8, 15, 15]
    hop, ip = PRESETS["hopper"], PRESETS["inverted-pendulum"]
    assert (hop.model_train_freq, hop.rollout_batch_size, hop.real_ratio) == (250, 100_000, 0.05)
    assert (hop.updates_per_step, hop.init_steps, hop.epoch_length) == (20, 5000, 1000)
    assert (hop.ensemble.members, hop.fitting.elites, hop.ensemble.hidden) == (7, 5, (200,) * 4)
    assert (ip.epoch_length, ip.updates_per_step, ip.init_steps) == (250, 10, 500)
    assert [ip.rollout_length(e) for e in (0, 50)] == [1, 1]
    # the model buffer holds one retained epoch of rollouts at the longest k
    assert hop.model_retain_epochs == 1
    assert hop.model_capacity == 100_000 * 1000 // 250 * 15


# -- acting by planning, the SAC actor's candidates in the population ---------------------------

PLAN = dataclasses.replace(TINY, act="plan", policy_share=0.25,
                           planner=PlannerConfig(name="icem", horizon=4, population=16, elites=4,
                                                 iterations=1))  # fmt: skip


@pytest.fixture(scope="module")
def planning():
    """Two iterations acting by iCEM, one iteration a plan (the random one, then one planned
    chunk)."""
    mbpo = MBPO(bounded_point_mass(), PLAN)
    state = mbpo.init(jax.random.PRNGKey(0))
    rows = []
    for _ in range(2):
        state, m = mbpo.iterate(state)
        rows.append(m)
    return mbpo, state, rows


def test_planning_takes_the_policy_share_of_the_population_and_counts_its_plans(planning,
                                                                              trained):  # fmt: skip
    mbpo, state, rows = planning
    # 4 of the 16 candidates are the actor's, the sampled population 12
    assert mbpo.plan.n_policy == 4 and mbpo.plan.planner_cfg.population == 12
    assert np.isnan(rows[0]["policy_plans"])  # uniform steps: no plan
    assert 0.0 <= rows[1]["policy_plans"] <= 1.0 and rows[1]["learned"] == F
    assert all(np.isnan(m["policy_plans"]) for m in trained[4])  # acting with the actor
    # the chunk's actor state is the planner's warm start: [H, A]
    assert state.envs.actor.mean.shape == (1, 4, 1)


def test_the_actors_candidate_without_noise_is_its_mean_rollout_through_the_elites(planning):
    mbpo, state, _ = planning
    quiet = MBPO(bounded_point_mass(), dataclasses.replace(PLAN, policy_noise=0.0))
    obs = jnp.asarray([0.3, -0.2])
    extra = jax.jit(quiet.plan.candidates)(state.params, state.elites, state.sac.actor,
                                           jax.random.PRNGKey(5), obs)  # fmt: skip
    assert extra.shape == (4, 4, 1)
    sub = jax.tree.map(lambda x: x[state.elites], state.params)

    def step(o, _):
        a = nets.squashed_mode(state.sac.actor(o)[:1], (-1.0,), (1.0,))
        nxt = jax.vmap(lambda p: mbpo.model.predict(p, o, a).mean)(sub).mean(0)
        return nxt, a

    want = jax.jit(lambda o: jax.lax.scan(step, o, None, length=4)[1])(obs)
    for row in np.asarray(extra):
        np.testing.assert_allclose(row, np.asarray(want), rtol=1e-4, atol=1e-5)


def test_a_new_actor_and_critic_compile_nothing(planning):
    mbpo, state, _ = planning
    fresh = mbpo.sac.init(jax.random.PRNGKey(9))
    state = state._replace(sac=state.sac._replace(actor=fresh.actor, critic=fresh.critic))
    with count_compiles() as compiles:
        state, m = mbpo.train_chunk(state)
        jax.block_until_ready(m)
    assert compiles == [] and mbpo.train_chunk._cache_size() == 1
    assert 0.0 <= float(m["policy_plans"]) <= 1.0


def test_bad_planning_settings_are_refused():
    with pytest.raises(ValueError, match="needs act plan"):
        MBPOConfig(policy_share=0.25)
    with pytest.raises(ValueError, match=re.escape("policy share must be in [0, 1)")):
        MBPOConfig(act="plan", policy_share=1.0)
    with pytest.raises(ValueError, match="sampling planner"):
        MBPOConfig(act="plan", policy_share=0.2, planner=PlannerConfig(name="random"))
    with pytest.raises(ValueError, match="unknown act 'mpc'"):
        MBPOConfig(act="mpc")
    with pytest.raises(ValueError, match="execute best"):
        MBPOConfig(act="plan", policy_share=0.2, planner=PlannerConfig(execute="mean"))


# -- the command ------------------------------------------------------------------------------

CLI = ["--task", "point-mass", "--sac.hidden", "16", "--sac.batch-size", "32",
       "--sac.buffer-capacity", "1000", "--ensemble.members", "3", "--ensemble.hidden", "16",
       "--fitting.elites", "2", "--fitting.max-epochs", "3", "--epoch-length", "50",
       "--model-train-freq", "50", "--rollout-batch-size", "20", "--rollout-schedule", "0", "2",
       "1", "3", "--updates-per-step", "2", "--init-steps", "50", "--eval-every", "100",
       "--quiet"]  # fmt: skip
COMPARED = tuple(k for k in FIELDS if k != "wall_s")


def one_line_error(capsys, argv):
    capsys.readouterr()
    code = main(["train", "mbpo", *argv])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert code == 2 and len(err) == 1 and err[0].startswith("mbrax: error: "), err
    return err[0]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("mbpo") / "run"
    assert main(["train", "mbpo", *CLI, "--steps", "200", "--out", str(out)]) == 0
    return out


def test_the_run_directory_and_its_rows(reference):
    rows = metrics_rows(reference)
    assert list(rows[0]) == list(FIELDS)
    assert [int(r["env_steps"]) for r in rows] == [100, 200]
    assert [int(r["refits"]) for r in rows] == [1, 3]
    assert [int(r["rollout_length"]) for r in rows] == [1, 3]  # refits at 50, 100, 150
    assert [int(r["updates"]) for r in rows] == [100, 300]
    assert int(rows[1]["model_buffer_size"]) > int(rows[0]["model_buffer_size"]) > 0
    for r in rows:
        for k in ("return", "model_loss", "critic_loss", "wall_s"):
            assert np.isfinite(float(r[k])), k
    cfg = json.loads((reference / "config.json").read_text())
    assert cfg["algo"] == "mbpo" and cfg["mbpo"]["rollout_schedule"] == [0, 2, 1, 3]
    with np.load(reference / LATEST) as z:
        layout = json.loads(z["__header__"].tobytes().decode())["layout"]
    for path in (".sac.buffer.data.obs", ".model_buffer.data.next_obs", ".sac.actor_opt",
                 ".elites", ".key", ".envs.task.x", ".refits"):  # fmt: skip
        assert any(k.startswith(path) for k in layout), path
    assert any(k.startswith(".params.net.layers") for k in layout)


def test_a_short_run_extended_by_resume_gives_the_uninterrupted_rows(tmp_path, reference):
    out = tmp_path / "run"
    assert main(["train", "mbpo", *CLI, "--steps", "100", "--out", str(out)]) == 0
    assert main(["train", "mbpo", "--resume", str(out), "--steps", "200", "--quiet"]) == 0
    assert_same_rows(metrics_rows(out), metrics_rows(reference), COMPARED)


def test_resume_to_fewer_steps_is_refused(tmp_path, reference, capsys):
    out = tmp_path / "run"
    shutil.copytree(reference, out)
    line = one_line_error(capsys, ["--resume", str(out), "--steps", "100"])
    assert "it has 200 already" in line, line


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["--real-ratio", "1.5"], "real ratio must be in [0, 1]"),
        (["--rollout-schedule", "3", "1", "1", "2"], "rollout schedule needs"),
        (["--init-steps", "30"], "init steps (30) must be a non-negative multiple"),
        (["--steps", "120"], "--steps (120) must be a multiple of --model-train-freq"),
        (["--termination", "model"], "needs an ensemble with a termination head"),
        (["--termination", "oracle"], "unknown termination 'oracle'"),
        (["--sac.n-envs", "2"], "MBPO steps one environment"),
        (["--epoch-length", "10"], "must hold one batch of rollouts"),
        (["--preset", "ant"], "unknown preset 'ant'"),
        (["--task", "Acrobot-v1"], "no JAX reward registered for Gymnasium id 'Acrobot-v1'"),
        (["--task", "Pendulum-v1", "--act", "plan"], "act plan needs a built-in pure-JAX task"),
        (["--updates-per-step", "x"], "--updates-per-step"),
        (["--obs", "pixels"], "unknown obs 'pixels'; choose one of: state"),
        (["--policy-share", "0.25"], "a policy share seeds the planner: it needs act plan"),
        (["--act", "plan", "--policy-share", "1"], "policy share must be in [0, 1)"),
        (["--act", "plan", "--policy-share", "0.001"], "gives no candidate of the population"),
        (["--act", "mpc"], "unknown act 'mpc'"),
    ],
)
def test_a_bad_value_is_one_line_and_status_2(tmp_path, capsys, argv, fragment):
    out = tmp_path / "never"
    line = one_line_error(capsys, [*CLI, *argv, "--out", str(out)])
    assert fragment in line, line
    assert not out.exists()


def test_a_preset_sets_the_defaults_that_flags_override(tmp_path):
    from mbrax.cli.mbpo import parse_args

    args = parse_args(["--preset", "inverted-pendulum", "--updates-per-step", "3"])
    assert args.preset == "inverted-pendulum" and args.mbpo.epoch_length == 250
    assert args.mbpo.updates_per_step == 3 and args.mbpo.rollout_batch_size == 100_000
    assert args.mbpo.sac.target_entropy == -0.05
