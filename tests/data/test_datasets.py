"""Minari datasets: export a run's data, import it back, fit a model offline, start from it."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

from mbrax.cli import main
from mbrax.data import buffer_add, buffer_init
from mbrax.data.buffer import load_buffer
from mbrax.data.datasets import export_minari, import_minari
from mbrax.types import Transition


@pytest.fixture(autouse=True)
def minari_home(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))


def fake_episode(ep, length, terminated_at=None):
    t = jnp.arange(length, dtype=jnp.float32) + 100 * ep
    obs = jnp.stack([t, -t], 1)
    term = jnp.zeros(length, bool)
    if terminated_at is not None:
        term = term.at[terminated_at].set(True)
    next_obs = jnp.stack([t + 1, -(t + 1)], 1)  # continues into the next step's obs
    return Transition(obs, t[:, None] / 1000, t / 10, next_obs, term,
                      jnp.zeros(length, bool).at[-1].set(terminated_at is None),
                      jnp.full(length, ep, jnp.int32))  # fmt: skip


def test_export_then_import_gives_the_same_transitions():
    buf = buffer_init(40, 2, 1)
    buf = buffer_add(buf, fake_episode(0, 10))
    buf = buffer_add(buf, fake_episode(1, 7, terminated_at=6))
    buf = buffer_add(buf, fake_episode(2, 12))
    ds = export_minari(buf, "test/fake/data-v0", act_low=[-1.0], act_high=[1.0])
    assert ds.total_episodes == 3 and ds.total_steps == 29
    back, info = import_minari("test/fake/data-v0")
    assert int(back.size) == 29 and info["obs_dim"] == 2 and info["act_dim"] == 1
    n = 29
    for a, b in zip(buf.data, back.data, strict=True):
        np.testing.assert_allclose(np.asarray(a)[:n], np.asarray(b)[:n])


def test_import_of_an_unknown_dataset_is_a_clear_error():
    with pytest.raises(ValueError, match="no local Minari dataset 'nope/x-v0'"):
        import_minari("nope/x-v0")


def test_cli_export_fit_model_eval_and_train_from_it(tiny_run_dir, tmp_path, capsys):
    assert main(["export", str(tiny_run_dir), "--dataset-id", "mbrax/pend/tiny-v0"]) == 0
    assert "exported 2 episodes (400 steps)" in capsys.readouterr().out
    # the data came back whole
    back, info = import_minari("mbrax/pend/tiny-v0")
    orig = load_buffer(tiny_run_dir / "buffer.npz")
    np.testing.assert_allclose(np.asarray(back.data.next_obs)[:400],
                               np.asarray(orig.data.next_obs)[:400])  # fmt: skip
    assert info["env_id"] == "mbrax/pendulum-swingup-v0"

    model_dir = tmp_path / "model"
    # the model and fit settings of the tiny run, on a buffer of its size: the compiled fit of
    # that run is reused
    assert main(["fit-model", "--dataset", "mbrax/pend/tiny-v0", "--out", str(model_dir),
                 "--hidden", "16", "--members", "2", "--max-epochs", "5",
                 "--patience", "10"]) == 0  # fmt: skip
    fit = json.loads((model_dir / "fit.json").read_text())
    assert fit["steps"] == 400 and np.isfinite(fit["elite_score"])
    assert main(["eval", str(model_dir), "--episodes", "1"]) == 0

    run = tmp_path / "from-model"
    # the planner of the tiny run too: its compiled MPC episode is reused
    assert main(["train", "pets", "--task", "pendulum-swingup", "--init-model", str(model_dir),
                 "--episodes", "1", "--seed-episodes", "0", "--population", "16", "--elites",
                 "4", "--horizon", "8", "--iterations", "1", "--particles", "2", "--quiet",
                 "--out", str(run)]) == 0  # fmt: skip
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["pets"]["ensemble"]["hidden"] == [16]  # the architecture came from the model
    # the first (and only) episode planned with the offline model: no random actions
    with open(run / "metrics.csv") as f:
        row = dict(zip(f.readline().strip().split(","), f.readline().strip().split(","),
                       strict=True))  # fmt: skip
    assert np.isfinite(float(row["plan_ms"])) and row["fit_epochs"] == "0"


def test_fit_model_on_a_missing_dataset_is_one_line(tmp_path, capsys):
    assert main(["fit-model", "--dataset", "none/here-v0", "--out", str(tmp_path / "m")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no local Minari dataset" in err[0]
    assert not (tmp_path / "m").exists()
