"""Model diagnostics: calibration maths on known distributions, and `mbrax diagnose` on a run."""

import json

import numpy as np

from mbrax.cli import main
from mbrax.runs.diagnose import LEVELS, calibration


def test_calibration_of_a_correct_gaussian_is_near_zero_and_overconfidence_shows():
    rng = np.random.default_rng(0)
    mean = rng.normal(size=(20000, 2))
    std = np.exp(rng.normal(size=(20000, 2)) * 0.3)
    y = mean + std * rng.normal(size=(20000, 2))
    coverage, ece = calibration(mean, std, y)
    assert coverage.shape == (len(LEVELS), 2)
    assert np.all(ece < 0.02), ece
    _, ece_over = calibration(mean, std / 3.0, y)  # claims three times too little spread
    _, ece_under = calibration(mean, std * 3.0, y)
    assert np.all(ece_over > 0.2) and np.all(ece_under > 0.2)
    cov_over, _ = calibration(mean, std / 3.0, y)
    assert np.all(cov_over <= LEVELS[:, None] + 1e-9)  # overconfident: intervals cover too little


def test_diagnose_cli_writes_plots_and_summary(tiny_run_copy, capsys):
    out = tiny_run_copy
    assert main(["diagnose", str(out)]) == 0
    text = capsys.readouterr().out
    assert "held-out episode 2" in text and "calibration" in text
    summary = json.loads((out / "diagnose.json").read_text())
    assert summary["held_out_episodes"] == [2] and summary["transitions"] == 200
    k = np.asarray(summary["k_step_rmse"])
    assert k.shape == (8,) and np.all(np.isfinite(k))
    assert k[-1] > k[0]  # errors compound
    assert len(summary["ece_per_dim"]) == 3
    for name in ("k_step", "calibration", "predicted_vs_true", "disagreement"):
        assert (out / f"diagnose_{name}.png").stat().st_size > 1000


def test_diagnose_refuses_a_directory_without_a_run(tmp_path, capsys):
    assert main(["diagnose", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a finished run" in err[0]
