"""`mbrax train ilqr`: identify the physical parameters, plan with iLQR-MPC, act, refit."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Literal

from mbrax.cli.common import UsageError, _progress


@dataclass(frozen=True)
class ILQRArgs:
    """Train with iLQR-MPC: identify the physical parameters, plan with iLQR, act, refit."""

    task: str = "cartpole-swingup"
    """cartpole-swingup or pendulum-swingup"""
    seed: int = 0
    obs: Literal["state", "positions"] = "state"
    """what the agent observes: the task's state vector, or positions: a measurement of its
    positions and angles only (with --obs-noise > 0 and an --estimator)"""
    obs_noise: float = 0.0
    """std of the measurement noise with --obs positions"""
    process_noise: float = 0.0
    """std of the noise on the dynamics per sqrt(s) (what the estimator assumes too)"""
    estimator: Literal["none", "ekf", "ukf", "pf"] = "none"
    """with --obs positions: the filter of the state from the measurements, through the model
    iLQR plans with; iLQR plans from its mean"""
    estimator_particles: int = 1000
    """estimator pf: the particles"""
    episodes: int = 3
    """MPC episodes (the random-step excitation run comes first with --model identified)"""
    out: Path | None = None
    model: Literal["true", "identified"] = "identified"
    horizon: int = 40
    iterations: int = 5
    excitation_steps: int = 300
    refit: bool = True
    """identify again on all data after every episode (data aggregation)"""
    quiet: bool = False


def train_ilqr(args: ILQRArgs) -> Path:
    from mbrax import tasks
    from mbrax.algos.ilqr_mpc import ILQRMPC, ILQRConfig
    from mbrax.runs.rundir import (
        RunDirError,
        append_metrics,
        plot_learning_curve,
        prepare_run_dir,
        to_jsonable,
    )

    if args.task not in tasks.BUILTIN_TASKS:
        raise UsageError(f"ilqr needs a built-in task with a physical model; got '{args.task}'")
    try:
        cfg = ILQRConfig(episodes=args.episodes, model=args.model, horizon=args.horizon,
                         iterations=args.iterations, excitation_steps=args.excitation_steps,
                         refit=args.refit, estimator=args.estimator,
                         estimator_particles=args.estimator_particles)  # fmt: skip
        if args.obs_noise < 0 or args.process_noise < 0:
            raise ValueError("--obs-noise and --process-noise must be >= 0")
        task = tasks.make(args.task, obs=args.obs, obs_noise=args.obs_noise,
                          process_noise=args.process_noise)  # fmt: skip
        agent = ILQRMPC(task, cfg, seed=args.seed)
    except ValueError as err:
        raise UsageError(str(err)) from None
    out = args.out or Path("runs") / f"ilqr-{args.task}-{datetime.now():%Y%m%d-%H%M%S}"
    config = {"algo": "ilqr", "task": args.task, "seed": args.seed,
              "args": to_jsonable(dataclasses.replace(args, out=None)),
              "ilqr": to_jsonable(cfg)}  # fmt: skip
    try:
        prepare_run_dir(out, config)
    except RunDirError as err:
        raise UsageError(str(err)) from None
    t0 = time.perf_counter()
    rows = []
    progress = _progress(args.quiet)
    with progress:
        bar = progress.add_task(f"ilqr on {args.task}", total=cfg.episodes, ret="-", loss="-")
        for _ in range(cfg.episodes):
            row = agent.run_episode()
            row["wall_s"] = time.perf_counter() - t0
            rows.append(row)
            append_metrics(out, row)
            loss = row["model_holdout_loss"]
            progress.update(bar, advance=1, ret=f"{row['return']:.1f}",
                            loss="-" if loss != loss else f"{loss:.2e}")  # fmt: skip
    plot_learning_curve(out, f"ilqr ({cfg.model} model) on {args.task}, seed {args.seed}")
    if agent.last_fit is not None:
        from mbrax import sysid

        table = sysid.format_table(agent.last_fit, agent.true)
        (out / "sysid.txt").write_text(table + "\n")
        print(table)
    print(f"done in {time.perf_counter() - t0:.0f} s; last return {rows[-1]['return']:.1f}")
    for name in ("config.json", "metrics.csv", "learning_curve.png", "sysid.txt"):
        if (out / name).exists():
            print(f"  {out / name}")
    return out
