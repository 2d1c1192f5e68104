"""The command line: a tiny real run end to end, and one clear line for every user mistake."""

import csv
import json
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from conftest import TINY_RUN
from mbrax.cli import main
from mbrax.models import member
from mbrax.planners.config import PlannerConfig
from mbrax.runs.rundir import load_model

TINY = ["--episodes", "2", "--population", "16", "--elites", "4", "--horizon", "5",
        "--iterations", "1", "--hidden", "8", "--members", "1", "--particles", "1",
        "--max-epochs", "2", "--quiet"]  # fmt: skip


def run_cli(args, capsys):
    code = main(args)
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(code, err, *fragments):
    assert code == 2
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("mbrax: error: ")
    for f in fragments:
        assert f in lines[0], lines[0]


def test_train_end_to_end(tmp_path, capsys):
    # the suite's tiny run (conftest): its programs are compiled once for the suite
    out = tmp_path / "run"
    code, stdout, _ = run_cli([*TINY_RUN, "--out", str(out)], capsys)
    assert code == 0
    for name in ("config.json", "metrics.csv", "learning_curve.png", "model.npz", "buffer.npz"):
        assert (out / name).exists(), name
        assert str(out / name) in stdout  # the run ends by saying where its outputs are
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2
    for col in ("episode", "env_steps", "return", "model_holdout_loss", "plan_ms", "wall_s"):
        assert col in rows[0]
    assert float(rows[1]["env_steps"]) == 400
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["pets"]["planner"]["population"] == 16 and cfg["task"] == "pendulum-swingup"
    assert cfg["pets"]["fitting"]["max_epochs"] == 5  # resolved: every default written out
    model, params, elites = load_model(out)
    mean, var = model.predict(member(params, int(elites[0])), jnp.zeros(3), jnp.zeros(1))[:2]
    assert mean.shape == (3,) and np.all(np.isfinite(mean)) and np.all(np.asarray(var) > 0)

    # the same directory again: refused, nothing overwritten
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    code, _, err = run_cli([*TINY_RUN, "--out", str(out)], capsys)
    assert_one_line_error(code, err, "already holds this run")
    code, _, err = run_cli([*TINY_RUN, "--out", str(out), "--seed", "1"], capsys)
    assert_one_line_error(code, err, "already holds a different run")
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["train", "pets", "--task", "nope"], "unknown task 'nope'"),
        (["train", "pets", "--planner", "lbfgs"], "unknown planner 'lbfgs'"),
        (["train", "pets", "--horizon", "0"], "horizon must be positive"),
        (["train", "pets", "--population", "-3"], "population must be positive"),
        (["train", "pets", "--episodes", "0"], "episodes must be positive"),
        (["train", "pets", "--particles", "3"], "particles"),
        (["train", "pets", "--propagation", "ts2"], "unknown propagation"),
        (["train", "pets", "--horizon", "abc"], "--horizon"),
        (["train", "pets", "--no-such-flag", "1"], "--no-such-flag"),
        (["train", "nope"], "unknown algorithm 'nope'"),
        (["train"], "train needs an algorithm"),
        (["fly"], "unknown command 'fly'"),
        (["train", "pets", "--task", "Pendulum-v1", "--model", "oracle"], "oracle"),
    ],
)
def test_user_mistakes_get_one_line_and_status_2(tmp_path, capsys, args, fragment):
    out = tmp_path / "never"
    code, _, err = run_cli([*args, "--out", str(out)] if args[0] == "train" and len(args) > 1
                           else args, capsys)  # fmt: skip
    assert_one_line_error(code, err, fragment)
    assert not out.exists()


def test_tasks_lists_builtin_and_gymnasium_tasks(capsys):
    code, out, _ = run_cli(["tasks"], capsys)
    assert code == 0
    for name in ("cartpole-swingup", "pendulum-swingup", "Pendulum-v1", "HalfCheetah-v5"):
        assert name in out


