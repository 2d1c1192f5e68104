"""Identification data from a file: a ``.csv`` with named columns or an ``.npz``, checked.

States are in the physical model's layout of :mod:`mbrax.models.physics`, x = [q, q'] (SI
units, angles in radians and zero hanging down, as in the built-in tasks), one named column
per component (:data:`STATE_NAMES`):

* pendulum: ``theta, theta_dot``;
* cartpole: ``x, theta, x_dot, theta_dot`` (cart position, pole angle, their rates);
* acrobot: ``theta1, theta2, theta1_dot, theta2_dot`` (``theta2`` relative to link 1).

The action column is ``u``: the actuator command, turned into a force or torque by the
parameter ``gear`` (tau = gear * u; with u in newtons or newton metres, fix ``gear=1``).
Two layouts, told apart by the ``next_`` columns:

* transitions: one row per step, the state columns, ``u`` and the state after the step,
  ``next_`` + each state name (``next_x, next_theta, ...``); rows need not be in order;
* trajectories: one row per time step, the state columns and ``u`` (the action applied from
  that row's state to the next row's); an optional ``episode`` column (any labels; the rows
  of an episode consecutive, in time order) separates trajectories, which the windows of a
  fit never cross; the ``u`` of an episode's last row is not used and may be left empty.

An ``.npz`` holds either the same columns as 1-D arrays, or stacked arrays in the state order
above: ``states [N, S]``, ``actions [N, A]``, ``next_states [N, S]`` (transitions), or
``states [(E,) T + 1, S]``, ``actions [(E,) T, A]`` (trajectories, E episodes of T steps).

The time step may come with the file: an ``.npz`` scalar ``dt``, or a ``t`` column of times
(uniform within each episode; for transitions ``t`` and ``next_t``). Columns with other names
are ignored. Every check raises ``ValueError`` with a one-line message.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import NamedTuple

import numpy as np

from mbrax.sysid.data import Dataset, make_dataset, transitions_dataset

STATE_NAMES = {
    "pendulum": ("theta", "theta_dot"),
    "cartpole": ("x", "theta", "x_dot", "theta_dot"),
    "acrobot": ("theta1", "theta2", "theta1_dot", "theta2_dot"),
}
ACTION_NAMES = ("u",)
NEXT = "next_"
DT_RTOL = 1e-3  # times closer to uniform than this (relative) give one time step


class SysIdData(NamedTuple):
    """Checked data: per episode xs[T + 1, S], us[T, A] (trajectories), or one block of
    transitions xs[N, S], us[N, A] -> next_xs[N, S]; ``dt`` the time step the file gives."""

    layout: str  # "transitions" or "trajectories"
    xs: tuple[np.ndarray, ...]
    us: tuple[np.ndarray, ...]
    next_xs: np.ndarray | None
    dt: float | None

    def describe(self) -> str:
        if self.layout == "transitions":
            return f"{len(self.xs[0])} transitions"
        steps = sum(len(u) for u in self.us)
        return f"{steps} steps in {len(self.us)} trajector{'y' if len(self.us) == 1 else 'ies'}"


def read_data(path: str | Path, system: str) -> SysIdData:
    """Read and check the identification data of ``system`` in ``path`` (.csv or .npz)."""
    if system not in STATE_NAMES:
        raise ValueError(f"unknown system '{system}'; choose one of {', '.join(STATE_NAMES)}")
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in (".csv", ".npz"):
        raise ValueError(f"unknown extension '{path.suffix}' of {path}: give a .csv or .npz file")
    if not path.is_file():
        raise ValueError(f"no data file {path}")
    if ext == ".csv":
        return _from_columns(_read_csv(path), system, str(path), csv_rows=True, dt=None)
    return _read_npz(path, system)


def windows(data: SysIdData, horizon: int = 1) -> Dataset:
    """The fit's windows of ``horizon`` steps (never across trajectories)."""
    if data.layout == "transitions":
        if horizon != 1:
            raise ValueError(f"horizon {horizon} needs the trajectories layout (the "
                             "transitions layout gives one-step windows only)")  # fmt: skip
        return transitions_dataset(data.xs[0], data.us[0], data.next_xs)
    for i, u in enumerate(data.us):
        if len(u) < horizon:
            which = f"episode {i + 1} of {len(data.us)}" if len(data.us) > 1 else "the trajectory"
            raise ValueError(f"too few rows: {which} has {len(u)} steps ({len(u) + 1} rows), "
                             f"fewer than the horizon {horizon}")  # fmt: skip
    parts = [make_dataset(x, u, horizon) for x, u in zip(data.xs, data.us, strict=True)]
    return Dataset(*(np.concatenate(f, axis=0) for f in zip(*parts, strict=True)))


