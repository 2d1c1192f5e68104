"""ME-TRPO: the improvement-ratio stopping rule (on hand-made returns and inside the jitted
policy phase), PPO's clipped objective and its gradient, GAE, fictitious trajectories through
random members, one compiled program per stage, and `mbrax train metrpo` (resume gives the
uninterrupted rows; bad input is one line and status 2, nothing written)."""

import dataclasses
import json
import shutil
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import assert_same_rows, metrics_rows
from mbrax import tasks
from mbrax.algos.metrpo import (
    METRPO,
    add_valid,
    gae,
    members_needed,
    ppo_clip_objective,
    stop_index,
    stop_rule_init,
    stop_rule_update,
)
from mbrax.algos.metrpo_config import METRPOConfig
from mbrax.cli import main
from mbrax.cli.metrpo import FIELDS, make_iterate, parse_args
from mbrax.cli.metrpo import _write_metrics as write_metrics
from mbrax.data.buffer import buffer_init
from mbrax.models.ensemble import ModelConfig
from mbrax.models.fit import FitConfig
from mbrax.runs.checkpoint import LATEST
from mbrax.types import Transition

TINY = METRPOConfig(
    ensemble=ModelConfig(kind="deterministic", members=2, hidden=(16,)),
    fitting=FitConfig(max_epochs=3),
    policy_hidden=(16,),
    value_hidden=(16,),
    rollouts=8,
    horizon=12,
    ppo_epochs=2,
    minibatches=2,
    validate_every=2,
    validation_rollouts=4,
    patience=2,
    max_policy_iters=8,
    buffer_capacity=500,
    start_capacity=20,
)


# -- the stopping rule ------------------------------------------------------------------------


def improving(prev: np.ndarray, n: int) -> np.ndarray:
    """Returns of 10 members of which exactly the first ``n`` beat ``prev``."""
    out = prev - 1.0
    out[:n] = prev[:n] + 1.0
    return out


def sequence(counts) -> np.ndarray:
    rows = [np.zeros(10, np.float32)]
    for n in counts:
        rows.append(improving(rows[-1].copy(), n))
    return np.stack(rows)


def test_the_rule_stops_after_patience_validations_in_a_row_below_the_threshold():
    # 10 members at 0.7: 7 improving is enough (not below), 6 is not
    assert members_needed(0.7, 10) == 7 and members_needed(0.7, 5) == 4
    seq = sequence([8, 6, 7, 5, 6, 9])  # below at validations 2, 4, 5
    assert stop_index(seq, 0.7, patience=1) == 2
    assert stop_index(seq, 0.7, patience=2) == 5  # 4 and 5 in a row; 2 was reset by 3
    assert stop_index(seq, 0.7, patience=3) is None
    assert stop_index(sequence([10, 10, 10]), 1.0, patience=1) is None
    assert stop_index(sequence([10, 9]), 1.0, patience=1) == 2
    # the ratio is the share of members whose return rose, and equal is not a rise
    rule = stop_rule_init(jnp.zeros(10))
    rule, ratio = stop_rule_update(rule, jnp.asarray(improving(np.zeros(10), 3)), 0.7, 2)
    assert float(ratio) == pytest.approx(0.3) and int(rule.streak) == 1
    _, ratio = stop_rule_update(rule, rule.prev, 0.7, 2)
    assert float(ratio) == 0.0


# -- PPO and GAE ------------------------------------------------------------------------------


