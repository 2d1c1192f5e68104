"""PILCO: the closed-form expected cost, moment-matching against particle rollouts, policy
search that lowers the predicted cost, and `mbrax train pilco` end to end."""

import csv
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbrax.algos.pilco import PILCO, PILCOConfig, bucket, optimise_policy
from mbrax.cli import main
from mbrax.moment_rollout import (
    cartpole_problem,
    expected_saturating_cost,
    propagate_mm,
    propagate_particles,
    state_cost,
    task_problem,
)
from mbrax.tasks.cartpole import cartpole_swingup
from mbrax.tasks.cartpole_track import cartpole_track, cartpole_track_terminal
from mbrax.tasks.pendulum import pendulum_swingup

H = 8  # short trials keep compilation and running cheap
# Adam and the linear controller compile faster than L-BFGS and the RBF network (the RBF
# moments are checked against Monte Carlo in tests/models/test_controllers.py)
TINY = ["--trials", "2", "--horizon", str(H), "--controller", "linear", "--optimizer", "adam",
        "--policy-iterations", "10", "--gp-iterations", "10", "--width", "1.0",
        "--quiet"]  # fmt: skip


# the Monte-Carlo estimates jitted: one compilation each instead of one per eager primitive
@jax.jit
def _tip_cost_mc(m, S):
    xs = m + jax.random.normal(jax.random.key(1), (100_000, 4)) @ jnp.linalg.cholesky(S).T
    tip = jnp.stack([xs[:, 0] + 0.6 * jnp.sin(xs[:, 2]), -0.6 * jnp.cos(xs[:, 2])], 1)
    d2 = jnp.sum((tip - jnp.array([0.0, 0.6])) ** 2, 1)
    return jnp.mean(1.0 - jnp.exp(-0.5 * d2 / 0.25**2))


@jax.jit
def _saturating_cost_mc(mu, Sig, W):
    zs = mu + jax.random.normal(jax.random.key(2), (100_000, 2)) @ jnp.linalg.cholesky(Sig).T
    mc = 1.0 - jnp.exp(-0.5 * jnp.einsum("ni,ij,nj->n", zs, W, zs))
    return mc.mean(), mc.std()


def test_expected_saturating_cost_against_monte_carlo():
    prob = cartpole_problem(width=0.25)
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        for m in (jnp.array([0.1, 0.0, 3.0, 0.2]), jnp.array([-0.2, 0.5, 2.0, -1.0])):
            A = 0.2 * rng.standard_normal((4, 4))
            S = jnp.asarray(A @ A.T + 0.01 * np.eye(4))
            c = jax.jit(state_cost, static_argnums=0)(prob, m, S)
            mc = float(_tip_cost_mc(m, S))
            # [p, sin, cos] is treated as Gaussian (PILCO's approximation): close, not exact
            assert abs(float(c) - mc) < 0.02, (float(c), mc)
        # exact for a Gaussian argument: a generic W, full rank in 2-D
        mu, Sig = jnp.array([0.3, -0.1]), jnp.array([[0.2, 0.05], [0.05, 0.1]])
        W = jnp.array([[2.0, 0.3], [0.3, 1.0]])
        mc_mean, mc_std = _saturating_cost_mc(mu, Sig, W)
        c = jax.jit(expected_saturating_cost)(mu, Sig, jnp.zeros(2), W)
        assert abs(float(c) - float(mc_mean)) < 5 * float(mc_std) / np.sqrt(1e5)


def test_bucket_sizes_are_powers_of_two():
    assert [bucket(n, 64) for n in (1, 64, 65, 200, 256, 257)] == [64, 64, 128, 256, 256, 512]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("pilco") / "run"
    assert main(["train", "pilco", "--out", str(out), *TINY]) == 0
    return out


