"""iLQR-MPC swings the cart-pole up through the true and through an identified model."""

import csv

import jax
import numpy as np
import pytest

from mbrax import tasks
from mbrax.algos.ilqr_mpc import ILQRMPC, ILQRConfig
from mbrax.cli import main
from mbrax.tasks.pendulum import pendulum_swingup


def _balanced(xs: np.ndarray, steps: int) -> dict:
    """The worst deviations from the balanced cart-pole (theta = pi, p = 0, at rest) over the
    last ``steps`` states of ``xs [T, 4]``: the swing-up task's goal, read from the states."""
    last = xs[-steps:]
    return {
        "angle": float(np.max(np.abs(np.angle(np.exp(1j * (last[:, 2] - np.pi)))))),
        "position": float(np.max(np.abs(last[:, 0]))),
        "speed": float(np.max(np.abs(last[:, [1, 3]]))),
    }


# Balanced: the pole within 0.05 rad of upright and the cart within 5 cm of the centre (so
# the tip is within 8 cm of the goal, a reward of at least 0.97 per step), velocities below
# 0.1 (m/s, rad/s), for the whole second half of the episode (100 steps, 5 s).
BALANCE = {"angle": 0.05, "position": 0.05, "speed": 0.1}


def _assert_balanced(xs):
    dev = _balanced(xs, 100)
    assert all(dev[k] < BALANCE[k] for k in BALANCE), dev


def test_identified_model_from_a_few_hundred_random_transitions_swings_up():
    agent = ILQRMPC(tasks.make("cartpole-swingup"), ILQRConfig(model="identified"), seed=0)
    row = agent.run_episode()
    assert row["env_steps"] == 500  # 300 excitation steps, then one 200-step episode
    # the guess started 40% off; identification from the random steps is close to exact
    assert max(abs(e) for e in agent.param_errors().values()) < 5e-3
    # data aggregation: the episode's transitions join the data for the next fit
    assert len(agent.data) == 2
    xs, us = agent.data[-1]
    assert xs.shape == (201, 4) and us.shape == (200, 1)
    assert abs(xs[0, 2]) < 0.1  # it starts hanging down
    _assert_balanced(xs)


def test_true_model_swings_up_and_balances():
    agent = ILQRMPC(tasks.make("cartpole-swingup"), ILQRConfig(model="true"), seed=1)
    agent.run_episode()
    xs, _ = agent.data[-1]
    assert abs(xs[0, 2]) < 0.1
    _assert_balanced(xs)


def test_config_and_task_checks():
    with pytest.raises(ValueError, match="horizon"):
        ILQRConfig(horizon=0)
    with pytest.raises(ValueError, match="ilqr supports"):
        ILQRMPC(tasks.make_gym_task("Pendulum-v1"), ILQRConfig())


def test_a_task_without_an_ilqr_cost_is_refused():
    with pytest.raises(ValueError, match="iLQR cost"):
        ILQRMPC(tasks.make("cartpole-swingup")._replace(ilqr_cost=None), ILQRConfig())


def _same(a, b) -> bool:
    """Two pytrees of one structure with bitwise equal leaves."""
    (la, ta), (lb, tb) = jax.tree.flatten(a), jax.tree.flatten(b)
    if ta != tb:
        return False
    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb, strict=True))


def test_iterate_is_a_function_of_the_state():
    """Same state in, same state out, the input left as it was; the data buffer holds the
    excitation run and every episode."""
    cfg = ILQRConfig(model="identified", horizon=10, iterations=2, excitation_steps=60)
    agent = ILQRMPC(pendulum_swingup(episode_len=30), cfg, seed=0)
    s0 = agent.state
    kept0 = jax.tree.map(np.array, s0)
    s1, row1 = agent.iterate(s0)  # excitation, identification, episode
    s1b, row1b = agent.iterate(s0)
    kept1 = jax.tree.map(np.array, s1)
    s2, row2 = agent.iterate(s1)  # refit on all data, episode
    assert agent.state is s0
    assert _same(s0, kept0) and _same(s1, kept1) and _same(s1, s1b)
    timing = ("plan_ms", "fit_s", "episode_s")
    assert {k: v for k, v in row1.items() if k not in timing} == {
        k: v for k, v in row1b.items() if k not in timing
    }
    assert int(s1.data.size) == 60 + 30 and int(s2.data.size) == 60 + 2 * 30
    assert (row1["env_steps"], row2["env_steps"], int(s2.episode)) == (90, 120, 2)
    agent.state = s2
    runs = agent.data
    assert [us.shape[0] for _, us in runs] == [60, 30, 30]
    assert all(xs.shape == (us.shape[0] + 1, 2) for xs, us in runs)
    # consecutive transitions of a run chain: each next state is the next step's state
    d = s2.data
    np.testing.assert_array_equal(np.asarray(d.x)[61:90], np.asarray(d.x_next)[60:89])


def test_train_ilqr_cli(tmp_path, capsys):
    out = tmp_path / "run"
    # 3 s of look-ahead: the torque limit is below m g l, so the swing-up takes a few pumps
    assert main(["train", "ilqr", "--task", "pendulum-swingup", "--episodes", "1", "--quiet",
                 "--horizon", "60", "--out", str(out)]) == 0  # fmt: skip
    text = capsys.readouterr().out
    for name in ("config.json", "metrics.csv", "learning_curve.png", "sysid.txt"):
        assert (out / name).exists()
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    assert len(rows) == 1 and int(rows[0]["env_steps"]) == 500
    # Each step earns at most 1, and at most exp(-2) while the pendulum is not above the
    # horizontal (tip at distance >= sqrt(2) l from the goal); hanging still earns exp(-4)
    # (a return of 3.7). A return of 80 needs n >= (80 - 200 e^-2) / (1 - e^-2) = 62 steps
    # (3 s) above the horizontal: the pendulum was swung up and kept there. (How many pumps the
    # swing-up takes depends on the start state: 75 to 125 steps up over seeds 0-5.)
    ret = float(rows[0]["return"])
    assert ret >= 80.0, rows[0]
    # The printed table: the model is the simulator's own equations and integrator (RK4, two
    # substeps) and the data are noise-free, so only the float32 rounding of the recorded
    # states (relative 6e-8) separates the estimates from the truth; 1e-4 relative bounds it
    # with room for the conditioning (the printed scaled condition number is about 2).
    table = {ln.split()[0]: ln.split() for ln in text.splitlines() if ln.split()}
    for name, true in (("mass", 1.0), ("length", 1.0), ("damping", 0.05)):
        _, est, se, rel, true_txt, err = table[name]
        assert float(true_txt) == true, table[name]
        assert abs(float(est) - true) <= 1e-4 * true, table[name]
        assert abs(float(err.rstrip("%"))) <= 1e-2, table[name]  # percent
        assert 0.0 < float(se) <= 1e-4 * true and float(rel.rstrip("%")) <= 1e-2, table[name]
    assert (out / "sysid.txt").read_text().splitlines()[0] in text
