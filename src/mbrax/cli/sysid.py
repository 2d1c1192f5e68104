"""`mbrax sysid`: identify physical parameters, from a built-in task's simulator (--task) or
from the user's own recorded data (--data FILE --system NAME, read by :mod:`mbrax.sysid.io`)."""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import jax.numpy as jnp
import numpy as np
import tyro

from mbrax.cli.common import UsageError

# the parameters identified by default, the gear (and, for the acrobot, link 1) known: what
# the built-in tasks declare in their ``free_params``
DEFAULT_FREE = {
    "cartpole": ("cart_mass", "pole_mass", "pole_length", "cart_friction"),
    "pendulum": ("mass", "length", "damping"),
    "acrobot": ("mass2", "com2", "inertia2", "damping1", "damping2"),
}
# where a free parameter's default is 0 (friction), its initial guess unless --guess
ZERO_DEFAULT_GUESS = 0.1
# the simulator options and what they mean when not given
SIM_DEFAULTS = {"task": "cartpole-swingup", "signal": "random-steps", "steps": 300, "seed": 0,
                "guess_scale": 1.4, "process_noise": 0.0, "obs_noise": 0.0}  # fmt: skip
Repeatable = tyro.conf.UseAppendAction


@dataclass(frozen=True)
class SysidArgs:
    """Identify physical parameters: a built-in task's from data of its own simulator
    (--task), or a cart-pole's, pendulum's or acrobot's from your recorded data (--data FILE
    --system NAME). Data columns: the state in the model's layout, cartpole x, theta, x_dot,
    theta_dot; pendulum theta, theta_dot; acrobot theta1, theta2, theta1_dot, theta2_dot
    (angles zero hanging down), the action u (force = gear * u), and for transitions
    next_x, next_theta, ...; without next_ columns the rows are trajectories (optional
    episode column). See mbrax.sysid.io."""

    task: str | None = None
    """built-in task whose simulator gives the data (default cartpole-swingup); not with --data"""
    data: Path | None = None
    """your own data: a .csv with named columns or an .npz (transitions or trajectories)"""
    system: Literal["cartpole", "pendulum", "acrobot"] | None = None
    """the physical system of --data (required with it)"""
    dt: float | None = None
    """time step of --data in seconds (required unless the file has an npz 'dt' or a 't'
    column)"""
    signal: Literal["random-steps", "chirp", "prbs", "zero"] | None = None
    """simulator excitation (default random-steps); 'zero' shows what unexciting data look
    like"""
    steps: int | None = None
    """simulator steps (default 300)"""
    seed: int | None = None
    """simulator seed (default 0)"""
    free: tuple[str, ...] | None = None
    """parameters to identify (default: an identifiable set with the gear known: cartpole
    cart_mass pole_mass pole_length cart_friction; pendulum mass length damping; acrobot
    mass2 com2 inertia2 damping1 damping2, less any --fixed)"""
    fixed: Annotated[tuple[str, ...], Repeatable] = ()
    """NAME=VALUE, repeatable, with --data: a known parameter's value (e.g. gear=1 when u is
    in newtons); the parameters neither free nor fixed keep the system's params defaults
    (CartPoleParams, PendulumParams, AcrobotParams in mbrax.models.physics)"""
    guess: Annotated[tuple[str, ...], Repeatable] = ()
    """NAME=VALUE, repeatable, with --data: initial guess of a free parameter (default: the
    system's params default, 0.1 where that is 0)"""
    guess_scale: float | None = None
    """simulator: initial guess of every free parameter, its true value times this (default
    1.4)"""
    horizon: int = 1
    """residuals of k-step rollouts (multiple shooting) instead of one-step ones"""
    substeps: int = 2
    """RK4 substeps of the identified model (the simulator uses its own integrator)"""
    process_noise: float | None = None
    """simulator process noise (default 0)"""
    obs_noise: float | None = None
    """noise added to the simulator's recorded states (default 0)"""
    out: Path | None = None
    """also write the result as JSON to this file (for train ilqr/pets --params FILE)"""


def sysid_cmd(args: SysidArgs) -> dict:
    for name in ("horizon", "substeps"):
        if getattr(args, name) <= 0:
            raise UsageError(f"{name} must be positive, got {getattr(args, name)}")
    if args.data is not None:
        return _from_data(args)
    return _from_simulator(args)


@functools.cache
def _step(dt: float, substeps: int):
    """The model's step function, one per (dt, substeps): repeated fits of data of the same
    shapes in one process reuse the compiled identification."""
    from mbrax.models import physics

    return physics.make_step(dt, "rk4", substeps)


