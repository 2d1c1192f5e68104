"""Atomic file writes: a crash leaves either the old file or the new one, never half of one.

Every file mbrax saves that a later run reads back (buffers, models, checkpoints, run metadata)
goes through :func:`write_atomic`: the content is written to a temporary file beside the target,
flushed and fsynced, then renamed over the target, and the directory is fsynced so the rename
itself survives a power cut. A write that fails (a full disk, an interrupt) removes its
temporary file and leaves the target and ``previous`` as they were; the error it raises names
the target file.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

import numpy as np


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # some filesystems do not open directories
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(
    path: str | Path, write: Callable[[BinaryIO], object], *, previous: str | Path | None = None
) -> Path:
    """Write ``path`` atomically; ``write(f)`` fills the open temporary file.

    With ``previous``, the file being replaced is first renamed to ``previous`` (so the last
    good copy survives a target that later turns out corrupt).
    """
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
    except BaseException as err:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(err, OSError) and err.filename in (None, str(tmp)):
            err.filename = str(path)  # the file that could not be written, not its stand-in
        raise
    if previous is not None and path.exists():
        os.replace(path, previous)
    os.replace(tmp, path)
    _fsync_dir(path.parent)
    return path


def save_npz(
    path: str | Path, arrays: dict[str, np.ndarray], *, previous: str | Path | None = None
) -> Path:
    """``np.savez`` of ``arrays`` to ``path``, atomically (see :func:`write_atomic`)."""
    return write_atomic(path, lambda f: np.savez(f, **arrays), previous=previous)