def test_console_script_parse_error_is_one_line():
    proc = subprocess.run([sys.executable, "-m", "mbrax.cli", "train", "pets", "--seed", "x"],
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "--seed" in lines[0], proc.stderr


def test_sysid_prints_the_parameter_table_and_warns_on_unexciting_data(tmp_path, capsys):
    out = tmp_path / "sysid.json"
    code, text, _ = run_cli(["sysid", "--task", "pendulum-swingup", "--steps", "200", "--out",
                             str(out)], capsys)  # fmt: skip
    assert code == 0
    for name in ("mass", "length", "damping", "std error", "true"):
        assert name in text
    result = json.loads(out.read_text())
    assert result["converged"] and not result["warnings"]
    for name, est in result["estimates"].items():
        assert abs(est / result["true"][name] - 1) < 5e-3, name
    code, text, _ = run_cli(["sysid", "--task", "pendulum-swingup", "--signal", "zero"], capsys)
    assert code == 0 and "not identifiable" in text and "input is zero" in text


def test_sysid_bad_input_is_one_line(capsys):
    code, _, err = run_cli(["sysid", "--task", "HalfCheetah-v5"], capsys)
    assert_one_line_error(code, err, "sysid supports")
    code, _, err = run_cli(["sysid", "--free", "mass", "wings"], capsys)
    assert_one_line_error(code, err, "unknown parameter(s) mass, wings")


def test_train_with_safety_filter_logs_the_safety_metrics(tmp_path, capsys):
    out = tmp_path / "safe"
    # one MPC episode with the untrained model: the filter runs, the metrics are logged
    code, stdout, _ = run_cli(["train", "pets", "--task", "wall", "--out", str(out), *TINY,
                               "--episodes", "1", "--seed-episodes", "0", "--safety", "cbf",
                               "--safety-gamma", "0.2", "--safety-margin", "2"],
                              capsys)  # fmt: skip
    assert code == 0
    assert "episodes with a violation" in stdout
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 1
    for col in ("violations", "failed", "min_h", "filter_active", "infeasible"):
        assert rows[0][col] != "", col
    assert int(rows[0]["failed"]) == int(int(rows[0]["violations"]) > 0)
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["pets"]["safety"] == {
        "filter": "cbf",
        "gamma": 0.2,
        "kappa": 2.0,
        "offset": 1e-3,
        "disturbance": 0.0,
        "confidence": 0.999,
    }


def test_a_task_with_constraints_reports_violations_without_a_filter(tmp_path, capsys):
    """The blind controller's safety is visible: violations and min_h are reported for every
    task with constraints; the filter's columns are 0 without a filter. Every number an episode
    reports is a column (fit_diverged, episode_s)."""
    out = tmp_path / "plain"
    code, _, _ = run_cli(["train", "pets", "--task", "wall", "--out", str(out), *TINY,
                          "--episodes", "1"], capsys)  # fmt: skip
    assert code == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["pets"]["safety"]["filter"] == "none" and "safety" not in cfg["args"]
    assert cfg["pets"]["planner"]["violation_penalty"] == PlannerConfig.violation_penalty
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    for col in ("violations", "failed", "min_h", "fit_diverged", "episode_s"):
        assert col in rows[0], rows[0]
    assert rows[0]["filter_active"] == rows[0]["infeasible"] == "0"
    assert int(rows[0]["failed"]) == int(float(rows[0]["min_h"]) < 0)


@pytest.mark.parametrize(
    "args, fragment",
    [
        (
            ["--task", "pendulum-swingup", "--safety", "cbf"],
            "needs a pure-JAX task with constraints",
        ),
        (["--task", "wall", "--safety", "qp"], "unknown safety filter 'qp'"),
        (["--task", "wall", "--safety", "cbf", "--safety-gamma", "1.5"], "gamma"),
        (["--task", "wall", "--violation-penalty", "-1"], "violation penalty"),
    ],
)
def test_safety_mistakes_get_one_line_and_status_2(tmp_path, capsys, args, fragment):
    out = tmp_path / "never"
    code, _, err = run_cli(["train", "pets", *args, "--out", str(out)], capsys)
    assert_one_line_error(code, err, fragment)
    assert not out.exists()
