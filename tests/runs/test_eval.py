"""`mbrax eval`: the saved controller runs without learning, and writes a video."""

import contextlib
import io
import json
import shutil

import imageio.v2 as imageio
import numpy as np
import pytest
from PIL import Image, ImageSequence

from mbrax.cli import main


def cfg_dt(run_dir):
    return json.loads((run_dir / "config.json").read_text())["task_spec"]["dt"]


@pytest.fixture(scope="module")
def video_eval(tiny_run_dir, tmp_path_factory):
    """One `mbrax eval --video` of a copy of the tiny run (every eval compiles its planner):
    the run directory, what it printed and the buffer before it."""
    out = tmp_path_factory.mktemp("eval") / "run"
    shutil.copytree(tiny_run_dir, out)
    buffer_before = (out / "buffer.npz").read_bytes()
    text = io.StringIO()
    with contextlib.redirect_stdout(text):
        assert main(["eval", str(out), "--episodes", "2", "--seed", "7", "--video"]) == 0
    return out, text.getvalue(), buffer_before


def test_eval_reports_returns_and_writes_a_gif(video_eval):
    out, text, buffer_before = video_eval
    assert "over 2 episodes" in text
    summary = json.loads((out / "eval.json").read_text())
    assert len(summary["returns"]) == 2 and np.isfinite(summary["mean"])
    frames = imageio.mimread(out / "eval.gif")
    assert frames[0].shape[:2] == (240, 240)
    # The GIF writer merges identical consecutive frames into one of longer duration, so the
    # episode is checked by its playing time: 100 frames (every other step) of 2 * dt each.
    with Image.open(out / "eval.gif") as gif:
        durations = [f.info["duration"] for f in ImageSequence.Iterator(gif)]
    assert len(durations) == len(frames) and 90 <= len(frames) <= 100
    assert abs(sum(durations) - 100 * 2 * 1e3 * cfg_dt(out)) <= len(frames)  # ms, rounding
    assert len({f.tobytes() for f in frames}) > 10  # the pendulum moves
    assert (out / "buffer.npz").read_bytes() == buffer_before  # nothing learned or added


def test_eval_same_seed_same_returns(video_eval, tiny_run_copy):
    """A second eval with the seed of the one above (in a fresh copy of the run, without the
    video, which only renders the first episode afterwards) gives the same returns."""
    first = json.loads((video_eval[0] / "eval.json").read_text())["returns"]
    assert main(["eval", str(tiny_run_copy), "--episodes", "2", "--seed", "7"]) == 0
    assert json.loads((tiny_run_copy / "eval.json").read_text())["returns"] == first


def test_eval_plans_through_the_saved_model(tiny_run_copy, capsys):
    """eval reads the run's model.npz: one with a leaf missing is refused in one line."""
    with np.load(tiny_run_copy / "model.npz") as z:
        arrays = {k: z[k] for k in z.files if k != ".net.layers[0].bias"}
    np.savez(tiny_run_copy / "model.npz", **arrays)
    assert main(["eval", str(tiny_run_copy), "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and ".net.layers[0].bias" in err[0], err


def test_eval_of_a_missing_run_is_one_line(tmp_path, capsys):
    assert main(["eval", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot evaluate" in err[0]


def test_tensorboard_event_files_beside_metrics(tmp_path):
    from tensorboardX.event_file_writer import EventFileWriter  # noqa: F401  (installed)

    from conftest import TINY_RUN

    out = tmp_path / "tb-run"
    assert main([*TINY_RUN, "--episodes", "1", "--tensorboard", "--out", str(out)]) == 0
    events = list((out / "tensorboard").glob("events.out.tfevents.*"))
    assert len(events) == 1 and events[0].stat().st_size > 100
    assert b"return" in events[0].read_bytes()