def _identify(step, data, init, free, horizon):
    import warnings

    from mbrax import sysid

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", sysid.SysIdWarning)  # printed in the table
        return sysid.identify(step, data, init, free, horizon=horizon)


def _summary(res) -> dict:
    return {
        "names": list(res.names),
        "estimates": {n: float(getattr(res.params, n)) for n in res.names},
        "std_errors": dict(zip(res.names, map(float, res.std_errors), strict=True)),
    }


def _write(out: Path | None, summary: dict) -> None:
    if out is not None:
        out.write_text(json.dumps(summary, indent=2) + "\n")
        print(f"  {out}")


# ---------------------------------------------------------------------------------------------
# A built-in task's simulator


def _from_simulator(args: SysidArgs) -> dict:
    import jax

    from mbrax import sysid, tasks
    from mbrax.data import excitation
    from mbrax.models import physics
    from mbrax.models.physics_model import task_params

    data_only = [f"--{n.replace('_', '-')}" for n in ("system", "dt", "fixed", "guess")
                 if getattr(args, n) not in (None, ())]  # fmt: skip
    if data_only:
        raise UsageError(f"{', '.join(data_only)} go(es) with --data FILE (your own data); a "
                         "task's simulator knows its parameters")  # fmt: skip
    a = {k: SIM_DEFAULTS[k] if getattr(args, k) is None else getattr(args, k) for k in SIM_DEFAULTS}
    known = a["task"] in tasks.BUILTIN_TASKS
    task = tasks.make(a["task"], process_noise=a["process_noise"]) if known else None
    if task is None or not task.free_params:
        with_physics = [n for n in sorted(tasks.BUILTIN_TASKS) if tasks.make(n).free_params]
        raise UsageError(f"sysid supports the built-in tasks with a physical model "
                         f"({', '.join(with_physics)}); got '{a['task']}'")  # fmt: skip
    if a["steps"] <= 0:
        raise UsageError(f"steps must be positive, got {a['steps']}")
    if a["guess_scale"] <= 0:
        raise UsageError(f"guess scale must be positive, got {a['guess_scale']}")
    true = task_params(task)
    free = args.free or task.free_params
    unknown = [f for f in free if f not in true._fields]
    if unknown:
        raise UsageError(f"unknown parameter(s) {', '.join(unknown)}; "
                         f"{a['task']} has {', '.join(true._fields)}")  # fmt: skip
    key = jax.random.PRNGKey(a["seed"])
    k_sig, k_run, k_noise = jax.random.split(key, 3)
    if a["signal"] == "random-steps":
        actions = excitation.random_steps(k_sig, a["steps"], 1)
    elif a["signal"] == "chirp":
        actions = excitation.chirp(k_sig, a["steps"], 1, dt=task.spec.dt)
    elif a["signal"] == "prbs":
        actions = excitation.prbs(k_sig, a["steps"], 1)
    else:
        actions = jnp.zeros((a["steps"], 1))
    xs, us = sysid.collect(task, k_run, actions)
    xs = physics.from_task_state(true, xs)
    if a["obs_noise"] > 0:
        xs = xs + a["obs_noise"] * jax.random.normal(k_noise, xs.shape)
    guess = true._replace(**{f: getattr(true, f) * a["guess_scale"] for f in free})
    res = _identify(_step(task.spec.dt, args.substeps), (xs, us), guess, free, args.horizon)
    print(f"{a['task']}: {a['steps']} steps of {a['signal']} excitation, seed {a['seed']}")
    print(sysid.format_table(res, true))
    summary = {"task": a["task"], "system": task.system, "substeps": args.substeps,
               "signal": a["signal"], "steps": a["steps"], **_summary(res),
               "true": {n: float(getattr(true, n)) for n in res.names},
               "warnings": list(res.warnings), "converged": bool(res.converged)}  # fmt: skip
    _write(args.out, summary)
    return summary


# ---------------------------------------------------------------------------------------------
# The user's own data


def _assignments(items, flag: str, fields, system: str) -> dict[str, float]:
    """NAME=VALUE pairs of a repeatable flag, each a field of the system's params."""
    out: dict[str, float] = {}
    for item in items:
        name, eq, text = item.partition("=")
        name = name.strip()
        try:
            value = float(text) if eq and name else None
        except ValueError:
            value = None
        if value is None or not math.isfinite(value):
            raise UsageError(f"malformed {flag} '{item}': want NAME=VALUE with a finite number "
                             f"(e.g. {flag} {fields[-1]}=1.0)")  # fmt: skip
        if name not in fields:
            raise UsageError(f"unknown parameter(s) {name} in {flag}; {system} has "
                             f"{', '.join(fields)}")  # fmt: skip
        if name in out:
            raise UsageError(f"{flag} {name} given twice")
        out[name] = value
    return out