def test_train_pilco_writes_the_run_directory(run_dir):
    from mbrax.models.moment_matching import pair_weights
    from mbrax.policies.controllers import LinearController

    cfg = json.loads((run_dir / "config.json").read_text())
    assert cfg["algo"] == "pilco" and cfg["task_spec"]["dt"] == 0.1
    rows = list(csv.DictReader(open(run_dir / "metrics.csv")))
    assert [int(r["episode"]) for r in rows] == [1, 2]
    assert [int(r["env_steps"]) for r in rows] == [H, 2 * H]
    assert np.isnan(float(rows[0]["predicted_cost"]))  # the random trial
    assert int(rows[0]["policy_steps"]) == 0 and int(rows[1]["policy_steps"]) > 0
    trials = json.loads((run_dir / "trials.json").read_text())
    assert trials[1]["predicted_cost"] == float(rows[1]["predicted_cost"])
    assert (run_dir / "learning_curve.png").stat().st_size > 0
    saved = np.load(run_dir / "pilco.npz")
    assert saved["X"].shape == (2 * H, 6) and saved["ctrl_W"].shape == (1, 5)
    # The logged prediction of trial 2 is the moment-matching mean cost of the kept controller
    # (the one saved: trial 2 is the last) through the GP fitted on the random trial's data.
    # The GP is refit from the saved data with the same settings (the fit is deterministic),
    # the cost recomputed by the same moment-matching rollout; the controller before the
    # search is the seed's initial one (the CLI's seed is 0).
    pcfg = PILCOConfig(trials=2, controller="linear", optimizer="adam", policy_iterations=10,
                       gp_iterations=10, width=1.0)  # fmt: skip
    agent = PILCO(cartpole_swingup(dt=0.1, episode_len=H), pcfg, seed=0)
    agent.X, agent.Y = saved["X"][:H], saved["Y"][:H]
    gp = agent.fit_model()
    with jax.enable_x64(True):
        kept = LinearController(jnp.asarray(saved["ctrl_W"]), jnp.asarray(saved["ctrl_b"]))
        # the mean of propagate_mm's costs, compiled once by the run above
        pred, before = agent._predicted(gp, kept), agent._predicted(gp, agent.ctrl)
        # rounding: the largest cancellation is E[var] = sf^2 - tr(K^-1 Q) over the n x n data
        # pairs, each term up to |W|max sf^2 with float64 eps; ten times that per step, H steps
        w_max = float(jnp.max(jnp.abs(pair_weights(gp))))
        sf2 = float(jnp.max(jnp.exp(2 * gp.log_sf)))
    tol = 10 * H * H**2 * np.finfo(np.float64).eps * w_max * max(sf2, 1.0)
    assert abs(float(rows[1]["predicted_cost"]) - pred) <= tol, (rows[1], pred, tol)
    # the search keeps its best iterate, the start included, and it made progress
    assert pred < before - tol, (pred, before)


def test_policy_search_lowers_the_predicted_cost_and_particles_agree(run_dir):
    """Same shapes and options as the CLI run above, so the compiled search is reused."""
    task = cartpole_swingup(dt=0.1, episode_len=H)
    # a wide cost: in 0.8 s the pole cannot come near the top, and the 0.25 m cost is flat there
    cfg = PILCOConfig(trials=2, controller="linear", optimizer="adam", policy_iterations=10,
                      gp_iterations=10, width=1.0)  # fmt: skip
    # the GP of the CLI run's random trial (saved), searched from another seed's controller
    agent = PILCO(task, cfg, seed=1)
    saved = np.load(run_dir / "pilco.npz")
    agent.X, agent.Y = saved["X"][:H], saved["Y"][:H]
    agent.fit_model()
    with jax.enable_x64(True):
        before = agent.predicted_cost()
        ctrl, vals = optimise_policy(agent.prob, agent.gp, agent.ctrl, agent.m0, agent.S0,
                                     horizon=H, iterations=10, method="adam", lr=0.01)  # fmt: skip
        agent.ctrl = ctrl
        after = agent.predicted_cost()
        taken = np.asarray(vals)[~np.isnan(vals)]
        assert taken.size > 0 and np.all(np.isfinite(taken)), vals
        assert after < before - 1e-3, (before, after)
        # it stops once `patience` steps in a row gained less than `tol` (here: any gain; the
        # first step counts as a gain)
        _, vals = optimise_policy(agent.prob, agent.gp, agent.ctrl, agent.m0, agent.S0,
                                  horizon=H, iterations=10, method="adam", lr=0.01, patience=2,
                                  tol=1.0)  # fmt: skip
        assert int(np.sum(~np.isnan(np.asarray(vals)))) == 1 + 2, vals
        # the moment-matching prediction of states and cost agrees with 2000 particles
        ms, Ss, costs = jax.jit(propagate_mm, static_argnums=(0, 5))(
            agent.prob, agent.gp, ctrl, agent.m0, agent.S0, H
        )
        xs, pc = jax.jit(propagate_particles, static_argnums=(0, 6, 7))(
            agent.prob, agent.gp, ctrl, jax.random.key(0), agent.m0, agent.S0, H, 2000
        )
        # means within a fifth of the predicted std (moment matching is an approximation:
        # exact per stage, Gaussian between stages), plus 5 Monte-Carlo standard errors
        sd = jnp.sqrt(jnp.diagonal(Ss, axis1=1, axis2=2))
        assert bool(jnp.all(jnp.abs(xs.mean(1) - ms) < 0.2 * sd + 5 * sd / np.sqrt(2000)))
        np.testing.assert_allclose(xs.std(1), sd, rtol=0.25, atol=1e-3)
        assert abs(float(costs.mean()) - float(pc.mean())) < 0.03
    # the applied policy differs from random actions and keeps within the bounds
    tr = agent.apply()
    assert np.all(np.abs(tr.u) <= 1.0) and np.std(tr.u) > 1e-3


