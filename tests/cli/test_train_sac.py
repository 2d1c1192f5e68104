"""`mbrax train sac`: the run directory and its rows, resumption that gives the uninterrupted
run's numbers (extended from a shorter run, or from the previous checkpoint), one-line errors."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from conftest import assert_same_rows, metrics_rows
from mbrax.cli import main
from mbrax.cli.sac import FIELDS, eval_points
from mbrax.runs.checkpoint import LATEST, PREVIOUS

# the point mass (50-step episodes), tiny networks, 50 random steps, an evaluation every 100
TINY = ["--task", "point-mass", "--hidden", "16", "--batch-size", "32", "--buffer-capacity",
        "400", "--warmup-steps", "50", "--chunk-steps", "50", "--eval-every", "100",
        "--quiet"]  # fmt: skip
COMPARED = tuple(k for k in FIELDS if k != "wall_s")


def header(path: Path) -> dict:
    with np.load(path) as z:
        return json.loads(z["__header__"].tobytes().decode())


def one_line_error(capsys, argv):
    capsys.readouterr()
    code = main(["train", "sac", *argv])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert code == 2 and len(err) == 1 and err[0].startswith("mbrax: error: "), err
    return err[0]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("sac") / "run"
    assert main(["train", "sac", *TINY, "--steps", "300", "--out", str(out)]) == 0
    return out


def copy_run(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_the_run_directory_and_one_row_per_evaluation(reference):
    for name in ("config.json", "metrics.csv", "learning_curve.png", LATEST, PREVIOUS):
        assert (reference / name).exists(), name
    rows = metrics_rows(reference)
    assert list(rows[0]) == list(FIELDS)
    assert [int(r["episode"]) for r in rows] == [1, 2, 3]
    assert [int(r["env_steps"]) for r in rows] == [100, 200, 300]
    # one update after every step from the 50th (the one that completes the warm-up) on
    assert [int(r["updates"]) for r in rows] == [51, 151, 251]
    for r in rows:
        assert float(r["return"]) < 0  # the point mass's reward is a negated cost
        assert float(r["return_std"]) >= 0 and float(r["alpha"]) > 0
        for k in ("critic_loss", "actor_loss", "entropy", "q", "train_reward", "wall_s"):
            assert np.isfinite(float(r[k])), k
    cfg = json.loads((reference / "config.json").read_text())
    assert cfg["algo"] == "sac" and cfg["eval_episodes"] == 10
    assert cfg["args"]["steps"] == 300 and cfg["args"]["eval_every"] == 100
    assert cfg["sac"]["hidden"] == [16] and cfg["sac"]["warmup_steps"] == 50
    assert cfg["sac"]["actor_lr"] == 3e-4  # the config's defaults are written out too
    head = header(reference / LATEST)
    assert head["episode"] == 3 and len(head["rows"]) == 3
    # the SAC state and the environments' state, one value, each leaf by its key path
    assert ".sac.env_steps" in head["layout"] and ".envs.task.x" in head["layout"]
    assert any(k.startswith(".sac.actor.layers") for k in head["layout"])


def test_a_short_run_extended_by_resume_gives_the_uninterrupted_rows(tmp_path, reference):
    out = tmp_path / "run"
    assert main(["train", "sac", *TINY, "--steps", "100", "--out", str(out)]) == 0
    assert len(metrics_rows(out)) == 1
    assert main(["train", "sac", "--resume", str(out), "--steps", "300", "--quiet"]) == 0
    assert_same_rows(metrics_rows(out), metrics_rows(reference), COMPARED)
    assert json.loads((out / "config.json").read_text())["args"]["steps"] == 300


def test_resume_from_the_previous_checkpoint_redoes_the_last_evaluation(tmp_path, reference):
    # the last checkpoint never landed: metrics.csv has a row that the checkpoints do not
    out = copy_run(reference, tmp_path / "run")
    (out / LATEST).unlink()
    assert main(["train", "sac", "--resume", str(out), "--quiet"]) == 0
    assert_same_rows(metrics_rows(out), metrics_rows(reference), COMPARED)
    assert header(out / LATEST)["episode"] == 3


def test_resume_to_fewer_steps_is_refused_and_touches_nothing(tmp_path, reference, capsys):
    out = copy_run(reference, tmp_path / "run")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    line = one_line_error(capsys, ["--resume", str(out), "--steps", "200"])
    assert "it has 300 already" in line, line
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_resume_of_another_algorithms_run_or_of_nothing_is_one_line(tmp_path, capsys):
    assert "cannot resume" in one_line_error(capsys, ["--resume", str(tmp_path / "nothing")])
    (tmp_path / "config.json").write_text(json.dumps({"algo": "pets", "args": {}}))
    line = one_line_error(capsys, ["--resume", str(tmp_path)])
    assert "holds a 'pets' run" in line, line


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["--hidden", "0"], "hidden sizes must be positive"),
        (["--activation", "gelu"], "unknown activation 'gelu'"),
        (["--discount", "1.5"], "discount must be in (0, 1]"),
        (["--batch-size", "x"], "--batch-size"),
        (["--obs", "pixels"], "unknown obs 'pixels'; choose one of: state"),
        (["--eval-every", "30"], "--eval-every (30) must be a multiple of"),
        (["--steps", "120"], "--steps (120) must be a multiple of"),
        (["--steps", "0"], "must be positive"),
        (["--task", "Acrobot-v1"], "no JAX reward registered for Gymnasium id 'Acrobot-v1'"),
        (["--task", "CartPole-v1"], "train sac needs continuous actions"),
        (["--task", "nowhere"], "unknown task 'nowhere'"),
    ],
)
def test_a_bad_value_is_one_line_and_status_2(tmp_path, capsys, argv, fragment):
    out = tmp_path / "never"
    line = one_line_error(capsys, [*TINY, *argv, "--out", str(out)])
    assert fragment in line, line
    assert not out.exists()


def test_help_lists_the_run_options_and_every_config_field(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["train", "sac", "--help"])
    assert exc.value.code in (0, None)
    text = capsys.readouterr().out
    for flag in ("--steps", "--eval-every", "--resume", "--hidden", "--warmup-steps",
                 "--updates-per-step", "--chunk-steps", "{relu,silu,tanh,elu}"):  # fmt: skip
        assert flag in text, flag


def test_the_evaluation_points():
    assert eval_points(0, 300, 100) == [100, 200, 300]
    assert eval_points(0, 250, 100) == [100, 200, 250]
    assert eval_points(100, 300, 100) == [200, 300]
    assert eval_points(250, 400, 100) == [300, 400]  # an extended run's off-grid end
    assert eval_points(300, 300, 100) == []
