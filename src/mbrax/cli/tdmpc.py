"""`mbrax train tdmpc`: the TD-MPC2-style agent on a continuous-action task (built-in pure-JAX,
Gymnasium, or DeepMind Control), in a resumable run directory.

    mbrax train tdmpc --task cartpole-swingup --steps 30000 --out DIR
    mbrax train tdmpc --task dmc:cartpole-swingup --action-repeat 2 --steps 100000 --out DIR
    mbrax train tdmpc --resume DIR [--steps N]

One iteration of the runner is one episode (:meth:`mbrax.algos.tdmpc.TDMPC.iterate`: the
updates due, then an episode of MPPI in the learned latent space); ``--steps`` is the run's env
steps (control steps, whatever the action repeat), a multiple of the task's episode length. The
checkpoint after each episode holds the whole :class:`~mbrax.algos.tdmpc.TDMPCState`
(networks, target Q functions, optimiser states, the Q scale, the replay, the key), so a
resumed run continues with the numbers an uninterrupted one gives; ``--resume DIR --steps N``
extends a finished run. Every field of TDMPCConfig is a flag (--latent, --hidden, --samples,
--policy-trajs, --horizon, --updates-per-step, ...); the defaults are the CPU preset, and
``--preset paper`` starts them from the paper's sizes (``mbrax.algos.tdmpc_config.PAPER``:
``--latent 512 --hidden 512 --enc-hidden 256 --samples 512 --batch 256``), the other flags
applied over it.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Annotated, ClassVar, Literal

import tyro
from tyro.constructors import ConstructorRegistry

from mbrax.algos.tdmpc_config import CPU, PAPER, TDMPCConfig
from mbrax.cli.common import (
    UsageError,
    _parse,
    config_registry,
    open_run,
    run_stepped,
)

DEFAULT_TASK = "cartpole-swingup"
DEFAULT_STEPS = 30_000


@dataclass(frozen=True)
class TDMPCArgs:
    """Train a TD-MPC2-style agent: an encoder to a SimNorm latent, latent dynamics learned by
    multi-step consistency, two-hot reward and Q heads, a policy prior, and MPPI in the latent
    space with the policy's trajectories in its population and Q as its terminal value."""

    task: str = DEFAULT_TASK
    """task with continuous actions: built-in, a Gymnasium id or a dmc: id (see `mbrax
    tasks`)"""
    seed: int = 0
    """the run's random seed: the same seed gives the same run"""
    steps: int | None = None
    """env steps in all (default 30000), a multiple of the task's episode length; with
    --resume, continue the run up to this many"""
    out: Path | None = None
    """run directory (default: runs/tdmpc-<task>-<time>)"""
    resume: Path | None = None
    """continue the run saved in this directory (its own config is used; other flags but
    --steps and --quiet are ignored)"""
    quiet: bool = False
    """no progress bar"""
    preset: Literal["cpu", "paper"] = "cpu"
    """the sizes the other flags start from: cpu (the defaults shown) or paper (TD-MPC2's
    5M-parameter default: --latent 512 --hidden 512 --enc-hidden 256 --samples 512 --batch
    256)"""
    tdmpc: Annotated[TDMPCConfig, tyro.conf.arg(name="")] = field(default_factory=TDMPCConfig)

    registry: ClassVar[ConstructorRegistry]  # how tyro parses it (set below)


TDMPCArgs.registry = config_registry({TDMPCArgs: {}, TDMPCConfig: {"episodes": None}})

RUN_OPTIONS = ("task", "seed", "steps")  # what config.json keeps of the run's own options
PRESETS = {"cpu": CPU, "paper": PAPER}


def parse_args(argv: list[str]) -> TDMPCArgs:
    """``mbrax train tdmpc``'s arguments: the flags over the sizes of ``--preset``."""
    preset = "cpu"
    for i, a in enumerate(argv):
        if a == "--preset" and i + 1 < len(argv):
            preset = argv[i + 1]
        elif a.startswith("--preset="):
            preset = a.split("=", 1)[1]
    if preset not in PRESETS:
        raise UsageError(f"unknown preset '{preset}'; choose one of: {', '.join(PRESETS)}")
    default = TDMPCArgs(preset=preset, tdmpc=PRESETS[preset])
    return _parse(TDMPCArgs, list(argv), prog="mbrax train tdmpc", default=default)


