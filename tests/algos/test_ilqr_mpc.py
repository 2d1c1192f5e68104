"""iLQR-MPC swings the cart-pole up through the true and through an identified model."""

import csv

import numpy as np
import pytest

from mbrax import tasks
from mbrax.algos.ilqr_mpc import ILQRMPC, ILQRConfig
from mbrax.cli import main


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
