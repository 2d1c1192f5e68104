"""`mbrax train metrpo`: ME-TRPO on a built-in pure-JAX task, in a resumable run directory.

One iteration of the runner is one outer iteration of ME-TRPO (``--episodes-per-iter`` real
episodes, the refit, the policy phase), then the deterministic policy's evaluation over
:data:`EVAL_EPISODES` episodes (the same start states every time); one row of metrics.csv per
outer iteration. The checkpoint after each holds the whole
:class:`~mbrax.algos.metrpo.METRPOState` (policy, value baseline, optimiser states, the real
buffer and start states, the ensemble, keys), so a resumed run continues with the numbers an
uninterrupted one gives; ``--resume DIR --steps N`` extends a finished run.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Annotated, ClassVar, Literal

import tyro
from tyro.constructors import ConstructorRegistry

from mbrax.algos.metrpo_config import METRPOConfig
from mbrax.cli.common import (
    UsageError,
    _parse,
    config_registry,
    open_run,
    run_stepped,
)
from mbrax.cli.sac import SACRecorder, _identity, stored_run_args
from mbrax.cli.sac import _write_metrics as write_metrics
from mbrax.models.ensemble import ModelConfig
from mbrax.models.fit import FitConfig

DEFAULT_STEPS = 10_000
EVAL_EPISODES = 10  # episodes of the deterministic policy after every outer iteration
# metrics.csv: one row per outer iteration ("episode" is the iteration's number)
FIELDS = ("episode", "env_steps", "return", "return_std", "policy_iters", "validations",
          "improve_ratio", "stopped", "validated_return", "imagined_return", "train_return",
          "model_loss", "fit_epochs", "policy_loss", "value_loss", "kl", "clip_frac",
          "entropy", "wall_s")  # fmt: skip


@dataclass(frozen=True)
class METRPOArgs:
    """Train with ME-TRPO (a stochastic policy optimised by PPO's clipped objective on whole
    fictitious trajectories through a dynamics ensemble, validated on every member) on a
    built-in pure-JAX task; the deterministic policy is evaluated after every outer iteration.
    Every field of METRPOConfig is a flag (--rollouts, --improvement-threshold, --patience,
    --ensemble.members, --fitting.max-epochs, ...)."""

    task: str = "cartpole-swingup"
    """built-in task (see `mbrax tasks`)"""
    seed: int = 0
    """the run's random seed: the same seed gives the same run"""
    obs: Literal["state"] = "state"
    """what the agent observes: the task's state vector"""
    steps: int | None = None
    """env steps in all (default 10000), a multiple of an outer iteration's (episodes per iter
    times the episode length); with --resume, continue the run up to this many"""
    out: Path | None = None
    """run directory (default: runs/metrpo-<task>-<time>)"""
    resume: Path | None = None
    """continue the run saved in this directory (its own config is used; other flags but
    --steps and --quiet are ignored)"""
    quiet: bool = False
    """no progress bar"""
    metrpo: Annotated[METRPOConfig, tyro.conf.arg(name="")] = field(default_factory=METRPOConfig)

    registry: ClassVar[ConstructorRegistry]  # how tyro parses it (set below)


METRPOArgs.registry = config_registry({METRPOArgs: {}, METRPOConfig: {}, ModelConfig: {},
                                       FitConfig: {}})  # fmt: skip

RUN_OPTIONS = tuple(f.name for f in dataclasses.fields(METRPOArgs)
                    if f.name not in ("metrpo", "out", "resume", "quiet"))  # fmt: skip


def parse_args(argv: list[str]) -> METRPOArgs:
    return _parse(METRPOArgs, argv, prog="mbrax train metrpo")


def _make_task(args: METRPOArgs):
    from mbrax import tasks

    if args.task not in tasks.BUILTIN_TASKS:
        names = ", ".join(sorted(tasks.BUILTIN_TASKS))
        raise UsageError(f"train metrpo supports the built-in tasks: {names}; got '{args.task}'")
    try:
        return tasks.make(args.task, obs=args.obs)
    except ValueError as err:
        raise UsageError(str(err)) from None


def iteration_steps(args: METRPOArgs, task) -> int:
    return args.metrpo.episodes_per_iter * task.spec.episode_len


def _iterations(args: METRPOArgs, task) -> int:
    """The run's outer iterations: its env steps, checked against one iteration's."""
    steps = DEFAULT_STEPS if args.steps is None else args.steps
    per = iteration_steps(args, task)
    if steps <= 0:
        raise UsageError(f"steps must be positive, got {steps}")
    if steps % per:
        raise UsageError(f"--steps ({steps}) must be a multiple of an outer iteration's env "
                         f"steps ({per}: --episodes-per-iter {args.metrpo.episodes_per_iter} x "
                         f"{task.spec.episode_len})")  # fmt: skip
    return steps // per


