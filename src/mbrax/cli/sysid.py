"""`mbrax sysid`: identify a built-in task's physical parameters from its simulator."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import jax.numpy as jnp

from mbrax.cli.common import UsageError


@dataclass(frozen=True)
class SysidArgs:
    """Identify a built-in task's physical parameters from data of its own simulator."""

    task: str = "cartpole-swingup"
    signal: Literal["random-steps", "chirp", "prbs", "zero"] = "random-steps"
    """excitation; 'zero' shows what unexciting data look like"""
    steps: int = 300
    seed: int = 0
    free: tuple[str, ...] | None = None
    """parameters to identify (default: all that are identifiable with the gear known)"""
    guess_scale: float = 1.4
    """initial guess: every free parameter times this factor"""
    horizon: int = 1
    """residuals of k-step rollouts (multiple shooting) instead of one-step ones"""
    substeps: int = 2
    """RK4 substeps of the identified model (the simulator uses its own integrator)"""
    process_noise: float = 0.0
    obs_noise: float = 0.0
    """noise added to the recorded states"""
    out: Path | None = None
    """also write the result as JSON to this file"""


def sysid_cmd(args: SysidArgs) -> dict:
    import jax

    from mbrax import sysid, tasks
    from mbrax.data import excitation
    from mbrax.models import physics
    from mbrax.models.physics_model import task_params

    known = args.task in tasks.BUILTIN_TASKS
    task = tasks.make(args.task, process_noise=args.process_noise) if known else None
    if task is None or not task.free_params:
        with_physics = [n for n in sorted(tasks.BUILTIN_TASKS) if tasks.make(n).free_params]
        raise UsageError(f"sysid supports the built-in tasks with a physical model "
                         f"({', '.join(with_physics)}); got '{args.task}'")  # fmt: skip
    for name in ("steps", "horizon", "substeps"):
        if getattr(args, name) <= 0:
            raise UsageError(f"{name} must be positive, got {getattr(args, name)}")
    if args.guess_scale <= 0:
        raise UsageError(f"guess scale must be positive, got {args.guess_scale}")
    true = task_params(task)
    free = args.free or task.free_params
    unknown = [f for f in free if f not in true._fields]
    if unknown:
        raise UsageError(f"unknown parameter(s) {', '.join(unknown)}; "
                         f"{args.task} has {', '.join(true._fields)}")  # fmt: skip
    key = jax.random.PRNGKey(args.seed)
    k_sig, k_run, k_noise = jax.random.split(key, 3)
    if args.signal == "random-steps":
        actions = excitation.random_steps(k_sig, args.steps, 1)
    elif args.signal == "chirp":
        actions = excitation.chirp(k_sig, args.steps, 1, dt=task.spec.dt)
    elif args.signal == "prbs":
        actions = excitation.prbs(k_sig, args.steps, 1)
    else:
        actions = jnp.zeros((args.steps, 1))
    xs, us = sysid.collect(task, k_run, actions)
    xs = physics.from_task_state(true, xs)
    if args.obs_noise > 0:
        xs = xs + args.obs_noise * jax.random.normal(k_noise, xs.shape)
    guess = true._replace(**{f: getattr(true, f) * args.guess_scale for f in free})
    step = physics.make_step(task.spec.dt, "rk4", args.substeps)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", sysid.SysIdWarning)  # printed in the table below
        res = sysid.identify(step, (xs, us), guess, free, horizon=args.horizon)
    print(f"{args.task}: {args.steps} steps of {args.signal} excitation, seed {args.seed}")
    print(sysid.format_table(res, true))
    summary = {"task": args.task, "system": task.system, "substeps": args.substeps,
               "signal": args.signal, "steps": args.steps,
               "names": list(res.names),
               "estimates": {n: float(getattr(res.params, n)) for n in res.names},
               "std_errors": dict(zip(res.names, map(float, res.std_errors), strict=True)),
               "true": {n: float(getattr(true, n)) for n in res.names},
               "warnings": list(res.warnings), "converged": bool(res.converged)}  # fmt: skip
    if args.out is not None:
        args.out.write_text(json.dumps(summary, indent=2) + "\n")
        print(f"  {args.out}")
    return summary
