"""`mbrax train muzero`: MuZero on a discrete-action task (built-in, or a Gymnasium id such as
CartPole-v1), in a resumable run directory.

    mbrax train muzero --task cartpole-swingup-discrete --simulations 32 --steps 50000 --out DIR
    mbrax train muzero --task CartPole-v1 --action-repeat 1 --steps 50000 --out DIR
    mbrax train muzero --resume DIR [--steps N]

One iteration of the runner is one episode (:meth:`mbrax.algos.muzero.MuZero.iterate`: an
episode of the tree search through the learned model, then the updates); ``--steps`` is the
run's env steps (control steps of the task, whatever the action repeat), a multiple of the
task's episode length. The checkpoint after each episode
holds the whole :class:`~mbrax.algos.muzero.MuZeroState` (networks, optimiser state, the replay
of episodes with the search's targets, the key), so a resumed run continues with the numbers an
uninterrupted one gives; ``--resume DIR --steps N`` extends a finished run. Every field of
MuZeroConfig is a flag (--action-repeat, --search, --simulations, --unroll, --td-steps, ...).

Every ``--eval-every`` env steps (default :data:`EVAL_EVERY`; 0: never), and after the last
episode, ``--eval-episodes`` episodes of the search without exploration noise are the row's
``eval_return`` and ``eval_return_std`` in metrics.csv; on a Gymnasium task they run in an
environment of their own. They do not change the training: the run's identity (what a resume
checks) leaves them out.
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

from mbrax.algos.muzero_config import MuZeroConfig
from mbrax.cli.common import (
    UsageError,
    config_registry,
    open_run,
    run_stepped,
)

DEFAULT_TASK = "cartpole-swingup-discrete"
DEFAULT_STEPS = 50_000
EVAL_EVERY = 5000  # the CLI's default --eval-every (the library's is 0: none), as train sac's
EVAL_FIELDS = ("eval_every", "eval_episodes")  # not part of the run's identity


@dataclass(frozen=True)
class MuZeroArgs:
    """Train with MuZero: a representation, a latent dynamics model with reward and value and
    policy heads, learned from the targets of the tree search (mctx) that acts through them."""

    task: str = DEFAULT_TASK
    """task with discrete actions: built-in (see `mbrax tasks`) or a Gymnasium id"""
    seed: int = 0
    """the run's random seed: the same seed gives the same run"""
    steps: int | None = None
    """env steps in all (default 50000), a multiple of the task's episode length: the run is
    that many steps' worth of full-length episodes (fewer env steps where episodes terminate
    early); with --resume, continue the run up to this many"""
    out: Path | None = None
    """run directory (default: runs/muzero-<task>-<time>)"""
    resume: Path | None = None
    """continue the run saved in this directory (its own config is used; other flags but
    --steps and --quiet are ignored)"""
    quiet: bool = False
    """no progress bar"""
    muzero: Annotated[MuZeroConfig, tyro.conf.arg(name="")] = field(
        default_factory=lambda: MuZeroConfig(eval_every=EVAL_EVERY)
    )

    registry: ClassVar[ConstructorRegistry]  # how tyro parses it (set below)


MuZeroArgs.registry = config_registry({MuZeroArgs: {}, MuZeroConfig: {"episodes": None}})

RUN_OPTIONS = ("task", "seed", "steps")  # what config.json keeps of the run's own options


def _make_task(name: str):
    """A built-in discrete-action task, or a Gymnasium one (a ``Discrete`` action space)."""
    from mbrax import tasks

    discrete = sorted(n for n, f in tasks.BUILTIN_TASKS.items() if f().spec.num_actions)
    wrong = (f"train muzero needs a task with discrete actions (built-in: {', '.join(discrete)}; "
             f"or a Gymnasium id such as CartPole-v1); got '{name}'")  # fmt: skip
    if name in tasks.BUILTIN_TASKS:
        if name not in discrete:
            raise UsageError(wrong)
        return tasks.make(name)
    try:
        task = tasks.make_gym_task(name)
    except ValueError as err:
        raise UsageError(f"{err}; {wrong}") from None
    if task.spec.num_actions is None:
        task.close()
        raise UsageError(wrong)
    return task


