"""Runs survive: SIGKILL in the middle of an episode, resume, and get the uninterrupted run."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import assert_same_rows, metrics_rows
from mbrax.cli import main
from mbrax.runs.checkpoint import LATEST, PREVIOUS

TINY = ["--task", "pendulum-swingup", "--episodes", "4", "--population", "16", "--elites", "4",
        "--horizon", "5", "--iterations", "1", "--hidden", "8", "--members", "1",
        "--particles", "1", "--max-epochs", "3", "--quiet"]  # fmt: skip
COMPARED = ("episode", "env_steps", "return", "model_holdout_loss", "fit_epochs")


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "run"
    assert main(["train", "pets", *TINY, "--out", str(out)]) == 0
    return out


def test_sigkill_mid_episode_then_resume_equals_uninterrupted(tmp_path, reference):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "mbrax.cli", "train", "pets", *TINY, "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 240
        while time.time() < deadline:
            if (out / PREVIOUS).exists():  # two episodes checkpointed, the third under way
                break
            assert proc.poll() is None, "the run ended before it could be killed"
            time.sleep(0.05)
        else:
            pytest.fail("no checkpoint appeared")
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    saved = len(metrics_rows(out))
    assert 2 <= saved < 4
    assert main(["train", "pets", "--resume", str(out)]) == 0
    assert_same_rows(metrics_rows(out), metrics_rows(reference), COMPARED)


def flip_bytes(path: Path, where: float):
    data = bytearray(path.read_bytes())
    i = int(len(data) * where)
    data[i : i + 16] = bytes(b ^ 0xFF for b in data[i : i + 16])
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("damage", ["flip", "truncate"])
def test_corrupt_latest_checkpoint_falls_back_to_the_previous(tmp_path, reference, damage,
                                                               capsys):  # fmt: skip
    out = tmp_path / "run"
    # a copy of the finished reference run, with one episode fewer in its metrics
    out.mkdir()
    for p in reference.iterdir():
        (out / p.name).write_bytes(p.read_bytes())
    latest = out / LATEST
    if damage == "flip":
        flip_bytes(latest, 0.5)
    else:
        latest.write_bytes(latest.read_bytes()[: len(latest.read_bytes()) // 2])
    capsys.readouterr()
    assert main(["train", "pets", "--resume", str(out)]) == 0
    err = capsys.readouterr().err
    assert "corrupt" in err and "checkpoint.prev.npz" in err
    # it redid episode 4 from the episode-3 checkpoint, and got the same numbers
    assert_same_rows(metrics_rows(out), metrics_rows(reference), COMPARED)


def test_checkpoint_of_another_run_is_refused(tmp_path, reference, capsys):
    other = tmp_path / "other"
    # the reference's episodes (its compiled fit is reused), another seed
    assert main(["train", "pets", *TINY, "--seed", "5", "--out", str(other)]) == 0
    out = tmp_path / "run"
    out.mkdir()
    for p in reference.iterdir():
        (out / p.name).write_bytes(p.read_bytes())
    for name in (LATEST, PREVIOUS):
        (out / name).write_bytes((other / name).read_bytes())
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    capsys.readouterr()
    assert main(["train", "pets", "--resume", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "belongs to another run" in err[0]
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # nothing touched


def test_resume_without_a_run_is_a_usage_error(tmp_path, capsys):
    assert main(["train", "pets", "--resume", str(tmp_path / "nothing")]) == 2
    assert "cannot resume" in capsys.readouterr().err


def test_checkpoint_header_records_the_rows(reference):
    with np.load(reference / LATEST) as z:
        header = json.loads(z["__header__"].tobytes().decode())
    assert header["episode"] == 4 and len(header["rows"]) == 4


def test_resume_with_more_episodes_extends_a_finished_run(tmp_path, reference, capsys):
    out = tmp_path / "run"
    out.mkdir()
    for p in reference.iterdir():
        (out / p.name).write_bytes(p.read_bytes())
    assert main(["train", "pets", "--resume", str(out), "--episodes", "5"]) == 0
    rows, ref = metrics_rows(out), metrics_rows(reference)
    assert_same_rows(rows[:4], ref, COMPARED)  # the finished episodes are kept as they were
    assert rows[4]["episode"] == "5" and int(rows[4]["env_steps"]) == 5 * 200
    assert np.isfinite(float(rows[4]["return"]))
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["pets"]["episodes"] == 5 and cfg["args"]["episodes"] == 5
    # the buffer grew to hold the fifth episode, after the four restored ones
    with np.load(out / "buffer.npz") as z:
        assert z["data_obs"].shape[0] == 5 * 200 and int(z["size"]) == 5 * 200
    capsys.readouterr()
    assert main(["train", "pets", "--resume", str(out), "--episodes", "3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "it has 5 already" in err[0]
