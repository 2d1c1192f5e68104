"""Atomic checkpoints of a run, and their checks on the way back in.

A checkpoint is one ``.npz`` file holding named arrays (model params, replay buffer, PRNG key,
...) and a JSON header: the run's config hash, the episode count, the metrics rows so far and
a SHA-256 digest of every array. It is written to a temporary file, fsynced and renamed over
``checkpoint.npz``; the checkpoint it replaces is kept as ``checkpoint.prev.npz``. A SIGKILL at
any moment therefore leaves at least one complete checkpoint, and never a half-written one
under either name.

On load a checkpoint is refused, with a one-line reason, when it is unreadable (truncated,
bytes flipped: the zip CRC or the digest disagrees) or when it belongs to another run (its
config hash differs). :func:`load_latest` then falls back to the previous checkpoint.

An algorithm's state is a pytree (``PETSState``, ...): :func:`tree_arrays` names each leaf by
its key path (``jax.tree_util.keystr``, e.g. ``.params.net.layers[0].weight``), and the header keeps
every path's shape and dtype (``layout``). :func:`restore_tree` puts the arrays back into the
structure of a state built from this run's config and refuses, naming the path, a leaf that is
missing, extra, or of another shape or dtype (matching by order alone would load a changed
structure silently).
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from pathlib import Path

import jax
import numpy as np

from mbrax.data.files import save_npz

LATEST = "checkpoint.npz"
PREVIOUS = "checkpoint.prev.npz"
FORMAT = 1


class CheckpointError(ValueError):
    """A checkpoint that cannot be used (the message says why, in one line)."""


def config_hash(config: dict) -> str:
    """A stable digest of a resolved config (what makes two runs the same run)."""
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()[:16]


def _digest(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(name.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def save_checkpoint(run_dir: Path, arrays: dict[str, np.ndarray], header: dict) -> Path:
    """Write a checkpoint atomically; the one it replaces becomes ``checkpoint.prev.npz``."""
    run_dir = Path(run_dir)
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    header = {**header, "format": FORMAT, "digest": _digest(arrays)}
    payload = {**arrays, "__header__": np.frombuffer(json.dumps(header).encode(), np.uint8)}
    return save_npz(run_dir / LATEST, payload, previous=run_dir / PREVIOUS)


def load_checkpoint(path: Path, expected_hash: str) -> tuple[dict[str, np.ndarray], dict]:
    """Read and check one checkpoint file; raises :class:`CheckpointError`."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise CheckpointError(f"no checkpoint at {path}") from None
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as err:
        raise CheckpointError(f"checkpoint {path} is corrupt ({type(err).__name__})") from None
    raw = arrays.pop("__header__", None)
    if raw is None:
        raise CheckpointError(f"checkpoint {path} is corrupt (no header)")
    try:
        header = json.loads(raw.tobytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise CheckpointError(f"checkpoint {path} is corrupt (unreadable header)") from None
    if header.get("digest") != _digest(arrays):
        raise CheckpointError(f"checkpoint {path} is corrupt (digest mismatch)")
    if header.get("config_hash") != expected_hash:
        raise CheckpointError(
            f"checkpoint {path} belongs to another run (task '{header.get('task')}', config "
            f"{header.get('config_hash')}; this run is {expected_hash})"
        )
    return arrays, header


def tree_arrays(tree) -> dict[str, np.ndarray]:
    """The leaves of a pytree as numpy arrays named by their key paths."""
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {jax.tree_util.keystr(path): np.asarray(leaf) for path, leaf in flat}


def tree_layout(arrays: dict[str, np.ndarray]) -> dict[str, list]:
    """``{path: [shape, dtype]}`` of named arrays (what the header keeps)."""
    return {k: [list(a.shape), str(a.dtype)] for k, a in sorted(arrays.items())}


def save_tree_checkpoint(run_dir: Path, tree, header: dict) -> Path:
    """:func:`save_checkpoint` of a pytree, each leaf under its key path, with its layout."""
    arrays = tree_arrays(tree)
    return save_checkpoint(run_dir, arrays, {**header, "layout": tree_layout(arrays)})


def _more(names: list[str]) -> str:
    return f"{names[0]}" + (f" (and {len(names) - 1} more)" if len(names) > 1 else "")


def _spec(leaf) -> jax.ShapeDtypeStruct:
    if not hasattr(leaf, "dtype"):
        leaf = np.asarray(leaf)
    return jax.ShapeDtypeStruct(tuple(leaf.shape), np.dtype(leaf.dtype))


def restore_tree(like, arrays: dict[str, np.ndarray], layout: dict | None = None):
    """``like`` (a state of this run's structure: arrays, or ``jax.ShapeDtypeStruct``) with
    its leaves read from ``arrays`` by key path; raises :class:`CheckpointError` naming the
    first path that is missing, extra, or of another shape or dtype. ``layout`` (the
    header's) must agree with the arrays too."""
    flat, treedef = jax.tree_util.tree_flatten_with_path(like)
    want = {jax.tree_util.keystr(path): _spec(leaf) for path, leaf in flat}
    if layout is not None and layout != (have := tree_layout(arrays)):
        diff = sorted(k for k in set(layout) | set(have) if layout.get(k) != have.get(k))
        raise CheckpointError(f"checkpoint is corrupt (its layout does not match its arrays at "
                              f"{_more(diff)})")  # fmt: skip
    missing = [k for k in want if k not in arrays]
    if missing:
        raise CheckpointError(f"the checkpoint has no state at {_more(missing)}, which this "
                              f"run's state has (another version wrote it)")  # fmt: skip
    extra = [k for k in arrays if k not in want]
    if extra:
        raise CheckpointError(f"the checkpoint holds state at {_more(extra)}, which this run's "
                              f"state does not have")  # fmt: skip
    for k, leaf in want.items():
        a = arrays[k]
        if a.shape != leaf.shape or a.dtype != leaf.dtype:
            raise CheckpointError(f"the checkpoint's {k} is {a.dtype}{list(a.shape)}, this run's "
                                  f"is {leaf.dtype}{list(leaf.shape)}")  # fmt: skip
    return jax.tree_util.tree_unflatten(treedef, [arrays[k] for k in want])


def load_latest(run_dir: Path, expected_hash: str, warn=print):
    """The newest usable checkpoint of ``run_dir``: the latest, else the previous one.

    Returns ``(arrays, header, path)``. A refused latest checkpoint is reported through
    ``warn`` and left on disk untouched.
    """
    run_dir = Path(run_dir)
    errors = []
    for name in (LATEST, PREVIOUS):
        path = run_dir / name
        if not path.exists():
            continue
        try:
            arrays, header = load_checkpoint(path, expected_hash)
        except CheckpointError as err:
            errors.append(str(err))
            continue
        for e in errors:
            warn(f"mbrax: warning: {e}; resuming from {path.name} instead")
        return arrays, header, path
    if errors:
        raise CheckpointError("; ".join(errors))
    raise CheckpointError(f"no checkpoint in {run_dir} to resume from")
