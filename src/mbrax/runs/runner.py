"""The runner: it holds an algorithm's state between iterations and writes the run directory.

An algorithm gives an iteration ``iterate(state) -> (state, row)`` over its state (a pytree
value: ``PETSState``, ...). :func:`run_iterations` calls it until the run has its episodes and,
after each one, :class:`RunRecorder` appends the row to ``metrics.csv`` (and TensorBoard) and
checkpoints the state, each leaf under its key path. :func:`restore_state` reads the newest
usable checkpoint back into a state of this run's structure, so a resumed run continues with
the same numbers an uninterrupted one gives.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp

from mbrax.runs.checkpoint import load_latest, restore_tree, save_tree_checkpoint
from mbrax.runs.rundir import append_metrics


class RunRecorder:
    """Writes one iteration at a time: the metrics row, its TensorBoard scalars and a
    checkpoint of the state (header: the run's identity hash, task, episode and every row)."""

    def __init__(self, out: Path, run_hash: str, task: str, rows: list[dict] | None = None,
                 writer=None):  # fmt: skip
        self.out, self.run_hash, self.task = Path(out), run_hash, task
        self.rows = list(rows or [])
        self.writer = writer  # a TensorBoard SummaryWriter, or None

    def record(self, row: dict, state, episode: int) -> None:
        self.rows.append(row)
        append_metrics(self.out, row)
        if self.writer is not None:
            for k, v in row.items():
                if isinstance(v, int | float) and k != "episode":
                    self.writer.add_scalar(k, float(v), global_step=row["episode"])
            self.writer.flush()
        header = {"config_hash": self.run_hash, "task": self.task, "episode": episode,
                  "rows": self.rows}  # fmt: skip
        save_tree_checkpoint(self.out, state, header)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def restore_state(out: Path, run_hash: str, like, *, warn=print):
    """``(state, header)`` from the newest usable checkpoint of ``out``: its arrays put into the
    structure of ``like`` (a state of this run's config) by key path. Raises
    :class:`~mbrax.runs.checkpoint.CheckpointError` with a one-line reason."""
    arrays, header, _ = load_latest(out, run_hash, warn=warn)
    state = restore_tree(like, arrays, header.get("layout"))
    return jax.tree.map(jnp.asarray, state), header


def run_iterations(iterate: Callable, state, *, done: int, total: int, recorder: RunRecorder,
                   on_row: Callable[[dict], None] | None = None, wall=None):  # fmt: skip
    """Iterate from ``done`` to ``total`` iterations, recording each; returns the last state.
    ``wall()`` (if given) stamps each row's ``wall_s``; ``on_row(row)`` runs after it is saved
    (a progress bar, a warning)."""
    for i in range(done, total):
        state, row = iterate(state)
        if wall is not None:
            row["wall_s"] = wall()
        recorder.record(row, state, i + 1)
        if on_row is not None:
            on_row(row)
    return state


__all__ = ["RunRecorder", "restore_state", "run_iterations"]