def test_the_clipped_objective_is_its_definition_and_has_no_gradient_outside_the_clip():
    eps = 0.2
    ratio = np.array([0.5, 0.7, 0.9, 1.0, 1.1, 1.3, 1.5, 0.5, 0.9, 1.1, 1.5], np.float32)
    adv = np.array([1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, -2.0, -2.0, -2.0, -2.0], np.float32)
    old = np.random.default_rng(0).normal(size=ratio.shape).astype(np.float32)
    logp = old + np.log(ratio)
    want = np.mean(np.minimum(ratio * adv, np.clip(ratio, 1 - eps, 1 + eps) * adv))
    got = float(ppo_clip_objective(jnp.asarray(logp), jnp.asarray(old), jnp.asarray(adv), eps))
    assert got == pytest.approx(want, rel=1e-5)
    g = np.asarray(jax.grad(lambda lp: ppo_clip_objective(lp, old, adv, eps))(jnp.asarray(logp)))
    # clipped in the direction the advantage pushes: no gradient
    dead = ((adv > 0) & (ratio > 1 + eps)) | ((adv < 0) & (ratio < 1 - eps))
    assert dead.sum() == 3
    np.testing.assert_array_equal(g[dead], 0.0)
    # elsewhere (inside the range, or outside it the other way) d/dlogp = ratio * adv / N
    np.testing.assert_allclose(g[~dead], (ratio * adv)[~dead] / len(ratio), rtol=1e-5)
    # weights: a masked mean
    w = (np.arange(len(ratio)) % 2).astype(np.float32)
    got_w = float(ppo_clip_objective(logp, old, adv, eps, w))
    surr = np.minimum(ratio * adv, np.clip(ratio, 1 - eps, 1 + eps) * adv)
    assert got_w == pytest.approx(float(np.sum(surr * w) / w.sum()), rel=1e-5)


def test_gae_against_its_recursion():
    rng = np.random.default_rng(1)
    t, b, gamma, lam = 6, 3, 0.9, 0.8
    r, v, vn = (rng.normal(size=(t, b)).astype(np.float32) for _ in range(3))
    cont = np.ones((t, b), np.float32)
    cont[-1] = 0.0
    cont[2, 1] = 0.0  # trajectory 1 terminates at step 2
    adv, ret = gae(jnp.asarray(r), jnp.asarray(v), jnp.asarray(vn), jnp.asarray(cont), gamma, lam)
    want = np.zeros((t, b))
    acc = np.zeros(b)
    for i in reversed(range(t)):
        delta = r[i] + gamma * cont[i] * vn[i] - v[i]
        acc = delta + gamma * lam * cont[i] * acc
        want[i] = acc
    np.testing.assert_allclose(np.asarray(adv), want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(ret), want + v, rtol=1e-5, atol=1e-6)


def test_add_valid_appends_the_valid_transitions_in_order_around_the_ring():
    add = jax.jit(add_valid)
    f32 = np.float32

    def tr(v):
        n = len(v)
        z = np.zeros((n, 1), f32)
        return Transition(np.asarray(v, f32)[:, None], z, np.zeros(n, f32), z,
                          np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, np.int32))  # fmt: skip

    buf = add(buffer_init(4, 1, 1), tr([1, 2, 3]), np.array([True, False, True]))
    assert (int(buf.size), int(buf.ptr)) == (2, 2)
    buf = add(buf, tr([4, 5, 6]), np.array([True, True, True]))
    assert (int(buf.size), int(buf.ptr)) == (4, 1)
    np.testing.assert_array_equal(np.asarray(buf.data.obs)[:, 0], [6, 3, 4, 5])


def test_more_episodes_than_start_slots_keep_the_last_starts_one_a_slot():
    """5 episodes into 3 start slots keep the starts of episodes 2, 3, 4 (in ring order 3, 4,
    2), the same states a 5-slot ring holds in its slots 2-4. (Before, two episodes were written
    to one slot in one scatter, whose order XLA leaves to the backend.)"""
    point = tasks.make("point-mass")
    rings = []
    for cap in (5, 3):
        cfg = dataclasses.replace(TINY, episodes_per_iter=5, start_capacity=cap)
        metrpo = METRPO(point, cfg)
        state, _ = metrpo.collect(metrpo.init(jax.random.PRNGKey(1)))
        assert int(state.n_starts) == 5
        rings.append(np.asarray(state.starts))
    wide, narrow = rings
    assert len(np.unique(wide, axis=0)) == 5
    np.testing.assert_array_equal(narrow[[2, 0, 1]], wide[2:])


# -- fictitious trajectories and the loop -----------------------------------------------------


@pytest.fixture(scope="module")
def trained():
    """Two outer iterations on the point mass (50-step episodes)."""
    metrpo = METRPO(tasks.make("point-mass"), TINY)
    state = metrpo.init(jax.random.PRNGKey(0))
    infos = []
    for _ in range(2):
        state, info = metrpo.iterate(state)
        infos.append(info)
    caches = (metrpo.collect._cache_size(), metrpo.policy_phase._cache_size())
    return metrpo, state, infos, caches


