"""`mbrax train pilco`: PILCO (GP dynamics, moment matching, analytic policy search) in a run
directory."""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Literal

import numpy as np

from mbrax.algos.pilco import PILCOConfig
from mbrax.cli.common import UsageError, _progress


@dataclass(frozen=True)
class PILCOArgs:
    """Train with PILCO: fit a GP, optimise the controller through moment matching, act, repeat."""

    task: str = "cartpole-swingup"
    """a built-in task with a PILCO problem: cartpole-swingup, cartpole-track (PILCO models
    the physical state)"""
    seed: int = 0
    obs: Literal["state"] = "state"
    """what the agent observes: the task's state vector (positions and pixels join with the
    tasks and models that need them)"""
    trials: int = PILCOConfig.trials
    """real trials, the random ones included"""
    random_trials: int = PILCOConfig.random_trials
    out: Path | None = None
    """run directory (default: runs/pilco-<task>-<time>)"""
    dt: float = 0.1
    """control period (s); PILCO's setting is 0.1"""
    horizon: int = 40
    """steps per trial, also the planning horizon of the policy search (4 s at dt 0.1)"""
    controller: Literal["rbf", "linear"] = PILCOConfig.controller
    basis: int = PILCOConfig.basis
    """RBF centres"""
    optimizer: Literal["lbfgs", "adam"] = PILCOConfig.optimizer
    policy_iterations: int = PILCOConfig.policy_iterations
    restarts: int = PILCOConfig.restarts
    """policy searches per trial: from the current controller, then from fresh ones; the
    lowest predicted cost is kept"""
    gp_iterations: int = PILCOConfig.gp_iterations
    width: float = PILCOConfig.width
    """width of the saturating cost (m)"""
    max_exact: int = PILCOConfig.max_exact
    """GP points beyond which a greedily chosen subset of this size is used"""
    eval_episodes: int = 0
    """evaluation rollouts of each trial's policy (learning nothing); 0: none"""
    quiet: bool = False
    """no progress bar"""


def _pilco_config(args: PILCOArgs) -> PILCOConfig:
    try:
        return PILCOConfig(
            trials=args.trials, random_trials=args.random_trials, controller=args.controller,
            basis=args.basis, optimizer=args.optimizer, policy_iterations=args.policy_iterations,
            restarts=args.restarts, gp_iterations=args.gp_iterations, width=args.width,
            max_exact=args.max_exact,
        )  # fmt: skip
    except ValueError as err:
        raise UsageError(str(err)) from None


def train_pilco(args: PILCOArgs) -> Path:
    """Run one PILCO experiment; returns the run directory."""
    from mbrax import tasks
    from mbrax.algos.pilco import PILCO
    from mbrax.data.files import save_npz, write_atomic
    from mbrax.runs.rundir import (
        RunDirError,
        append_metrics,
        plot_learning_curve,
        prepare_run_dir,
        to_jsonable,
    )
    from mbrax.tasks.registry import BUILTIN_TASKS

    supported = [n for n, make in BUILTIN_TASKS.items() if make().pilco_problem is not None]
    if args.task not in supported:
        raise UsageError(f"pilco supports the tasks with a PILCO problem ({', '.join(supported)});"
                         f" got '{args.task}'")  # fmt: skip
    if args.horizon <= 0 or args.dt <= 0:
        raise UsageError(f"horizon and dt must be positive, got {args.horizon} and {args.dt}")
    if args.eval_episodes < 0:
        raise UsageError(f"eval episodes must be non-negative, got {args.eval_episodes}")
    cfg = _pilco_config(args)
    task = tasks.make(args.task, obs=args.obs, dt=args.dt, episode_len=args.horizon)
    agent = PILCO(task, cfg, seed=args.seed)
    out = args.out or Path("runs") / f"pilco-{args.task}-{datetime.now():%Y%m%d-%H%M%S}"
    config = {"algo": "pilco", "task": args.task, "task_spec": to_jsonable(task.spec._asdict()),
              "seed": args.seed, "args": to_jsonable(dataclasses.replace(args, out=None)),
              "pilco": to_jsonable(cfg), "problem": to_jsonable(agent.prob)}  # fmt: skip
    try:
        prepare_run_dir(out, config)
    except RunDirError as err:
        raise UsageError(str(err)) from None
    t0 = time.perf_counter()
    rows: list[dict] = []
    progress = _progress(args.quiet, unit="trials", loss_name="predicted cost")
    with progress:
        bar = progress.add_task(f"pilco on {args.task}", total=cfg.trials, ret="-", loss="-")
        for _ in range(cfg.trials):
            row = agent.run_trial()
            if args.eval_episodes and agent.trial > cfg.random_trials:
                row["eval_return"] = float(np.mean(agent.evaluate(args.eval_episodes)))
            row["wall_s"] = time.perf_counter() - t0
            row["experience_s"] = row["env_steps"] * args.dt
            rows.append(row)
            append_metrics(out, row)
            write_atomic(out / "trials.json", lambda f: f.write(json.dumps(rows, indent=1)
                                                                .encode()))  # fmt: skip
            pred = row["predicted_cost"]
            progress.update(bar, advance=1, ret=f"{row['return']:.1f}",
                            loss="-" if pred != pred else f"{pred:.3f}")  # fmt: skip
    arrays = {f"ctrl_{k}": np.asarray(v) for k, v in agent.ctrl._asdict().items()}
    save_npz(out / "pilco.npz", {**arrays, "X": agent.X, "Y": agent.Y})
    plot_learning_curve(out, f"pilco on {args.task} (dt {args.dt}), seed {args.seed}")
    best = max(r["return"] for r in rows)
    print(f"done in {time.perf_counter() - t0:.0f} s; last return {rows[-1]['return']:.1f}, "
          f"best {best:.1f}")  # fmt: skip
    for name in ("config.json", "metrics.csv", "trials.json", "learning_curve.png", "pilco.npz"):
        if (out / name).exists():
            print(f"  {out / name}")
    return out
