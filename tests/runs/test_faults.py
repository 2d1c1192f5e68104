"""Faults during a run: a full disk while a checkpoint or metrics.csv is written, SIGTERM and
Ctrl-C (once: after the iteration under way; twice: at once, but never inside a write), and a
model fit that turns NaN. Each ends with the run directory whole and resumable to the numbers
of an uninterrupted run."""

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from test_resume import COMPARED, TINY

from conftest import assert_same_rows, metrics_rows
from mbrax.cli import main
from mbrax.data import files
from mbrax.runs import checkpoint, runner
from mbrax.runs.checkpoint import LATEST, PREVIOUS, config_hash, load_latest

SAC_TINY = ["--task", "point-mass", "--hidden", "16", "--batch-size", "32", "--buffer-capacity",
            "400", "--warmup-steps", "50", "--chunk-steps", "50", "--eval-every", "100",
            "--quiet"]  # fmt: skip


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted 4-episode run every interrupted one must come back to."""
    out = tmp_path_factory.mktemp("ref") / "run"
    assert main(["train", "pets", *TINY, "--out", str(out)]) == 0
    return out


def newest(out: Path):
    """``(arrays, header, path)`` of the checkpoint a resume would read."""
    from mbrax.cli.train import _identity

    stored = json.loads((out / "config.json").read_text())
    return load_latest(out, config_hash(_identity(stored)))


def stopped(argv, code: int) -> None:
    """``mbrax argv`` in this process ends with exit status ``code``."""
    assert main(argv) == code


def lines(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.strip()]


class FullDisk:
    """A file that takes ``room`` bytes and then fails like a full disk."""

    def __init__(self, f, room: int):
        self._f, self._room = f, room

    def write(self, data):
        if len(data) > self._room:
            self._f.write(bytes(data[: self._room]))
            self._room = 0
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self._room -= len(data)
        return self._f.write(data)

    def __getattr__(self, name):
        return getattr(self._f, name)


def test_full_disk_while_a_checkpoint_is_written(tmp_path, reference, monkeypatch, capsys):
    out = tmp_path / "run"
    real = checkpoint.save_npz
    calls = []

    def save_npz(path, arrays, *, previous=None):
        calls.append(path)
        if len(calls) < 3:
            return real(path, arrays, previous=previous)
        # the third checkpoint: 4 kB reach the disk, then it is full
        return files.write_atomic(path, lambda f: np.savez(FullDisk(f, 4096), **arrays),
                                  previous=previous)  # fmt: skip

    monkeypatch.setattr(checkpoint, "save_npz", save_npz)
    capsys.readouterr()
    stopped(["train", "pets", *TINY, "--out", str(out)], 1)
    assert lines(capsys.readouterr().err) == [
        f"mbrax: no space left on device while writing {out / LATEST}; the checkpoint of episode "
        f"2 is kept; free space and resume with: mbrax train pets --resume {out}"
    ]
    monkeypatch.undo()
    assert len(calls) == 3
    assert not [p.name for p in out.iterdir() if p.name.endswith(".tmp")]
    arrays, header, path = newest(out)
    assert path.name == LATEST and header["episode"] == 2 and len(header["rows"]) == 2
    assert newest_episode(out / PREVIOUS) == 1
    # metrics.csv holds the checkpoint's rows, the third episode's taken back
    assert_same_rows(metrics_rows(out), metrics_rows(reference)[:2], COMPARED)
    assert main(["train", "pets", "--resume", str(out)]) == 0
    assert_same_rows(metrics_rows(out), metrics_rows(reference), COMPARED)


def newest_episode(path: Path) -> int:
    with np.load(path) as z:
        return json.loads(z["__header__"].tobytes().decode())["episode"]


def test_full_disk_in_the_middle_of_a_metrics_row(tmp_path, reference, monkeypatch, capsys):
    out = tmp_path / "run"
    real = runner.append_metrics
    calls = []

    def append_metrics(run_dir, row):
        calls.append(row["episode"])
        if len(calls) < 2:
            return real(run_dir, row)
        with open(run_dir / "metrics.csv", "a") as f:
            f.write("2,400,-1")  # half a row reached the disk
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(run_dir / "metrics.csv"))

    monkeypatch.setattr(runner, "append_metrics", append_metrics)
    capsys.readouterr()
    # the reference's run (its compiled fit and episodes are reused): it stops at the second row
    stopped(["train", "pets", *TINY, "--out", str(out)], 1)
    err = lines(capsys.readouterr().err)
    assert len(err) == 1 and err[0].startswith(
        f"mbrax: no space left on device while writing {out / 'metrics.csv'}; the checkpoint of "
        "episode 1 is kept; free space and resume with: mbrax train pets --resume"
    )
    # the half row is gone: the file is whole, with the rows of the checkpoint
    assert (out / "metrics.csv").read_bytes().endswith(b"\n")
    assert_same_rows(metrics_rows(out), metrics_rows(reference)[:1], COMPARED)
    assert newest(out)[1]["episode"] == 1 and not (out / PREVIOUS).exists()


def test_full_disk_before_the_first_checkpoint_says_to_start_again(tmp_path, monkeypatch,
                                                                    capsys):  # fmt: skip
    out = tmp_path / "run"

    def save_npz(path, arrays, *, previous=None):
        return files.write_atomic(path, lambda f: np.savez(FullDisk(f, 100), **arrays))

    monkeypatch.setattr(checkpoint, "save_npz", save_npz)
    capsys.readouterr()
    stopped(["train", "pets", *TINY, "--episodes", "1", "--out", str(out)], 1)
    err = lines(capsys.readouterr().err)
    assert err == [
        f"mbrax: no space left on device while writing {out / LATEST}; nothing was "
        f"checkpointed yet: free space and start again (remove {out} first)"
    ]
    assert sorted(p.name for p in out.iterdir()) == ["config.json"]  # no metrics row, no tmp


def test_sigterm_after_the_first_checkpoint_then_resume(tmp_path, reference):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "mbrax.cli", "train", "pets", *TINY, "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 240
        while not (out / LATEST).exists():
            assert proc.poll() is None, "the run ended before it could be stopped"
            assert time.time() < deadline, "no checkpoint appeared"
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, err
    last = lines(err)[-1]
    assert last.startswith("mbrax: stopped by SIGTERM after episode ") and last.endswith(
        f"of 4, its checkpoint written; resume with: mbrax train pets --resume {out}"
    ), err
    assert "SIGTERM: the run stops once the episode under way is saved" in err
    _, header, path = newest(out)
    saved = header["episode"]
    assert path.name == LATEST and 1 <= saved < 4 and f"after episode {saved} of 4" in last
    assert len(metrics_rows(out)) == saved
    assert not [p.name for p in out.iterdir() if p.name.endswith(".tmp")]
    assert main(["train", "pets", "--resume", str(out)]) == 0
    assert_same_rows(metrics_rows(out), metrics_rows(reference), COMPARED)


def test_a_second_signal_inside_a_checkpoint_write_waits_for_it(tmp_path, reference,
                                                                monkeypatch, capfd):  # fmt: skip
    out = tmp_path / "run"
    before = signal.getsignal(signal.SIGTERM)

    def save_npz(path, arrays, *, previous=None):
        def write(f):
            f.write(b"PK")  # part of the file is written, then two signals arrive
            os.kill(os.getpid(), signal.SIGTERM)
            os.kill(os.getpid(), signal.SIGTERM)
            f.seek(0)
            np.savez(f, **arrays)

        return files.write_atomic(path, write, previous=previous)

    monkeypatch.setattr(checkpoint, "save_npz", save_npz)
    capfd.readouterr()
    stopped(["train", "pets", *TINY, "--out", str(out)], 143)
    err = lines(capfd.readouterr().err)
    assert err == [
        "mbrax: SIGTERM: the run stops once the episode under way is saved (send it again to "
        "stop at once)",
        "mbrax: stopped by SIGTERM after episode 1 of 4, its checkpoint written; resume with: "
        f"mbrax train pets --resume {out}",
    ]
    monkeypatch.undo()
    assert signal.getsignal(signal.SIGTERM) is before  # the handler is put back
    _, header, _ = newest(out)
    assert header["episode"] == 1
    assert_same_rows(metrics_rows(out), metrics_rows(reference)[:1], COMPARED)
    assert sorted(p.name for p in out.iterdir()) == [LATEST, "config.json", "metrics.csv"]


def test_a_second_ctrl_c_outside_a_write_stops_at_once(tmp_path, reference, monkeypatch,
                                                       capfd):  # fmt: skip
    from mbrax.algos.pets import PETS

    out = tmp_path / "run"
    real = PETS.run_episode
    calls = []

    def run_episode(self):
        calls.append(1)
        if len(calls) == 2:  # Ctrl-C twice while the second episode runs
            os.kill(os.getpid(), signal.SIGINT)
            os.kill(os.getpid(), signal.SIGINT)
            pytest.fail("the second Ctrl-C did not stop the run")
        return real(self)

    monkeypatch.setattr(PETS, "run_episode", run_episode)
    before = signal.getsignal(signal.SIGINT)
    capfd.readouterr()
    stopped(["train", "pets", *TINY, "--out", str(out)], 130)
    err = lines(capfd.readouterr().err)
    assert err == [
        "mbrax: SIGINT: the run stops once the episode under way is saved (send it again to "
        "stop at once)",
        "mbrax: stopped at once by a second SIGINT; the episode under way is lost, the checkpoint "
        f"of episode 1 is kept; resume with: mbrax train pets --resume {out}",
    ]
    assert signal.getsignal(signal.SIGINT) is before
    assert newest(out)[1]["episode"] == 1
    assert_same_rows(metrics_rows(out), metrics_rows(reference)[:1], COMPARED)


@pytest.fixture(scope="module")
def sac_reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("sac") / "run"
    assert main(["train", "sac", *SAC_TINY, "--steps", "200", "--out", str(out)]) == 0
    return out


def test_sac_stops_on_sigterm_and_resumes_to_the_uninterrupted_rows(
    tmp_path, sac_reference, monkeypatch, capfd
):
    from mbrax.cli import sac

    out = tmp_path / "run"
    real = sac.make_iterate

    def make_iterate(*args, **kw):
        iterate = real(*args, **kw)

        def first_signalled(run):
            if not (out / LATEST).exists():
                os.kill(os.getpid(), signal.SIGTERM)  # during the first evaluation's chunks
            return iterate(run)

        return first_signalled

    monkeypatch.setattr(sac, "make_iterate", make_iterate)
    capfd.readouterr()
    stopped(["train", "sac", *SAC_TINY, "--steps", "200", "--out", str(out)], 143)
    assert lines(capfd.readouterr().err)[-1] == (
        "mbrax: stopped by SIGTERM after evaluation 1 of 2, its checkpoint written; resume with: "
        f"mbrax train sac --resume {out}"
    )
    monkeypatch.undo()
    assert len(metrics_rows(out)) == 1
    assert main(["train", "sac", "--resume", str(out), "--quiet"]) == 0
    compared = [k for k in metrics_rows(sac_reference)[0] if k != "wall_s"]
    assert_same_rows(metrics_rows(out), metrics_rows(sac_reference), compared)


def test_a_pets_fit_that_turns_nan_is_rolled_back_and_recorded(tmp_path, monkeypatch, capsys):
    """The second fit (episode 3) turns NaN in its second epoch: episode 3 plans with the params
    of its first epoch, its row says fit_diverged 1, and episode 4 fits and plans as usual. (The
    reference's four episodes: the compiled fit of its buffer size is reused.)"""
    fit_module = sys.modules["mbrax.models.fit"]
    real = fit_module._fitter
    epochs = []

    def fitter(*args):
        model, opt, prepare, epoch, score, keep_best = real(*args)

        def bad_epoch(params, opt_state, data, key, width=None):
            new, new_opt, loss = epoch(params, opt_state, data, key, width)
            epochs.append(1)
            # the first fit takes its 3 epochs, the second turns NaN in its second
            return new, new_opt, loss * np.nan if len(epochs) == 3 + 2 else loss

        return model, opt, prepare, bad_epoch, score, keep_best

    monkeypatch.setattr(fit_module, "_fitter", fitter)
    out = tmp_path / "run"
    capsys.readouterr()
    assert main(["train", "pets", *TINY, "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert ("mbrax: warning: the model fit turned non-finite in epoch 2; its params were rolled "
            "back to those of the finite epoch before it") in err  # fmt: skip
    assert err.count("non-finite") == 1  # said once
    rows = metrics_rows(out)
    assert [r["fit_diverged"] for r in rows] == ["0", "0", "1", "0"]
    assert [r["fit_epochs"] for r in rows] == ["0", "3", "1", "3"]
    for r in rows:
        assert np.isfinite(float(r["return"]))
    assert all(np.isfinite(float(r["model_holdout_loss"])) for r in rows[1:])
    # the params episode 3 planned with (its checkpoint, now the previous one) are finite
    with np.load(out / PREVIOUS) as z:
        assert json.loads(z["__header__"].tobytes().decode())["episode"] == 3
        params = {k: z[k] for k in z.files if k.startswith(".params")}
    assert params and all(np.all(np.isfinite(a)) for a in params.values())
    from mbrax.runs.rundir import load_model

    _, final, _ = load_model(out)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(final))


def test_full_disk_while_a_resume_rewrites_the_metrics(tmp_path, reference, monkeypatch, capsys):
    from mbrax.runs import rundir

    out = tmp_path / "run"
    shutil.copytree(reference, out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    real = rundir.write_atomic
    monkeypatch.setattr(rundir, "write_atomic", lambda path, write, **kw: real(
        path, lambda f: write(FullDisk(f, 10)), **kw))  # fmt: skip
    capsys.readouterr()
    stopped(["train", "pets", "--resume", str(out), "--episodes", "5"], 1)
    assert lines(capsys.readouterr().err) == [
        f"mbrax: no space left on device while writing {out / 'config.json'}; free space and "
        "run the command again (the run is as it was)"
    ]
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # nothing changed, no tmp
