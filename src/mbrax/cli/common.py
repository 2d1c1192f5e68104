"""What every command shares: the one-line user error, tyro parsing, the progress bar."""

from __future__ import annotations

import contextlib
import io
import re
import sys

import tyro


class UsageError(Exception):
    """A mistake of the user's: reported as one line, exit status 2."""


def _progress(quiet: bool, unit: str = "episodes", loss_name: str = "model loss"):
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn(f"{unit}  return {{task.fields[ret]}}  {loss_name} {{task.fields[loss]}}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=Console(stderr=True),
        disable=quiet,
    )


def _parse(cls, argv: list[str], prog: str):
    """tyro, with its parse errors turned into one line."""
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            return tyro.cli(cls, args=argv, prog=prog)
    except SystemExit as exc:
        if exc.code in (0, None):
            sys.stderr.write(err.getvalue())
            raise
        text = re.sub(r"\x1b\[[0-9;]*m", "", err.getvalue())
        lines = [ln.strip(" │╭╮╰╯─┃━") for ln in text.splitlines()]
        lines = [ln for ln in lines if ln and not ln.lower().startswith(("usage", "for full"))]
        msg = " ".join(" ".join(lines).split()) or "invalid arguments"
        raise UsageError(msg[:300]) from None
