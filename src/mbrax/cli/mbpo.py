"""`mbrax train mbpo`: MBPO on a built-in pure-JAX task, or on a Gymnasium or DeepMind Control
task stepped in Python, in a resumable run directory.

One iteration of the runner is the MBPO iterations (``model_train_freq`` env steps each, with
the refit and the rollouts when due) up to the next evaluation point (every ``--eval-every``
env steps, and the run's last step), then the deterministic policy's evaluation over
:data:`EVAL_EPISODES` episodes (the same start states every time). The checkpoint after each
holds the whole :class:`~mbrax.algos.mbpo.MBPOState` (policy, critics, optimiser states, both
buffers, the ensemble and its elites, the environment, keys), so a resumed run continues with
the numbers an uninterrupted one gives; ``--resume DIR --steps N`` extends a finished run.
``--preset NAME`` starts from the paper's values for a task (``algos.mbpo_config.PRESETS``);
every other flag overrides a field of it. ``--act plan`` acts (and evaluates) by MPC through
MBPO's own ensemble (``--planner.name``, ``--planner.horizon``, ...), the SAC critic as its
terminal value (``--plan-value``) and ``--policy-share s`` of its population from the SAC
actor's closed-loop rollouts; ``policy_plans`` is then the policy's mean share of the plans.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Annotated, ClassVar, Literal

import tyro
from tyro.constructors import ConstructorRegistry

from mbrax.algos.mbpo_config import PRESETS, MBPOConfig
from mbrax.cli.common import UsageError, _parse, config_registry, open_run, run_stepped
from mbrax.cli.sac import SACRecorder, _identity, eval_points, make_stepped_task, stored_run_args
from mbrax.cli.sac import _write_metrics as write_metrics
from mbrax.models.ensemble import ModelConfig
from mbrax.models.fit import FitConfig
from mbrax.planners.config import PlannerConfig
from mbrax.policies.sac import SACConfig

DEFAULT_STEPS = 10_000
EVAL_EPISODES = 10  # episodes of the deterministic policy at every evaluation
LOSSES = ("critic_loss", "actor_loss", "alpha", "entropy", "q")  # chunk metrics kept per row
# metrics.csv: one row per evaluation ("episode" is the evaluation's number)
FIELDS = ("episode", "env_steps", "return", "return_std", "model_loss", "rollout_length",
          "model_buffer_size", "refits", *LOSSES, "train_reward", "updates", "policy_plans",
          "wall_s")  # fmt: skip
PRESET_NAMES = tuple(PRESETS)


@dataclass(frozen=True)
class MBPOArgs:
    """Train with MBPO (model-based policy optimisation: SAC on short branched rollouts of a
    probabilistic ensemble) on a built-in pure-JAX task or a Gymnasium or dmc: one with a
    registered reward; the deterministic policy is evaluated every --eval-every env steps.
    Every field of MBPOConfig is a flag (--model-train-freq, --rollout-schedule, --real-ratio,
    --sac.batch-size, --ensemble.members, ...)."""

    task: str = "cartpole-swingup"
    """built-in task (see `mbrax tasks`), or a Gymnasium or dmc: id with continuous actions and
    a registered reward (stepped in Python; a resumed run starts a new episode)"""
    preset: str | None = None
    """start from these values: hopper and inverted-pendulum (the paper's), cartpole-swingup and
    pendulum-swingup (CPU-sized); flags given override them"""
    seed: int = 0
    """the run's random seed: the same seed gives the same run"""
    obs: Literal["state"] = "state"
    """what the agent observes: the task's state vector"""
    steps: int | None = None
    """env steps in all (default 10000); with --resume, continue the run up to this many"""
    eval_every: int = 1000
    """env steps between evaluations of the deterministic policy (10 episodes); like --steps,
    a multiple of --model-train-freq"""
    out: Path | None = None
    """run directory (default: runs/mbpo-<task>-<time>)"""
    resume: Path | None = None
    """continue the run saved in this directory (its own config is used; other flags but
    --steps and --quiet are ignored)"""
    quiet: bool = False
    """no progress bar"""
    mbpo: Annotated[MBPOConfig, tyro.conf.arg(name="")] = field(default_factory=MBPOConfig)

    registry: ClassVar[ConstructorRegistry]  # how tyro parses it (set below)


MBPOArgs.registry = config_registry({MBPOArgs: {}, MBPOConfig: {}, SACConfig: {},
                                     ModelConfig: {}, FitConfig: {},
                                     PlannerConfig: {}})  # fmt: skip

RUN_OPTIONS = tuple(f.name for f in dataclasses.fields(MBPOArgs)
                    if f.name not in ("mbpo", "out", "resume", "quiet"))  # fmt: skip


def _preset_of(argv: list[str]) -> str | None:
    for i, a in enumerate(argv):
        if a == "--preset" and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith("--preset="):
            return a.split("=", 1)[1]
    return None


def parse_args(argv: list[str]) -> MBPOArgs:
    """The arguments, a ``--preset``'s values as the defaults the other flags override."""
    name = _preset_of(argv)
    if name is None:
        return _parse(MBPOArgs, argv, prog="mbrax train mbpo")
    if name not in PRESETS:
        raise UsageError(f"unknown preset '{name}'; choose one of: {', '.join(PRESET_NAMES)}")
    preset = PRESETS[name]
    cls = dataclasses.make_dataclass(
        "MBPOArgs",
        [
            (
                "mbpo",
                Annotated[MBPOConfig, tyro.conf.arg(name="")],
                field(default_factory=lambda: preset),
            )
        ],  # fmt: skip
        bases=(MBPOArgs,),
        frozen=True,
    )
    cls.__doc__ = MBPOArgs.__doc__
    args = _parse(cls, argv, prog="mbrax train mbpo")
    return MBPOArgs(**{f.name: getattr(args, f.name) for f in dataclasses.fields(MBPOArgs)})


def _make_task(args: MBPOArgs):
    from mbrax import tasks

    if args.task not in tasks.BUILTIN_TASKS:  # a Gymnasium or dmc: id, stepped in Python
        return make_stepped_task(args.task, "mbpo")
    try:
        return tasks.make(args.task, obs=args.obs)
    except ValueError as err:
        raise UsageError(str(err)) from None


def _steps(args: MBPOArgs) -> int:
    """The run's total env steps, checked against the evaluation period and the chunk size."""
    steps = DEFAULT_STEPS if args.steps is None else args.steps
    if steps <= 0 or args.eval_every <= 0:
        raise UsageError(f"steps and eval every must be positive, got {steps} and "
                         f"{args.eval_every}")  # fmt: skip
    chunk = args.mbpo.model_train_freq
    for flag, n in (("--eval-every", args.eval_every), ("--steps", steps)):
        if n % chunk:
            raise UsageError(f"{flag} ({n}) must be a multiple of --model-train-freq "
                             f"({chunk})")  # fmt: skip
    return steps


def _stored_args(run_dir: Path) -> MBPOArgs:
    from mbrax.cli.train import _from_json

    def build(stored):
        run = {k: stored["args"][k] for k in RUN_OPTIONS}
        return MBPOArgs(**run, mbpo=_from_json(MBPOConfig, stored["mbpo"]), out=run_dir)

    return stored_run_args(run_dir, "mbpo", build)


def _write_metrics(out: Path, rows: list[dict]) -> None:
    write_metrics(out, rows, FIELDS)


class MBPORecorder(SACRecorder):
    """The runner's recorder with MBPO's columns: the metrics first, then the checkpoint."""

    fields = FIELDS


def make_iterate(mbpo, *, steps: int, every: int, eval_key, recorder: MBPORecorder):
    """``iterate(state) -> (state, row)``: MBPO iterations up to the next evaluation point,
    then the evaluation; the losses are means over the env steps followed by updates."""
    import numpy as np

    per_step = mbpo.config.updates_per_step

    def iterate(state):
        target = eval_points(int(state.sac.env_steps), steps, every)[0]
        sums, learned, rewards, plans = dict.fromkeys(LOSSES, 0.0), 0, [], []
        while int(state.sac.env_steps) < target:
            before = int(state.sac.updates)
            state, m = mbpo.iterate(state)
            n = (int(m["updates"]) - before) // per_step
            for k in LOSSES:
                sums[k] += n * float(m[k])
            learned += n
            rewards.append(float(m["reward"]))
            if np.isfinite(m["policy_plans"]):
                plans.append(float(m["policy_plans"]))
        rets = np.asarray(mbpo.evaluate(state, eval_key, EVAL_EPISODES), np.float64)
        row = {"episode": len(recorder.rows) + 1, "env_steps": int(state.sac.env_steps),
               "return": float(rets.mean()), "return_std": float(rets.std()),
               "model_loss": float(state.model_loss),
               "rollout_length": int(state.rollout_length),
               "model_buffer_size": int(state.model_buffer.size), "refits": int(state.refits),
               **{k: sums[k] / learned if learned else math.nan for k in LOSSES},
               "train_reward": float(np.mean(rewards)),
               "updates": int(state.sac.updates),
               "policy_plans": float(np.mean(plans)) if plans else math.nan}  # fmt: skip
        return state, row

    return iterate


def train_mbpo(args: MBPOArgs) -> Path:
    """Run one MBPO experiment (or continue one with ``--resume``); returns the run directory."""
    import jax

    from mbrax.algos.mbpo import MBPO
    from mbrax.runs.rundir import to_jsonable

    resume_dir, quiet = args.resume, args.quiet
    if resume_dir is not None:
        extend_to = args.steps
        args = _stored_args(resume_dir)
        if extend_to is not None:
            args = dataclasses.replace(args, steps=extend_to)
    steps = _steps(args)
    task = _make_task(args)
    out = args.out or Path("runs") / f"mbpo-{args.task}-{datetime.now():%Y%m%d-%H%M%S}"
    try:
        mbpo = MBPO(task, args.mbpo)
    except (ValueError, TypeError) as err:
        raise UsageError(str(err)) from None
    k_init, eval_key = jax.random.split(jax.random.PRNGKey(args.seed))
    state = mbpo.init(k_init)
    run_args = {k: getattr(args, k) for k in RUN_OPTIONS} | {"steps": steps}
    resolved = {"algo": "mbpo", "task": args.task, "task_spec": to_jsonable(task.spec._asdict()),
                "seed": args.seed, "eval_episodes": EVAL_EPISODES, "args": to_jsonable(run_args),
                "mbpo": to_jsonable(args.mbpo)}  # fmt: skip

    def adopt(restored, header):
        have = int(restored.sac.env_steps)
        if have > steps:
            raise UsageError(f"cannot resume {out} to {steps} env steps: it has {have} already")
        return restored

    run_hash, restored, rows = open_run(out, resolved, _identity,
                                        resume_like=state if resume_dir is not None else None,
                                        adopt=adopt, write_rows=_write_metrics)  # fmt: skip
    if restored is not None:
        state = restored
    recorder = MBPORecorder(out, run_hash, args.task, rows)
    iterate = make_iterate(mbpo, steps=steps, every=args.eval_every, eval_key=eval_key,
                           recorder=recorder)  # fmt: skip
    done = len(rows)
    total = done + len(eval_points(int(state.sac.env_steps), steps, args.eval_every))
    run_stepped(iterate, state, recorder, done=done, total=total, quiet=quiet,
                label=f"mbpo on {args.task}", bar_total=steps,
                bar_done=int(state.sac.env_steps), loss_key="model_loss",
                loss_name="model loss",
                title=f"mbpo on {args.task}, seed {args.seed} (evaluation every "
                      f"{args.eval_every} env steps)")  # fmt: skip
    return out


__all__ = ["EVAL_EPISODES", "FIELDS", "MBPOArgs", "parse_args", "train_mbpo"]
