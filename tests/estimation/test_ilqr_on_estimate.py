"""iLQR-MPC on the estimate: `train ilqr --obs positions --estimator ...` plans from the
belief's mean, its data are the estimates, and the estimates track the true state."""

import csv

import numpy as np

from mbrax import tasks
from mbrax.algos.ilqr_mpc import ILQRMPC, ILQRConfig
from mbrax.cli import main

NOISE = 0.01


def test_ilqr_on_the_ekf_of_the_identified_model_tracks_the_cartpole():
    task = tasks.make("cartpole-swingup", obs="positions", obs_noise=NOISE, episode_len=40)
    cfg = ILQRConfig(model="identified", estimator="ekf", horizon=10, iterations=2,
                     excitation_steps=100)  # fmt: skip
    agent = ILQRMPC(task, cfg, seed=0)
    row = agent.run_episode()
    xs, us = agent.data[-1]
    assert xs.shape == (41, 4) and us.shape == (40, 1)
    rmse = [row[f"estimate_rmse_{i}"] for i in range(4)]
    # the measured position and angle within the measurement noise (the filter averages it)
    assert rmse[0] < NOISE and rmse[2] < NOISE, rmse
    # the velocities better than finite differences of the measurements, sqrt(2) noise / dt
    fd = np.sqrt(2) * NOISE / task.spec.dt
    assert rmse[1] < fd / 2 and rmse[3] < fd / 2, rmse
    # the episode's data are the estimates (the true states differ from them by the error)
    _, _, _, x_true = agent._episode_fn(agent.params, agent.key)
    assert not np.allclose(agent._episode_fn(agent.params, agent.key)[1], x_true)


def test_train_ilqr_from_positions_and_its_errors(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "ilqr", "--obs", "positions", "--obs-noise", "0.01", "--estimator", "ukf",
          "--model", "true", "--episodes", "1", "--horizon", "5", "--iterations", "1",
          "--out", str(out), "--quiet"]) == 0  # fmt: skip
    row = next(csv.DictReader(open(out / "metrics.csv")))
    assert float(row["estimate_rmse_2"]) < NOISE
    for argv, msg in [
        (["--obs", "positions", "--obs-noise", "0.01"], "choose an estimator"),
        (["--estimator", "pf"], "partially observed"),
        (["--obs", "positions", "--estimator", "ekf"], "measurement noise"),
        (["--obs", "positions", "--obs-noise", "-1", "--estimator", "ekf"], "must be >= 0"),
    ]:
        assert main(["train", "ilqr", "--out", str(tmp_path / "x"), "--quiet", *argv]) == 2
        assert msg in capsys.readouterr().err