def resolve_dt(file_dt: float | None, given: float | None, source: str) -> float:
    """The time step: ``given`` (--dt) or the file's, which must agree when both are there."""
    if given is not None and not (np.isfinite(given) and given > 0):
        raise ValueError(f"the time step must be positive, got {given}")
    if file_dt is None:
        if given is None:
            raise ValueError(f"{source} carries no time step (an npz 'dt' or a 't' column): "
                             "give --dt")  # fmt: skip
        return float(given)
    if given is not None and abs(given - file_dt) > DT_RTOL * file_dt:
        raise ValueError(f"--dt {given} contradicts the time step {file_dt:.6g} of {source}")
    return float(file_dt if given is None else given)


# ---------------------------------------------------------------------------------------------
# Reading


def _read_csv(path: Path) -> dict[str, tuple[list[str], list[int]]]:
    """Columns of a CSV file: name -> (cells, file line numbers), blank lines skipped."""
    try:
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.reader(f)
            rows, lines = [], []
            header = None
            for row in reader:
                if not any(cell.strip() for cell in row):
                    continue
                if header is None:
                    header = [cell.strip() for cell in row]
                    header_line = reader.line_num
                    continue
                rows.append(row)
                lines.append(reader.line_num)
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise ValueError(f"cannot read {path} as CSV: {_reason(err)}") from None
    if header is None:
        raise ValueError(f"{path} is empty: expected a header row of column names")
    dup = sorted({h for h in header if header.count(h) > 1})
    if dup or "" in header:
        what = f"duplicate column(s) {', '.join(dup)}" if dup else "an unnamed column"
        raise ValueError(f"{path}: the header (line {header_line}) has {what}")
    for row, line in zip(rows, lines, strict=True):
        if len(row) != len(header):
            raise ValueError(f"{path}: line {line} has {len(row)} fields, the header "
                             f"{len(header)}")  # fmt: skip
    return {h: ([row[j] for row in rows], lines) for j, h in enumerate(header)}


def _read_npz(path: Path, system: str) -> SysIdData:
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: np.asarray(f[k]) for k in f.files}
    except Exception as err:  # a bad zip, a pickled object array, an unreadable file
        raise ValueError(f"cannot read {path} as npz: {_reason(err)}") from None
    dt = None
    if "dt" in arrays:
        a = arrays.pop("dt")
        if a.size != 1 or not np.issubdtype(a.dtype, np.number):
            raise ValueError(f"{path}: 'dt' must be a number, got an array of shape {a.shape}")
        dt = float(a.reshape(()))
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"{path}: the time step 'dt' must be positive, got {dt}")
    if "states" in arrays:
        return _from_stacked(arrays, system, str(path), dt)
    cols = {}
    for k, a in arrays.items():
        if a.ndim != 1:
            raise ValueError(f"{path}: array '{k}' has shape {a.shape}; the column form wants "
                             "1-D arrays (or give stacked 'states' and 'actions')")  # fmt: skip
        cols[k] = (a, None)
    return _from_columns(cols, system, str(path), csv_rows=False, dt=dt)


def _reason(err: Exception) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    return text[:200]


# ---------------------------------------------------------------------------------------------
# Checking


def _where(i: int, lines) -> str:
    return f"row {i + 1}" + (f" (line {lines[i]})" if lines is not None else "")