def _data_params(args: SysidArgs, params_cls):
    """The free parameters and the initial params (fixed values, guesses, defaults)."""
    system, defaults = args.system, params_cls()
    fields = defaults._fields
    fixed = _assignments(args.fixed, "--fixed", fields, system)
    guess = _assignments(args.guess, "--guess", fields, system)
    free = tuple(args.free or (n for n in DEFAULT_FREE[system] if n not in fixed))
    unknown = [f for f in free if f not in fields]
    if unknown:
        raise UsageError(f"unknown parameter(s) {', '.join(unknown)}; {system} has "
                         f"{', '.join(fields)}")  # fmt: skip
    if not free:
        raise UsageError("no parameter left to identify: give --free NAMES")
    if len(set(free)) != len(free):
        raise UsageError(f"--free names a parameter twice: {' '.join(free)}")
    both = [f for f in free if f in fixed]
    if both:
        raise UsageError(f"{', '.join(both)}: both --free and --fixed")
    stray = [g for g in guess if g not in free]
    if stray:
        raise UsageError(f"--guess {', '.join(stray)}: not free (free: {', '.join(free)})")
    init = defaults._replace(**fixed)
    start = {f: getattr(init, f) if getattr(init, f) != 0 else ZERO_DEFAULT_GUESS for f in free}
    init = init._replace(**{f: guess.get(f, start[f]) for f in free})
    nonpositive = [f for f in free if not getattr(init, f) > 0]
    if nonpositive:
        raise UsageError(f"free parameter(s) {', '.join(nonpositive)} need a positive "
                         "initial guess (fitted in log space): give --guess "
                         f"{nonpositive[0]}=VALUE")  # fmt: skip
    return free, fixed, init


def _from_data(args: SysidArgs) -> dict:
    from mbrax import sysid
    from mbrax.models import physics
    from mbrax.sysid import io

    sim_only = [f"--{k.replace('_', '-')}" for k in SIM_DEFAULTS if getattr(args, k) is not None]
    if sim_only:
        raise UsageError(f"--data and {', '.join(sim_only)} do not mix: the simulator "
                         "options are for --task data, --data is fitted as recorded")  # fmt: skip
    if args.system is None:
        raise UsageError(f"--data needs --system {'|'.join(DEFAULT_FREE)}")
    params_cls = {s.name: cls for cls, s in physics.SYSTEMS.items()}[args.system]
    free, fixed, init = _data_params(args, params_cls)
    if args.out is not None and args.out.resolve() == args.data.resolve():
        raise UsageError(f"--out {args.out} is the data file itself")
    try:
        data = io.read_data(args.data, args.system)
        dt = io.resolve_dt(data.dt, args.dt, str(args.data))
    except ValueError as err:
        raise UsageError(str(err)) from None
    try:
        windows = io.windows(data, args.horizon)
    except ValueError as err:
        raise UsageError(f"{args.data}: {err}") from None
    if windows.targets.size <= len(free):
        raise UsageError(f"{args.data}: too few rows: {windows.targets.size} residuals for "
                         f"{len(free)} free parameters")  # fmt: skip
    try:
        res = _identify(_step(dt, args.substeps), windows, init, free, args.horizon)
        failed = not all(map(math.isfinite, (*res.estimates, res.cost)))
    except np.linalg.LinAlgError:
        failed = True
    if failed:
        raise UsageError(f"the fit of {args.data} broke down (non-finite predictions): check "
                         "the column names and units, --system and the time step, or give "
                         "closer --guess values")  # fmt: skip
    held = ", ".join(f"{k}={v:g}" for k, v in fixed.items())
    print(f"{args.data}: {args.system}, {data.describe()}, dt {dt:g} s, horizon "
          f"{args.horizon}" + (f"; fixed {held}" if held else ""))  # fmt: skip
    print(sysid.format_table(res))
    summary = {"data": str(args.data), "system": args.system, "layout": data.layout,
               "dt": dt, "substeps": args.substeps, "horizon": args.horizon, **_summary(res),
               "fixed": fixed, "params": {k: float(v) for k, v in res.params._asdict().items()},
               "warnings": list(res.warnings), "converged": bool(res.converged)}  # fmt: skip
    _write(args.out, summary)
    return summary