def test_fictitious_trajectories_go_through_random_members(trained):
    """Two different members give a different trajectory than one member; two copies of one
    member give that member's trajectory; every step shares the batch out evenly and a
    trajectory's member changes along it."""
    metrpo, state, *_ = trained
    params, policy = state.params, state.policy
    start = metrpo.sample_starts(state, jax.random.PRNGKey(1), 8)
    key = jax.random.PRNGKey(2)
    imagine = jax.jit(metrpo.imagine)
    one = jax.tree.map(lambda x: x[:1], params)
    twice = jax.tree.map(lambda x: jnp.concatenate([x[:1], x[:1]]), params)
    t_two, t_one, t_twice = (imagine(p, policy, key, start) for p in (params, one, twice))
    np.testing.assert_allclose(np.asarray(t_twice.next_obs), np.asarray(t_one.next_obs),
                               rtol=1e-5, atol=1e-6)  # fmt: skip
    assert np.max(np.abs(np.asarray(t_two.next_obs) - np.asarray(t_one.next_obs))) > 1e-3
    members = np.asarray(t_two.member)  # [T, B]
    assert (members.sum(axis=1) == 4).all()  # 4 of the 8 through member 1 at every step
    assert all(len(set(members[:, j])) == 2 for j in range(8))
    np.testing.assert_array_equal(np.asarray(t_two.obs[1:]), np.asarray(t_two.next_obs[:-1]))
    np.testing.assert_array_equal(np.asarray(t_two.obs[0]), np.asarray(start))
    # each step of a trajectory is its member's prediction of it
    for j in range(2):
        p = jax.tree.map(lambda x: x[j], params)
        pick = members == j
        pred = jax.vmap(lambda o, a: metrpo.model.predict(p, o, a).mean)(
            t_two.obs[pick], t_two.action[pick])  # fmt: skip
        np.testing.assert_allclose(np.asarray(pred), np.asarray(t_two.next_obs)[pick],
                                   rtol=1e-5, atol=1e-5)  # fmt: skip
    # validation: a return per member, equal for equal members
    val = jax.jit(metrpo.validate)
    r_two, r_twice = val(params, policy, key, start), val(twice, policy, key, start)
    assert r_two.shape == (2,) and abs(float(r_two[0] - r_two[1])) > 1e-4
    assert float(r_twice[0]) == pytest.approx(float(r_twice[1]), rel=1e-5)
    assert float(r_twice[0]) == pytest.approx(float(r_two[0]), rel=1e-5)


def test_the_phase_follows_the_rule_and_the_cap_and_compiles_once(trained):
    metrpo, state, infos, caches = trained
    assert caches == (1, 1)
    assert int(state.iterations) == 2 and int(state.env_steps) == 2 * 50
    assert int(state.policy_iters) == sum(int(i["policy_iters"]) for i in infos)
    for info in infos:
        n = int(info["validations"])
        assert int(info["policy_iters"]) == n * TINY.validate_every <= TINY.max_policy_iters
        returns = np.asarray(info["member_returns"])[: n + 1]
        assert np.isfinite(returns).all()
        # the jitted loop stopped where the rule stops on its own validations, or at the cap
        stop = stop_index(returns, TINY.improvement_threshold, TINY.patience)
        if bool(info["stopped"]):
            assert stop == n
        else:
            assert stop is None and n == TINY.max_validations
        ratios = np.asarray(info["ratios"])[:n]
        np.testing.assert_allclose(ratios, np.mean(returns[1:] > returns[:-1], axis=1))
        assert float(info["improve_ratio"]) == pytest.approx(ratios[-1])
        assert np.isfinite(float(info["policy_loss"])) and np.isfinite(info["model_loss"])
    rets = np.asarray(metrpo.evaluate(state, jax.random.PRNGKey(0), 3))
    assert rets.shape == (3,) and np.isfinite(rets).all()


# -- the command ------------------------------------------------------------------------------

CLI = ["--task", "point-mass", "--ensemble.kind", "deterministic", "--ensemble.members", "2",
       "--ensemble.hidden", "16", "--fitting.max-epochs", "3", "--policy-hidden", "16",
       "--value-hidden", "16", "--rollouts", "8", "--horizon", "12", "--ppo-epochs", "2",
       "--minibatches", "2", "--validate-every", "2", "--validation-rollouts", "4",
       "--patience", "2", "--max-policy-iters", "8", "--buffer-capacity", "500",
       "--start-capacity", "20", "--quiet"]  # fmt: skip