def _numbers(name: str, cells, lines, source: str, allow_empty=None) -> np.ndarray:
    """A column as float64, every value finite except the rows ``allow_empty`` marks."""
    if isinstance(cells, np.ndarray) and not np.issubdtype(cells.dtype, np.number):
        raise ValueError(f"{source}: array '{name}' is not numeric (dtype {cells.dtype})")
    if isinstance(cells, np.ndarray):
        v = cells.astype(np.float64)
    else:
        v = np.empty(len(cells))
        for i, c in enumerate(cells):
            c = c.strip()
            try:
                v[i] = float(c) if c else np.nan
            except ValueError:
                raise ValueError(f"{source}: column '{name}' {_where(i, lines)}: '{c[:20]}' is "
                                 "not a number") from None  # fmt: skip
    bad = ~np.isfinite(v)
    if allow_empty is not None:
        bad &= ~allow_empty
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        what = "is empty" if not isinstance(cells, np.ndarray) and not cells[i].strip() else (
            f"is {v[i]}")  # fmt: skip
        kind = "array" if isinstance(cells, np.ndarray) else "column"
        more = f" ({int(bad.sum())} such rows)" if bad.sum() > 1 else ""
        raise ValueError(f"{source}: {kind} '{name}' {_where(i, lines)} {what}: every value "
                         f"must be finite{more}")  # fmt: skip
    return v


def _require(cols, names, source, layout) -> None:
    missing = [n for n in names if n not in cols]
    if missing:
        raise ValueError(f"{source}: missing column(s) {', '.join(missing)} ({layout} layout "
                         f"wants {', '.join(names)})")  # fmt: skip


def _from_columns(cols, system: str, source: str, *, csv_rows: bool, dt) -> SysIdData:
    states = STATE_NAMES[system]
    lengths = {k: len(c) for k, (c, _) in cols.items()}
    if not csv_rows and len(set(lengths.values())) > 1:
        first = next(k for k in (*states, *ACTION_NAMES, *cols) if k in lengths)
        other = next(k for k in lengths if lengths[k] != lengths[first])
        raise ValueError(f"{source}: mismatched lengths: '{first}' has {lengths[first]} rows, "
                         f"'{other}' {lengths[other]}")  # fmt: skip
    n = next(iter(lengths.values()), 0)
    lines = next(iter(cols.values()))[1] if cols else None
    if any(k.startswith(NEXT) for k in cols):
        wanted = (*states, *ACTION_NAMES, *(NEXT + s for s in states))
        _require(cols, wanted, source, "transitions")
        if n == 0:
            raise ValueError(f"{source}: too few rows: no transitions")
        num = {k: _numbers(k, *cols[k], source) for k in wanted}
        x = np.stack([num[s] for s in states], -1)
        u = np.stack([num[a] for a in ACTION_NAMES], -1)
        x_next = np.stack([num[NEXT + s] for s in states], -1)
        if "t" in cols and NEXT + "t" in cols:
            t0, t1 = _numbers("t", *cols["t"], source), _numbers("next_t", *cols["next_t"], source)
            dt = _uniform(t1 - t0, source, "next_t - t", lines, dt)
        return SysIdData("transitions", (x,), (u,), x_next, dt)

    _require(cols, (*states, *ACTION_NAMES), source, "trajectories")
    if n == 0:
        raise ValueError(f"{source}: too few rows: no data")
    if "episode" in cols:
        ep = [str(c).strip() for c in cols["episode"][0]]
        new = np.array([i == 0 or ep[i] != ep[i - 1] for i in range(n)], bool)
    else:
        new = np.zeros(n, bool)
        new[:1] = True
    starts = np.flatnonzero(new)
    ends = np.append(starts[1:], n)  # exclusive
    last = np.zeros(n, bool)
    last[ends - 1] = True
    x = np.stack([_numbers(s, *cols[s], source) for s in states], -1)
    u = np.stack([_numbers(a, *cols[a], source, allow_empty=last) for a in ACTION_NAMES], -1)
    if "t" in cols:
        t = _numbers("t", *cols["t"], source)
        diffs = np.concatenate([np.diff(t[a:b]) for a, b in zip(starts, ends, strict=True)])
        if diffs.size:
            rows = np.concatenate([np.arange(a + 1, b) for a, b in zip(starts, ends, strict=True)])
            dt = _uniform(diffs, source, "the spacing of 't'", lines, dt, rows)
    xs = tuple(x[a:b] for a, b in zip(starts, ends, strict=True))
    us = tuple(u[a : b - 1] for a, b in zip(starts, ends, strict=True))
    return SysIdData("trajectories", xs, us, None, dt)


