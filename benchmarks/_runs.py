"""Shared by the benchmarks that drive `mbrax train` runs: a run's metrics rows, and a run
started or resumed up to a step count."""

from __future__ import annotations

import csv
from pathlib import Path

from mbrax.cli import main


def metric_rows(run: Path) -> list[dict]:
    """The rows of ``run/metrics.csv`` as floats (empty cells left out), or none."""
    path = run / "metrics.csv"
    if not path.exists():
        return []
    with open(path) as f:
        return [{k: float(v) for k, v in r.items() if v != ""} for r in csv.DictReader(f)]


def advance(algo: str, run: Path, steps: int, start: list[str]) -> None:
    """Run (or resume) `mbrax train ALGO` in ``run`` up to ``steps`` env steps; ``start``: the
    flags of a new run (task, seed, ...), ``--out`` added. A run stopped before its first
    checkpoint starts over."""
    have = metric_rows(run)
    if have and have[-1]["env_steps"] >= steps:
        return
    common = ["--steps", str(steps), "--quiet"]
    if (run / "config.json").exists() and have:
        argv = ["train", algo, "--resume", str(run), *common]
    else:
        if run.exists():
            for p in run.iterdir():
                p.unlink()
            run.rmdir()
        argv = ["train", algo, *start, "--out", str(run), *common]
    code = main(argv)
    if code != 0:
        raise SystemExit(code)
