"""Fixtures shared across the test files."""

import shutil

import pytest

from mbrax.cli import main

# A run small enough to train in seconds: the pendulum, one random and one MPC episode.
TINY_RUN = ["train", "pets", "--task", "pendulum-swingup", "--episodes", "2", "--population",
            "16", "--elites", "4", "--horizon", "8", "--iterations", "1", "--hidden", "16",
            "--members", "2", "--particles", "2", "--max-epochs", "5", "--quiet"]  # fmt: skip


@pytest.fixture(scope="session")
def tiny_run_dir(tmp_path_factory):
    """A finished tiny run (read-only: copy it with ``tiny_run_copy`` to change it)."""
    out = tmp_path_factory.mktemp("tiny") / "run"
    assert main([*TINY_RUN, "--out", str(out)]) == 0
    return out


@pytest.fixture
def tiny_run_copy(tiny_run_dir, tmp_path):
    dst = tmp_path / "run"
    shutil.copytree(tiny_run_dir, dst)
    return dst
