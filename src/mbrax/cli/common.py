"""What every command shares: the one-line user error, tyro parsing (with the config
dataclasses as nested flags), the progress bar, and the run directory and loop of the stepped
`train` commands (:func:`open_run`, :func:`run_stepped`)."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import itertools
import re
import sys
import time
import typing
from typing import Annotated, Literal

import tyro
from tyro.constructors import ConstructorRegistry, StructConstructorSpec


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


def check_choices(cfg) -> None:
    """Raise ValueError for a ``Literal`` field of the config dataclass ``cfg`` that holds none
    of its choices (the CLI parses them as strings; the configs name their own)."""
    hints = typing.get_type_hints(type(cfg))
    for f in dataclasses.fields(cfg):
        value, hint = getattr(cfg, f.name), hints[f.name]
        if typing.get_origin(hint) is Literal and value not in typing.get_args(hint):
            name, choices = f.name.replace("_", " "), ", ".join(map(str, typing.get_args(hint)))
            raise ValueError(f"unknown {name} '{value}'; choose one of: {choices}")


def unchecked(cls, **kw):
    """An instance of the frozen dataclass ``cls`` without its ``__post_init__`` checks (they
    run when it is completed with ``dataclasses.replace``)."""
    obj = object.__new__(cls)
    for f in dataclasses.fields(cls):
        if f.name in kw:
            value = kw[f.name]
        elif f.default_factory is not dataclasses.MISSING:
            value = f.default_factory()
        else:
            value = f.default
        object.__setattr__(obj, f.name, value)
    return obj


def _one_line(helptext):
    """A field's help as one paragraph (tyro keeps a docstring's line breaks)."""
    if not callable(helptext):
        return helptext and " ".join(helptext.split())
    return lambda: _one_line(helptext())


def config_registry(aliases: dict[type, dict[str, tuple[str, ...] | None]],
                    deferred: tuple[type, ...] = ()) -> ConstructorRegistry:  # fmt: skip
    """How tyro parses the config dataclasses that are the keys of ``aliases``, nested by field:
    ``aliases[cls][field]`` gives the field extra flag names (``("--horizon",)`` beside
    ``--planner.horizon``), or hides it (None: its default stands). A ``Literal`` field is
    parsed as a string shown with its choices, so that the config's own check names a bad one;
    a config that refuses its values is a `UsageError`. The classes in ``deferred`` are built
    without their checks (complete them with ``dataclasses.replace``)."""
    registry = ConstructorRegistry()
    busy: set[type] = set()

    @registry.struct_rule
    def rule(info):
        cls = info.type
        if cls not in aliases or cls in busy:
            return None
        busy.add(cls)  # the default rule, underneath this one
        try:
            spec = ConstructorRegistry.get_struct_spec(info)
        finally:
            busy.discard(cls)
        if not isinstance(spec, StructConstructorSpec):
            return spec
        fields = []
        for f in spec.fields:
            kw, tp = {}, f.type
            if typing.get_origin(tp) is Literal:
                kw["metavar"] = "{" + ",".join(map(str, typing.get_args(tp))) + "}"
                tp = str
            names = aliases[cls].get(f.name, ())
            if names is None:
                tp = Annotated[tp, tyro.conf.Suppress]
            else:
                tp = Annotated[tp, tyro.conf.arg(aliases=names or None, **kw)]
            fields.append(dataclasses.replace(f, type=tp, helptext=_one_line(f.helptext)))

        def instantiate(**kw):
            if cls in deferred:
                return unchecked(cls, **kw)
            try:
                cfg = spec.instantiate(**kw)
                check_choices(cfg)
            except ValueError as err:
                raise UsageError(str(err)) from None
            return cfg

        instantiate.__doc__ = cls.__doc__  # the description tyro shows
        return StructConstructorSpec(instantiate=instantiate, fields=tuple(fields))

    return registry


def _parse(cls, argv: list[str], prog: str, default=None):
    """tyro, with its parse errors turned into one line (``cls.registry``, where it has one,
    says how its nested configs are parsed); ``default``, an instance of ``cls``, gives the
    flags' defaults (a preset)."""
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            return tyro.cli(cls, args=argv, prog=prog, registry=getattr(cls, "registry", None),
                            default=default)  # fmt: skip
    except SystemExit as exc:
        if exc.code in (0, None):
            sys.stderr.write(err.getvalue())
            raise
        text = re.sub(r"\x1b\[[0-9;]*m", "", err.getvalue())
        lines = [ln.strip(" │╭╮╰╯─┃━") for ln in text.splitlines()]
        if text.lstrip().startswith("╭"):  # a box: its title, the message, a rule, the help
            lines = list(itertools.takewhile(bool, lines[1:]))
        lines = [ln for ln in lines if ln and not ln.lower().startswith(("usage", "for full"))]
        msg = " ".join(" ".join(lines).split()) or "invalid arguments"
        raise UsageError(msg[:300]) from None