COMPARED = tuple(k for k in FIELDS if k != "wall_s")


def one_line_error(capsys, argv):
    capsys.readouterr()
    code = main(["train", "metrpo", *argv])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert code == 2 and len(err) == 1 and err[0].startswith("mbrax: error: "), err
    return err[0]


@pytest.fixture(scope="module")
def resumed(tmp_path_factory):
    """A CLI run of 100 steps, extended by resume to 150 (the run directory the tests read)."""
    out = tmp_path_factory.mktemp("metrpo") / "run"
    assert main(["train", "metrpo", *CLI, "--steps", "100", "--out", str(out)]) == 0
    assert main(["train", "metrpo", "--resume", str(out), "--steps", "150", "--quiet"]) == 0
    return out


def test_the_run_directory_and_its_rows(resumed):
    rows = metrics_rows(resumed)
    assert list(rows[0]) == list(FIELDS)
    assert [int(r["env_steps"]) for r in rows] == [50, 100, 150]
    for r in rows:
        assert int(r["policy_iters"]) == 2 * int(r["validations"]) <= 8
        assert 0.0 <= float(r["improve_ratio"]) <= 1.0
        for k in ("return", "model_loss", "policy_loss", "value_loss", "wall_s"):
            assert np.isfinite(float(r[k])), k
    cfg = json.loads((resumed / "config.json").read_text())
    assert cfg["algo"] == "metrpo" and cfg["metrpo"]["improvement_threshold"] == 0.7
    with np.load(resumed / LATEST) as z:
        layout = json.loads(z["__header__"].tobytes().decode())["layout"]
    for path in (".buffer.data.obs", ".policy.log_std", ".policy_opt", ".value.layers",
                 ".starts", ".key", ".params.net.layers", ".iterations"):  # fmt: skip
        assert any(k.startswith(path) for k in layout), path


def test_a_short_run_extended_by_resume_gives_the_uninterrupted_rows(tmp_path, resumed, trained):
    """The resumed run's rows are those of an uninterrupted one: the CLI's iterations (seed 0)
    run in this process on the ``trained`` object (the CLI's config is TINY, so its compiled
    programs are reused), written as the CLI writes metrics.csv."""
    metrpo = trained[0]
    assert parse_args(CLI).metrpo == TINY and metrpo.config == TINY
    k_init, eval_key = jax.random.split(jax.random.PRNGKey(0))  # the CLI's seed 0
    recorder = types.SimpleNamespace(rows=[])
    iterate = make_iterate(metrpo, eval_key=eval_key, recorder=recorder)
    state = metrpo.init(k_init)
    for _ in range(3):  # 150 steps
        state, row = iterate(state)
        recorder.rows.append(row)
    write_metrics(tmp_path, recorder.rows)
    assert_same_rows(metrics_rows(resumed), metrics_rows(tmp_path), COMPARED)


def test_resume_to_fewer_steps_is_refused(tmp_path, resumed, capsys):
    out = tmp_path / "run"
    shutil.copytree(resumed, out)
    line = one_line_error(capsys, ["--resume", str(out), "--steps", "100"])
    assert "it has 150 already" in line, line


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["--improvement-threshold", "1.5"], "improvement threshold must be in [0, 1]"),
        (["--max-policy-iters", "7"], "must be a multiple of validate every"),
        (["--rollouts", "7"], "must be a multiple of the ensemble's members"),
        (["--patience", "0"], "patience must be positive"),
        (["--clip", "0"], "clip must be in (0, 1)"),
        (["--steps", "120"], "--steps (120) must be a multiple of an outer iteration's"),
        (["--task", "Pendulum-v1"], "train metrpo supports the built-in tasks"),
        (["--task", "cartpole-swingup-discrete"], "needs continuous actions"),
        (["--rollouts", "x"], "--rollouts"),
    ],
)
def test_a_bad_value_is_one_line_and_status_2(tmp_path, capsys, argv, fragment):
    out = tmp_path / "never"
    line = one_line_error(capsys, [*CLI, *argv, "--out", str(out)])
    assert fragment in line, line
    assert not out.exists()
