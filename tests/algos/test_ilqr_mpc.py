"""iLQR-MPC swings the cart-pole up through the true and through an identified model."""

import numpy as np
import pytest

from mbrax import tasks
from mbrax.algos.ilqr_mpc import ILQRMPC, ILQRConfig
from mbrax.cli import main

ORACLE = 180.8  # the sampling oracle's return on cartpole-swingup (BENCHMARKS.md)


def test_identified_model_from_a_few_hundred_random_transitions_swings_up():
    agent = ILQRMPC(tasks.make("cartpole-swingup"), ILQRConfig(model="identified"), seed=0)
    row = agent.run_episode()
    assert row["env_steps"] == 500  # 300 excitation steps, then one 200-step episode
    # the guess started 40% off; identification from the random steps is close to exact
    assert max(abs(e) for e in agent.param_errors().values()) < 5e-3
    assert row["return"] >= 0.85 * ORACLE, row
    # data aggregation: the episode's transitions join the data for the next fit
    assert len(agent.data) == 2


def test_true_model_reaches_ninety_percent_of_the_oracle():
    agent = ILQRMPC(tasks.make("cartpole-swingup"), ILQRConfig(model="true"), seed=1)
    assert agent.run_episode()["return"] >= 0.9 * ORACLE


def test_config_and_task_checks():
    with pytest.raises(ValueError, match="horizon"):
        ILQRConfig(horizon=0)
    with pytest.raises(ValueError, match="ilqr supports"):
        ILQRMPC(tasks.make_gym_task("Pendulum-v1"), ILQRConfig())


def test_train_ilqr_cli(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "ilqr", "--task", "pendulum-swingup", "--episodes", "1", "--quiet",
                 "--horizon", "30", "--out", str(out)]) == 0  # fmt: skip
    text = capsys.readouterr().out
    assert "mass" in text and "std error" in text
    for name in ("config.json", "metrics.csv", "learning_curve.png", "sysid.txt"):
        assert (out / name).exists()
    ret = float(open(out / "metrics.csv").read().splitlines()[1].split(",")[2])
    assert np.isfinite(ret)