def _config(args: MuZeroArgs, episode_len: int) -> tuple[int, MuZeroConfig]:
    """The run's env steps and its checked config (episodes from the steps)."""
    steps = DEFAULT_STEPS if args.steps is None else args.steps
    if steps <= 0 or steps % episode_len:
        raise UsageError(f"--steps must be a positive multiple of the episode length "
                         f"({episode_len} on {args.task}), got {steps}")  # fmt: skip
    try:
        cfg = dataclasses.replace(args.muzero, episodes=steps // episode_len)
    except ValueError as err:
        raise UsageError(str(err)) from None
    return steps, cfg


def _stored_args(run_dir: Path) -> MuZeroArgs:
    from mbrax.cli.sac import stored_run_args
    from mbrax.cli.train import _from_json

    def build(stored):
        run = {k: stored["args"][k] for k in RUN_OPTIONS}
        return MuZeroArgs(**run, muzero=_from_json(MuZeroConfig, stored["muzero"]), out=run_dir)

    return stored_run_args(run_dir, "muzero", build)


def _identity(resolved: dict) -> dict:
    """What makes two runs the same run: the resolved config without its length and its
    evaluation (which does not change the training; a run saved before there was one
    resumes)."""
    out = json.loads(json.dumps(resolved))
    out["args"].pop("steps", None)
    for name in ("episodes", *EVAL_FIELDS):
        out["muzero"].pop(name, None)
    return out


def train_muzero(args: MuZeroArgs) -> Path:
    """Run one MuZero experiment (or continue one with ``--resume``); returns the run
    directory."""
    from mbrax.algos.muzero import MuZero, replay_init
    from mbrax.runs.rundir import rewrite_metrics, to_jsonable
    from mbrax.runs.runner import RunRecorder
    from mbrax.tasks.base import Task

    resume_dir, quiet, started_with = args.resume, args.quiet, None
    if resume_dir is not None:
        extend_to = args.steps
        args = _stored_args(resume_dir)
        started_with = args.muzero.episodes  # what its replay holds room for
        if extend_to is not None:
            args = dataclasses.replace(args, steps=extend_to)
    task = _make_task(args.task)
    spec = task.spec
    steps, cfg = _config(args, spec.episode_len)
    out = args.out or Path("runs") / f"muzero-{args.task}-{datetime.now():%Y%m%d-%H%M%S}"
    eval_task = None  # a Gymnasium task's evaluation episodes: an environment of their own
    if cfg.eval_every and not isinstance(task, Task):
        eval_task = _make_task(args.task)
    try:
        mz = MuZero(task, cfg, seed=args.seed, eval_task=eval_task)
    except (ValueError, TypeError) as err:
        raise UsageError(str(err)) from None
    run_args = {"task": args.task, "seed": args.seed, "steps": steps}
    resolved = {"algo": "muzero", "task": args.task, "task_spec": to_jsonable(spec._asdict()),
                "seed": args.seed, "args": run_args, "muzero": to_jsonable(cfg)}  # fmt: skip
    like = None
    if resume_dir is not None:  # the checkpoint's replay has the room of its own length
        rep = replay_init(started_with, mz.spec.episode_len, spec.obs_dim, spec.num_actions)
        like = mz.state._replace(replay=rep)

    def adopt(restored, header):
        if header["episode"] > cfg.episodes:
            raise UsageError(f"cannot resume {out} to {steps} env steps: it has "
                             f"{header['episode'] * spec.episode_len} already")  # fmt: skip
        return mz.grow(restored, cfg.episodes)

    run_hash, restored, rows = open_run(out, resolved, _identity, resume_like=like, adopt=adopt,
                                        write_rows=rewrite_metrics)  # fmt: skip
    if restored is not None:
        mz.state = restored
    recorder = RunRecorder(out, run_hash, args.task, rows)
    try:
        mz.state = run_stepped(
        mz.iterate, mz.state, recorder, done=int(mz.state.episode), total=cfg.episodes,
        quiet=quiet, label=f"muzero on {args.task}", bar_total=steps,
        bar_done=int(mz.state.env_steps), loss_key="loss", loss_name="loss",
        title=f"muzero ({cfg.search}, {cfg.simulations} simulations) on {args.task}, seed "
              f"{args.seed}")  # fmt: skip
    finally:
        if eval_task is not None:
            eval_task.close()
    evals = [r for r in recorder.rows if r.get("eval_return", float("nan")) == r.get("eval_return")]
    if evals:
        last = evals[-1]
        print(f"last evaluation (no exploration noise, {cfg.eval_episodes} episodes) at "
              f"{last['env_steps']} env steps: return {last['eval_return']:.1f} +- "
              f"{last['eval_return_std']:.1f}")  # fmt: skip
    return out


__all__ = ["MuZeroArgs", "train_muzero"]