def _from_stacked(arrays, system: str, source: str, dt) -> SysIdData:
    names = STATE_NAMES[system]
    s_dim = len(names)
    transitions = "next_states" in arrays
    wanted = ("states", "actions", "next_states") if transitions else ("states", "actions")
    missing = [k for k in wanted if k not in arrays]
    if missing:
        raise ValueError(f"{source}: missing array(s) {', '.join(missing)} (stacked "
                         f"{'transitions' if transitions else 'trajectories'} want "
                         f"{', '.join(wanted)})")  # fmt: skip
    a = {k: arrays[k] for k in wanted}
    for k, v in a.items():
        if not np.issubdtype(v.dtype, np.number):
            raise ValueError(f"{source}: array '{k}' is not numeric (dtype {v.dtype})")
        bad = ~np.isfinite(v)
        if bad.any():
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(f"{source}: array '{k}' at index {idx} is {v[idx]}: every value "
                             "must be finite")  # fmt: skip
    x = a["states"].astype(np.float64)
    if x.ndim not in ((2,) if transitions else (2, 3)) or x.shape[-1] != s_dim:
        want = "[N, S]" if transitions else "[T + 1, S] or [E, T + 1, S]"
        raise ValueError(f"{source}: 'states' has shape {x.shape}; want {want} with S = {s_dim} "
                         f"({', '.join(names)})")  # fmt: skip
    u = a["actions"].astype(np.float64)
    if u.ndim == x.ndim - 1 and len(ACTION_NAMES) == 1:
        u = u[..., None]
    if u.ndim != x.ndim or u.shape[-1] != len(ACTION_NAMES):
        raise ValueError(f"{source}: 'actions' has shape {a['actions'].shape}, which does not "
                         f"go with 'states' {x.shape}")  # fmt: skip
    if transitions:
        x_next = a["next_states"].astype(np.float64)
        if x_next.shape != x.shape or len(u) != len(x):
            raise ValueError(f"{source}: mismatched lengths: 'states' {x.shape}, 'actions' "
                             f"{u.shape}, 'next_states' {x_next.shape}")  # fmt: skip
    else:
        if x.ndim == 2:
            x, u = x[None], u[None]
        if u.shape[0] != x.shape[0] or u.shape[1] + 1 != x.shape[1]:
            raise ValueError(f"{source}: mismatched lengths: 'states' {a['states'].shape} needs "
                             f"one step more than 'actions' {a['actions'].shape}")  # fmt: skip
    if len(x) == 0 or x.shape[-2] < (1 if transitions else 2):
        raise ValueError(f"{source}: too few rows: 'states' has shape {a['states'].shape}")
    if transitions:
        return SysIdData("transitions", (x,), (u,), x_next, dt)
    return SysIdData("trajectories", tuple(x), tuple(u), None, dt)


def _uniform(diffs, source, what, lines, dt, rows=None) -> float:
    """The one time step of ``diffs`` (all within DT_RTOL of their median), checked against
    a ``dt`` the file also gives."""
    step = float(np.median(diffs))
    off = np.abs(diffs - step) > DT_RTOL * abs(step)
    if not step > 0 or off.any():
        i = int(np.flatnonzero(off)[0]) if off.any() else 0
        row = int(rows[i]) if rows is not None else i
        raise ValueError(
            f"{source}: time steps are not uniform and positive ({what} is "
            f"{diffs[i]:.6g} at {_where(row, lines)}, the median {step:.6g})"
        )
    if dt is not None and abs(dt - step) > DT_RTOL * dt:
        raise ValueError(f"{source}: its 'dt' {dt} contradicts its times (steps of {step:.6g})")
    return step


__all__ = ["ACTION_NAMES", "NEXT", "STATE_NAMES", "SysIdData", "read_data", "resolve_dt",
           "windows"]  # fmt: skip
