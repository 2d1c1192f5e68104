"""`mbrax train mpq`: MPQ(lambda) on a built-in pure-JAX task, in a resumable run directory.

    mbrax train mpq --task cartpole-swingup --horizon 8 --lam 1.0 --steps 10000 --out DIR
    mbrax train mpq --resume DIR [--steps N]

One iteration of the runner is one episode (:meth:`mbrax.algos.mpq.MPQ.iterate`: the ensemble
refitted, the Q rounds, one MPC episode); ``--steps`` is the run's env steps, a multiple of the
task's episode length. The checkpoint after each episode holds the whole
:class:`~mbrax.algos.mpq.MPQState` (ensemble, critics and their optimiser state, the buffer with
MPPI's warm starts, the key), so a resumed run continues with the numbers an uninterrupted one
gives; ``--resume DIR --steps N`` extends a finished run. Every field of MPQConfig is a flag
(--lam-decay, --q-rounds, --planner.population, --ensemble.members, ...); ``--horizon`` is
``--planner.horizon``. ``--policy-share s`` (and ``--policy-noise``, ``--policy-steps``,
``--policy-hidden``) seeds MPPI's population with ``round(s * population)`` closed-loop
candidates of a student cloned on the executed actions, at equal population; metrics.csv then
has ``policy_plans``, the policy's mean weight in the plans.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Annotated, ClassVar

import tyro
from tyro.constructors import ConstructorRegistry

from mbrax.algos.mpq_config import MPQConfig
from mbrax.cli.common import UsageError, config_registry, open_run, run_stepped
from mbrax.models.ensemble import ModelConfig
from mbrax.models.fit import FitConfig
from mbrax.planners.config import PlannerConfig

DEFAULT_STEPS = 10_000


@dataclass(frozen=True)
class MPQArgs:
    """Train with MPQ(lambda): MPPI through a learned ensemble, its H-step estimates of every
    length blended with a learned Q by lambda (decayed over the episodes), the Q learned from
    the real transitions with soft targets computed by the planner."""

    task: str = "cartpole-swingup"
    """built-in task (see `mbrax tasks`)"""
    seed: int = 0
    """the run's random seed: the same seed gives the same run"""
    steps: int | None = None
    """env steps in all (default 10000), a multiple of the task's episode length; with
    --resume, continue the run up to this many"""
    out: Path | None = None
    """run directory (default: runs/mpq-<task>-<time>)"""
    resume: Path | None = None
    """continue the run saved in this directory (its own config is used; other flags but
    --steps and --quiet are ignored)"""
    quiet: bool = False
    """no progress bar"""
    mpq: Annotated[MPQConfig, tyro.conf.arg(name="")] = field(default_factory=MPQConfig)

    registry: ClassVar[ConstructorRegistry]  # how tyro parses it (set below)


MPQArgs.registry = config_registry({MPQArgs: {}, MPQConfig: {"episodes": None},
                                    PlannerConfig: {"horizon": ("--horizon",)},
                                    ModelConfig: {}, FitConfig: {}})  # fmt: skip

RUN_OPTIONS = ("task", "seed", "steps")  # what config.json keeps of the run's own options


def _make_task(name: str):
    from mbrax import tasks

    if name not in tasks.BUILTIN_TASKS:
        names = ", ".join(sorted(tasks.BUILTIN_TASKS))
        raise UsageError(f"train mpq supports the built-in tasks: {names}; got '{name}'")
    return tasks.make(name)