def open_run(out, resolved: dict, identity, *, resume_like=None, adopt=None, write_rows=None):
    """A new run directory for ``resolved``, or, with ``resume_like`` (a state of this run's
    structure), the run in ``out`` resumed: its config.json must have this run's identity
    (``config_hash(identity(config))``) and its newest usable checkpoint is read into that
    structure; ``adopt(state, header) -> state`` may refuse it (``UsageError``) or adapt it
    before anything is written. Then an extended run's config.json is rewritten and
    ``write_rows(out, rows)`` rewrites the metrics with the checkpoint's rows (dropping a row
    whose checkpoint never landed). Returns ``(run_hash, state, rows)``, state None and rows
    empty for a new run. A write that fails (a full disk) is one line and exit status 1
    (:class:`~mbrax.runs.runner.RunStopped`), the run as it was."""
    import json

    from mbrax.runs.checkpoint import CheckpointError, config_hash
    from mbrax.runs.rundir import RunDirError, prepare_run_dir, rewrite_config
    from mbrax.runs.runner import restore_state, stop_run, write_failure

    def failed(err: OSError, again: str):
        return stop_run(f"{write_failure(err)}; free space and {again}", 1)

    run_hash = config_hash(identity(resolved))
    if resume_like is None:
        try:
            prepare_run_dir(out, resolved)
        except RunDirError as err:
            raise UsageError(str(err)) from None
        except OSError as err:
            raise failed(err, "run the command again") from None
        return run_hash, None, []
    try:
        stored = json.loads((out / "config.json").read_text())
        if config_hash(identity(stored)) != run_hash:
            raise UsageError(f"cannot resume {out}: its config.json does not match its run")
        state, header = restore_state(out, run_hash, resume_like,
                                      warn=lambda m: print(m, file=sys.stderr))  # fmt: skip
        if adopt is not None:
            state = adopt(state, header)
    except (CheckpointError, ValueError) as err:
        raise UsageError(f"cannot resume: {err}") from None
    rows = header["rows"]
    try:
        if stored != json.loads(json.dumps(resolved)):
            rewrite_config(out, resolved)  # extended: the config now says how far it goes
        write_rows(out, rows)
    except OSError as err:
        raise failed(err, "run the command again (the run is as it was)") from None
    return run_hash, state, rows


def print_stepped_summary(out, rows: list[dict], seconds: float) -> None:
    """The last lines of a stepped run (``train sac``, ``mbpo``, ``mpq``, ...): its time, env
    steps, last and best return, and the files it wrote."""
    best = max(r["return"] for r in rows)
    print(f"done in {seconds:.0f} s; {rows[-1]['env_steps']} env steps, "
          f"last return {rows[-1]['return']:.1f}, best {best:.1f}")  # fmt: skip
    for name in ("config.json", "metrics.csv", "learning_curve.png", "checkpoint.npz"):
        if (out / name).exists():
            print(f"  {out / name}")


def run_stepped(iterate, state, recorder, *, done: int, total: int, quiet: bool, label: str,
                title: str, bar_total: int, bar_done: int, loss_key: str, loss_name: str,
                unit: str = "env steps", digits: int = 4, per_iteration: bool = False,
                summary=None):  # fmt: skip
    """The loop of a stepped `train` command after :func:`open_run`: iterations ``done`` to
    ``total`` through the runner (``recorder`` holds the rows so far; the wall time goes on from
    the last one's), a progress bar of ``bar_total`` (env steps by each row's ``env_steps``, or
    one a row with ``per_iteration``) showing the return and ``row[loss_key]``, then the learning
    curve (``title``) and the summary lines (:func:`print_stepped_summary`, or ``summary(state,
    elapsed)`` in their place, ``elapsed()`` the run's seconds so far). Returns the last
    state."""
    from mbrax.runs.rundir import plot_learning_curve
    from mbrax.runs.runner import run_iterations

    rows = recorder.rows
    t_start = time.perf_counter() - (rows[-1]["wall_s"] if rows else 0.0)
    progress = _progress(quiet, unit=unit, loss_name=loss_name)
    with progress:
        bar = progress.add_task(label, total=bar_total, completed=bar_done, ret="-", loss="-")

        def on_row(row: dict) -> None:
            loss = row[loss_key]
            where = {"advance": 1} if per_iteration else {"completed": row["env_steps"]}
            progress.update(bar, **where, ret=f"{row['return']:.1f}",
                            loss="-" if loss != loss else f"{loss:.{digits}f}")  # fmt: skip

        wall = lambda: time.perf_counter() - t_start  # noqa: E731
        try:
            state = run_iterations(iterate, state, done=done, total=total, recorder=recorder,
                                   on_row=on_row, wall=wall)  # fmt: skip
        finally:
            recorder.close()
    plot_learning_curve(recorder.out, title)
    if summary is None:
        print_stepped_summary(recorder.out, recorder.rows, wall())
    else:
        summary(state, wall)
    return state