def _make_task(name: str):
    """A built-in continuous-action task, or a Gymnasium or DeepMind Control one (``dmc:...``)
    with continuous actions."""
    from mbrax import tasks

    continuous = sorted(n for n, f in tasks.BUILTIN_TASKS.items() if f().spec.num_actions is None)
    wrong = (f"train tdmpc needs a task with continuous actions (built-in: "
             f"{', '.join(continuous)}; or a Gymnasium or dmc: id); got '{name}'")  # fmt: skip
    if name in tasks.BUILTIN_TASKS:
        if name not in continuous:
            raise UsageError(wrong)
        return tasks.make(name)
    try:
        task = tasks.make_gym_task(name)
    except ValueError as err:
        raise UsageError(f"{err}; {wrong}") from None
    if task.spec.num_actions is not None:
        task.close()
        raise UsageError(wrong)
    return task


def _config(args: TDMPCArgs, episode_len: int) -> tuple[int, TDMPCConfig]:
    """The run's env steps and its checked config (episodes from the steps)."""
    steps = DEFAULT_STEPS if args.steps is None else args.steps
    if steps <= 0 or steps % episode_len:
        raise UsageError(f"--steps must be a positive multiple of the episode length "
                         f"({episode_len} on {args.task}), got {steps}")  # fmt: skip
    try:
        cfg = dataclasses.replace(args.tdmpc, episodes=steps // episode_len)
    except ValueError as err:
        raise UsageError(str(err)) from None
    return steps, cfg


def _stored_args(run_dir: Path) -> TDMPCArgs:
    from mbrax.cli.sac import stored_run_args
    from mbrax.cli.train import _from_json

    def build(stored):
        run = {k: stored["args"][k] for k in RUN_OPTIONS}
        return TDMPCArgs(**run, tdmpc=_from_json(TDMPCConfig, stored["tdmpc"]), out=run_dir)

    return stored_run_args(run_dir, "tdmpc", build)


def _identity(resolved: dict) -> dict:
    """What makes two runs the same run: the resolved config without its length."""
    out = json.loads(json.dumps(resolved))
    out["args"].pop("steps", None)
    out["tdmpc"].pop("episodes", None)
    return out


def train_tdmpc(args: TDMPCArgs) -> Path:
    """Run one TD-MPC experiment (or continue one with ``--resume``); returns the run
    directory."""
    resume_dir, quiet, started_with = args.resume, args.quiet, None
    if resume_dir is not None:
        extend_to = args.steps
        args = _stored_args(resume_dir)
        started_with = args.tdmpc.episodes  # what its replay holds room for
        if extend_to is not None:
            args = dataclasses.replace(args, steps=extend_to)
    task = _make_task(args.task)
    try:
        return _train(args, task, resume_dir, quiet, started_with)
    finally:
        if hasattr(task, "close"):
            task.close()


def _train(args: TDMPCArgs, task, resume_dir, quiet: bool, started_with) -> Path:
    from mbrax.algos.tdmpc import TDMPC
    from mbrax.runs.rundir import rewrite_metrics, to_jsonable
    from mbrax.runs.runner import RunRecorder

    spec = task.spec
    steps, cfg = _config(args, spec.episode_len)
    out = args.out or Path("runs") / f"tdmpc-{args.task}-{datetime.now():%Y%m%d-%H%M%S}"
    try:
        agent = TDMPC(task, cfg, seed=args.seed)
    except (ValueError, TypeError) as err:
        raise UsageError(str(err)) from None
    run_args = {"task": args.task, "seed": args.seed, "steps": steps}
    resolved = {"algo": "tdmpc", "task": args.task, "task_spec": to_jsonable(spec._asdict()),
                "seed": args.seed, "args": run_args, "tdmpc": to_jsonable(cfg),
                "discount": agent.gamma}  # fmt: skip
    like = None
    if resume_dir is not None:  # the checkpoint's replay has the room of its own length
        like = agent.state._replace(buffer=agent.replay_for(started_with))

    def adopt(restored, header):
        if header["episode"] > cfg.episodes:
            raise UsageError(f"cannot resume {out} to {steps} env steps: it has "
                             f"{header['episode'] * spec.episode_len} already")  # fmt: skip
        return agent.with_capacity(restored, cfg.episodes)

    run_hash, restored, rows = open_run(out, resolved, _identity, resume_like=like, adopt=adopt,
                                        write_rows=rewrite_metrics)  # fmt: skip
    if restored is not None:
        agent.state = restored
    recorder = RunRecorder(out, run_hash, args.task, rows)
    agent.state = run_stepped(
        agent.iterate, agent.state, recorder, done=int(agent.state.episode), total=cfg.episodes,
        quiet=quiet, label=f"tdmpc on {args.task}", bar_total=steps,
        bar_done=int(agent.state.env_steps), loss_key="loss", loss_name="loss",
        title=f"tdmpc (latent {cfg.latent}, {cfg.samples}+{cfg.policy_trajs} trajectories) on "
              f"{args.task}, seed {args.seed}")  # fmt: skip
    return out


__all__ = ["PRESETS", "TDMPCArgs", "parse_args", "train_tdmpc"]