def _stored_args(run_dir: Path) -> METRPOArgs:
    from mbrax.cli.train import _from_json

    def build(stored):
        run = {k: stored["args"][k] for k in RUN_OPTIONS}
        return METRPOArgs(**run, metrpo=_from_json(METRPOConfig, stored["metrpo"]), out=run_dir)

    return stored_run_args(run_dir, "metrpo", build)


def _write_metrics(out: Path, rows: list[dict]) -> None:
    write_metrics(out, rows, FIELDS)


class METRPORecorder(SACRecorder):
    """The runner's recorder with ME-TRPO's columns: the metrics first, then the checkpoint."""

    fields = FIELDS


def make_iterate(metrpo, *, eval_key, recorder: METRPORecorder):
    """``iterate(state) -> (state, row)``: one outer iteration, then the evaluation."""
    import numpy as np

    def iterate(state):
        state, m = metrpo.iterate(state)
        rets = np.asarray(metrpo.evaluate(state, eval_key, EVAL_EPISODES), np.float64)
        floats = ("validated_return", "imagined_return", "train_return", "model_loss",
                  "policy_loss", "value_loss", "kl", "clip_frac", "entropy")  # fmt: skip
        row = {"episode": len(recorder.rows) + 1, "env_steps": int(state.env_steps),
               "return": float(rets.mean()), "return_std": float(rets.std()),
               "policy_iters": int(m["policy_iters"]), "validations": int(m["validations"]),
               "improve_ratio": float(m["improve_ratio"]), "stopped": int(bool(m["stopped"])),
               "fit_epochs": int(m["fit_epochs"]),
               **{k: float(m[k]) for k in floats}}  # fmt: skip
        return state, row

    return iterate


def train_metrpo(args: METRPOArgs) -> Path:
    """Run one ME-TRPO experiment (or continue one with ``--resume``); returns the run
    directory."""
    import jax

    from mbrax.algos.metrpo import METRPO
    from mbrax.runs.rundir import to_jsonable

    resume_dir, quiet = args.resume, args.quiet
    if resume_dir is not None:
        extend_to = args.steps
        args = _stored_args(resume_dir)
        if extend_to is not None:
            args = dataclasses.replace(args, steps=extend_to)
    task = _make_task(args)
    total = _iterations(args, task)
    steps = total * iteration_steps(args, task)
    out = args.out or Path("runs") / f"metrpo-{args.task}-{datetime.now():%Y%m%d-%H%M%S}"
    try:
        metrpo = METRPO(task, args.metrpo)
    except (ValueError, TypeError) as err:
        raise UsageError(str(err)) from None
    k_init, eval_key = jax.random.split(jax.random.PRNGKey(args.seed))
    state = metrpo.init(k_init)
    run_args = {k: getattr(args, k) for k in RUN_OPTIONS} | {"steps": steps}
    resolved = {"algo": "metrpo", "task": args.task,
                "task_spec": to_jsonable(task.spec._asdict()), "seed": args.seed,
                "eval_episodes": EVAL_EPISODES, "args": to_jsonable(run_args),
                "metrpo": to_jsonable(args.metrpo)}  # fmt: skip

    def adopt(restored, header):
        have = int(restored.iterations)
        if have > total:
            raise UsageError(f"cannot resume {out} to {steps} env steps: it has "
                             f"{have * iteration_steps(args, task)} already")  # fmt: skip
        return restored

    run_hash, restored, rows = open_run(out, resolved, _identity,
                                        resume_like=state if resume_dir is not None else None,
                                        adopt=adopt, write_rows=_write_metrics)  # fmt: skip
    if restored is not None:
        state = restored
    recorder = METRPORecorder(out, run_hash, args.task, rows)
    iterate = make_iterate(metrpo, eval_key=eval_key, recorder=recorder)
    done = int(state.iterations)
    run_stepped(iterate, state, recorder, done=done, total=total, quiet=quiet,
                label=f"metrpo on {args.task}", bar_total=total, bar_done=done,
                loss_key="improve_ratio", loss_name="improve ratio", unit="outer iterations",
                digits=2, per_iteration=True,
                title=f"metrpo on {args.task}, seed {args.seed} (evaluation after every outer "
                      "iteration)")  # fmt: skip
    return out


__all__ = ["EVAL_EPISODES", "FIELDS", "METRPOArgs", "parse_args", "train_metrpo"]