def _config(args: MPQArgs, episode_len: int) -> tuple[int, MPQConfig]:
    """The run's env steps and its checked config (episodes from the steps)."""
    steps = DEFAULT_STEPS if args.steps is None else args.steps
    if steps <= 0 or steps % episode_len:
        raise UsageError(f"--steps must be a positive multiple of the episode length "
                         f"({episode_len} on {args.task}), got {steps}")  # fmt: skip
    try:
        cfg = dataclasses.replace(args.mpq, episodes=steps // episode_len)
    except ValueError as err:
        raise UsageError(str(err)) from None
    if cfg.seed_episodes >= cfg.episodes and cfg.model == "ensemble":
        raise UsageError(f"--steps {steps} leaves no MPC episode after the "
                         f"{cfg.seed_episodes} seed episodes")  # fmt: skip
    return steps, cfg


def _stored_args(run_dir: Path) -> MPQArgs:
    from mbrax.cli.sac import stored_run_args
    from mbrax.cli.train import _from_json

    def build(stored):
        run = {k: stored["args"][k] for k in RUN_OPTIONS}
        return MPQArgs(**run, mpq=_from_json(MPQConfig, stored["mpq"]), out=run_dir)

    return stored_run_args(run_dir, "mpq", build)


def _identity(resolved: dict) -> dict:
    """What makes two runs the same run: the resolved config without its length."""
    out = json.loads(json.dumps(resolved))
    out["args"].pop("steps", None)
    out["mpq"].pop("episodes", None)
    return out


def train_mpq(args: MPQArgs) -> Path:
    """Run one MPQ experiment (or continue one with ``--resume``); returns the run directory."""
    import jax.numpy as jnp

    from mbrax.algos.mpq import MPQ
    from mbrax.data.buffer import buffer_init
    from mbrax.runs.rundir import rewrite_metrics, to_jsonable
    from mbrax.runs.runner import RunRecorder

    resume_dir, quiet, started_with = args.resume, args.quiet, None
    if resume_dir is not None:
        extend_to = args.steps
        args = _stored_args(resume_dir)
        started_with = args.mpq.episodes  # what its buffer holds room for
        if extend_to is not None:
            args = dataclasses.replace(args, steps=extend_to)
    task = _make_task(args.task)
    spec = task.spec
    steps, cfg = _config(args, spec.episode_len)
    out = args.out or Path("runs") / f"mpq-{args.task}-{datetime.now():%Y%m%d-%H%M%S}"
    try:
        mpq = MPQ(task, cfg, seed=args.seed)
    except (ValueError, TypeError) as err:
        raise UsageError(str(err)) from None
    run_args = {"task": args.task, "seed": args.seed, "steps": steps}
    resolved = {"algo": "mpq", "task": args.task, "task_spec": to_jsonable(spec._asdict()),
                "seed": args.seed, "args": run_args, "mpq": to_jsonable(cfg)}  # fmt: skip
    like = None
    if resume_dir is not None:  # the checkpoint's buffer has the room of its own length
        cap = started_with * spec.episode_len
        like = mpq.state._replace(buffer=buffer_init(cap, spec.obs_dim, spec.act_dim),
                                  plans=jnp.zeros((cap, *mpq.state.plans.shape[1:])))  # fmt: skip

    def adopt(restored, header):
        if header["episode"] > cfg.episodes:
            raise UsageError(f"cannot resume {out} to {steps} env steps: it has "
                             f"{header['episode'] * spec.episode_len} already")  # fmt: skip
        return mpq.grow(restored, mpq.state.buffer.capacity)

    run_hash, restored, rows = open_run(out, resolved, _identity, resume_like=like, adopt=adopt,
                                        write_rows=rewrite_metrics)  # fmt: skip
    if restored is not None:
        mpq.state = restored
    recorder = RunRecorder(out, run_hash, args.task, rows)
    mpq.state = run_stepped(mpq.iterate, mpq.state, recorder, done=int(mpq.state.episode),
                            total=cfg.episodes, quiet=quiet, label=f"mpq on {args.task}",
                            bar_total=steps, bar_done=int(mpq.state.buffer.size),
                            loss_key="q_loss", loss_name="Q loss",
                            title=f"mpq (horizon {cfg.planner.horizon}, lambda {cfg.lam}) on "
                                  f"{args.task}, seed {args.seed}")  # fmt: skip
    return out


__all__ = ["MPQArgs", "train_mpq"]