def _same(a, b) -> bool:
    """Two pytrees of one structure with bitwise equal leaves."""
    (la, ta), (lb, tb) = jax.tree.flatten(a), jax.tree.flatten(b)
    if ta != tb:
        return False
    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb, strict=True))


def test_iterate_is_a_function_of_the_state(run_dir):
    """Same state in, same state out, the input left as it was (the CLI run's shapes and
    options, so the compiled fit and search are reused)."""
    cfg = PILCOConfig(trials=2, controller="linear", optimizer="adam", policy_iterations=10,
                      gp_iterations=10, width=1.0)  # fmt: skip
    agent = PILCO(cartpole_swingup(dt=0.1, episode_len=H), cfg, seed=0)
    s0 = agent.state
    kept0 = jax.tree.map(np.array, s0)
    s1, row1 = agent.iterate(s0)  # the random trial
    kept1 = jax.tree.map(np.array, s1)
    s2, row2 = agent.iterate(s1)  # fit, search, trial
    s2b, row2b = agent.iterate(s1)
    assert agent.state is s0  # iterate leaves the object's state alone too
    assert _same(s0, kept0) and _same(s1, kept1)
    assert _same(s2, s2b)
    timing = ("fit_s", "policy_s", "episode_s")
    assert {k: v for k, v in row2.items() if k not in timing} == {
        k: v for k, v in row2b.items() if k not in timing
    }
    assert int(s1.n) == H and int(s2.n) == 2 * H and int(s2.trial) == 2 and s1.gp is None
    assert row1["episode"] == 1 and row2["episode"] == 2 and row2["env_steps"] == 2 * H
    # the run on the object is the same iteration (same seed, same trials as the CLI run)
    saved = np.load(run_dir / "pilco.npz")
    np.testing.assert_array_equal(np.asarray(s2.X)[: 2 * H], saved["X"])
    np.testing.assert_array_equal(np.asarray(s2.ctrl.W), saved["ctrl_W"])


def test_the_pilco_problem_is_the_tasks():
    assert task_problem(cartpole_swingup(), 0.3) == cartpole_problem(0.3)
    assert task_problem(cartpole_track(), 0.3) == cartpole_problem(0.3)
    for task in (pendulum_swingup(), cartpole_track_terminal()):
        with pytest.raises(ValueError, match="needs a task with a PILCO problem"):
            PILCO(task, PILCOConfig())


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["--task", "pendulum-swingup"], "pilco supports"),
        (["--trials", "1", "--random-trials", "1"], "random trials"),
        (["--horizon", "0"], "horizon"),
    ],
)
def test_train_pilco_user_mistakes_are_one_line(tmp_path, capsys, args, fragment):
    code = main(["train", "pilco", "--out", str(tmp_path / "r"), "--quiet", *args])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1 and lines[0].startswith("mbrax: error: "), err
    assert fragment in lines[0], lines[0]
    assert not (tmp_path / "r" / "config.json").exists()
