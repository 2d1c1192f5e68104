"""`mbrax train finetune`: SAC started from the student of a `mbrax train distill` run
(model-free fine-tuning, ``algos.finetune``), in a resumable run directory.

The student is read from the distill run's newest checkpoint; the SAC actor is its copy
(``algos.finetune.actor_from_student``: the student's hidden sizes and activation), the
critics are fresh (--hidden, --activation). The task is the distill run's. The run is then
`mbrax train sac`'s (``cli.sac.make_iterate``: chunks up to each evaluation point, the
deterministic policy over :data:`~mbrax.cli.sac.EVAL_EPISODES` episodes), with the evaluation's
start states those of the distill run's evaluations when the seeds agree. The checkpoint holds
the SAC state and the environments' state, and ``student.npz`` the student the run started
from (the behaviour-cloning term's anchor): a resume needs nothing of the distill run, whose
path, iteration count, return and student digest config.json records.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Annotated, ClassVar

import tyro
from tyro.constructors import ConstructorRegistry

from mbrax.algos.finetune import FINETUNE_SAC, FinetuneConfig
from mbrax.cli.common import (
    UsageError,
    config_registry,
    open_run,
    run_stepped,
)
from mbrax.cli.sac import (
    EVAL_EPISODES,
    RunState,
    SACRecorder,
    _identity,
    _steps,
    _write_metrics,
    eval_points,
    make_iterate,
    stored_run_args,
)
from mbrax.policies.sac import SACConfig

DEFAULT_STEPS = 20_000
STUDENT = "student.npz"  # the student fine-tuning started from (the BC term's anchor)


@dataclass(frozen=True)
class FinetuneArgs:
    """Fine-tune the student of a distill run with SAC (model-free fine-tuning): the SAC actor
    starts as the student's copy and acts from the first step (--warmup-steps: its
    transitions before the first update, no random actions), the critics learn first with the
    actor frozen (--critic-warmup-steps), then SAC trains both on real data, the actor's loss
    with a behaviour-cloning term toward the student (--bc-weight). Every field of SACConfig
    is a flag (--hidden and --activation: the critics'; the actor has the student's)."""

    distill: Path | None = None
    """the `mbrax train distill` run whose student is the starting policy (its task is the
    run's)"""
    seed: int = 0
    """the run's random seed (the distill run's seed: the same evaluation start states)"""
    steps: int | None = None
    """env steps in all (default 20000); with --resume, continue the run up to this many"""
    eval_every: int = 1000
    """env steps between evaluations of the deterministic policy (10 episodes); like --steps,
    a multiple of --chunk-steps x --n-envs"""
    out: Path | None = None
    """run directory (default: runs/finetune-<task>-<time>)"""
    resume: Path | None = None
    """continue the run saved in this directory (its own config is used; other flags but
    --steps and --quiet are ignored)"""
    quiet: bool = False
    """no progress bar"""
    finetune: Annotated[FinetuneConfig, tyro.conf.arg(name="")] = field(
        default_factory=FinetuneConfig
    )
    sac: Annotated[SACConfig, tyro.conf.arg(name="")] = field(default_factory=lambda: FINETUNE_SAC)

    registry: ClassVar[ConstructorRegistry]  # how tyro parses it (set below)


FinetuneArgs.registry = config_registry({FinetuneArgs: {}, SACConfig: {}, FinetuneConfig: {}})

RUN_OPTIONS = ("distill", "seed", "steps", "eval_every")  # what config.json stores of the args


def _digest(student) -> str:
    from mbrax.runs.checkpoint import tree_arrays

    h = hashlib.sha256()
    for name, a in sorted(tree_arrays(student).items()):
        h.update(name.encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def load_student(run_dir: Path):
    """``(task name, student, provenance)`` from the newest usable checkpoint of the distill run
    in ``run_dir``; a missing, foreign or broken one is a ``UsageError``."""
    import jax
    import jax.numpy as jnp

    from mbrax import tasks
    from mbrax.cli.distill import _identity as distill_identity
    from mbrax.cli.distill import _stored_args as distill_args
    from mbrax.policies.imitation import student_init
    from mbrax.runs.checkpoint import CheckpointError, config_hash, load_latest, restore_tree

    where = f"--distill {run_dir}"
    path = run_dir / "config.json"
    if not path.is_file():
        raise UsageError(f"{where}: no `mbrax train distill` run there ({path.name} not found)")
    try:
        stored = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise UsageError(f"{where}: {path.name} is not an mbrax run config ({err})") from None
    if not isinstance(stored, dict) or stored.get("algo") != "distill":
        algo = stored.get("algo") if isinstance(stored, dict) else None
        raise UsageError(f"{where}: it holds a '{algo}' run, not a distill run")
    try:
        args = distill_args(run_dir)
    except UsageError as err:
        raise UsageError(f"{where}: {str(err).removeprefix('cannot resume: ')}") from None
    if args.task not in tasks.BUILTIN_TASKS:
        raise UsageError(f"{where}: its task '{args.task}' is not a built-in task")
    task = tasks.make(args.task, obs=args.obs)
    cfg = args.distill
    like = student_init(jax.random.PRNGKey(0), task.spec, cfg.hidden, cfg.activation)
    try:
        arrays, header, _ = load_latest(run_dir, config_hash(distill_identity(stored)))
        prefix = ".student"
        mine = {k[len(prefix) :]: a for k, a in arrays.items() if k.startswith(prefix + ".")}
        student = jax.tree.map(jnp.asarray, restore_tree(like, mine))
    except CheckpointError as err:
        raise UsageError(f"{where}: {err}") from None
    rows = header.get("rows") or [{}]
    info = {"run": str(run_dir), "task": args.task, "seed": args.seed,
            "iterations": header.get("episode"), "return": rows[-1].get("return"),
            "teacher": cfg.teacher, "hidden": list(cfg.hidden), "activation": cfg.activation,
            "digest": _digest(student)}  # fmt: skip
    return args.task, student, info


def _load_saved_student(path: Path, like):
    """The student saved in the run directory at the start (``like``: its structure)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mbrax.runs.checkpoint import CheckpointError, restore_tree

    try:
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
        return jax.tree.map(jnp.asarray, restore_tree(like, arrays))
    except (OSError, ValueError, CheckpointError) as err:
        raise UsageError(f"cannot resume: the student {path} is unreadable ({err})") from None


def _stored_args(run_dir: Path) -> tuple[FinetuneArgs, dict]:
    """The arguments and the student's provenance of the finetune run saved in ``run_dir``."""
    from mbrax.cli.train import _from_json

    def build(stored):
        run = {k: stored["args"][k] for k in RUN_OPTIONS}
        run["distill"] = Path(run["distill"])
        args = FinetuneArgs(**run, sac=_from_json(SACConfig, stored["sac"]),
                            finetune=_from_json(FinetuneConfig, stored["finetune"]),
                            out=run_dir)  # fmt: skip
        return args, dict(stored["student"])

    return stored_run_args(run_dir, "finetune", build)


def train_finetune(args: FinetuneArgs) -> Path:
    """Run one fine-tuning experiment (or continue one with ``--resume``); returns the run
    directory."""
    import jax

    from mbrax import tasks
    from mbrax.algos.finetune import FinetuneSAC
    from mbrax.policies.imitation import student_init
    from mbrax.runs.rundir import to_jsonable

    resume_dir, quiet = args.resume, args.quiet
    student = None
    if resume_dir is not None:
        extend_to = args.steps
        args, info = _stored_args(resume_dir)
        if extend_to is not None:
            args = dataclasses.replace(args, steps=extend_to)
    elif args.distill is None:
        raise UsageError("train finetune needs --distill DIR (a `mbrax train distill` run)")
    else:
        _, student, info = load_student(args.distill)
    if args.steps is None:
        args = dataclasses.replace(args, steps=DEFAULT_STEPS)
    steps = _steps(args)
    task = tasks.make(info["task"])
    out = args.out or Path("runs") / f"finetune-{info['task']}-{datetime.now():%Y%m%d-%H%M%S}"
    k_init, eval_key = jax.random.split(jax.random.PRNGKey(args.seed))  # eval_key: distill's
    k_init, k_envs = jax.random.split(k_init)
    if student is None:  # resume: the student saved at the start
        like = student_init(k_init, task.spec, tuple(info["hidden"]), info["activation"])
        student = _load_saved_student(out / STUDENT, like)
    try:
        sac = FinetuneSAC(task, student, args.sac, args.finetune)
        run = RunState(sac.init(k_init), sac.envs_init(k_envs))
    except (ValueError, TypeError) as err:
        raise UsageError(str(err)) from None
    run_args = {k: getattr(args, k) for k in RUN_OPTIONS} | {"steps": steps}
    resolved = {"algo": "finetune", "task": info["task"],
                "task_spec": to_jsonable(task.spec._asdict()), "seed": args.seed,
                "eval_episodes": EVAL_EPISODES, "args": to_jsonable(run_args), "student": info,
                "finetune": to_jsonable(args.finetune), "sac": to_jsonable(args.sac)}  # fmt: skip

    def adopt(state, header):
        have = int(state.sac.env_steps)
        if have > steps:
            raise UsageError(f"cannot resume {out} to {steps} env steps: it has {have} already")
        return state

    run_hash, restored, rows = open_run(out, resolved, _identity,
                                        resume_like=run if resume_dir is not None else None,
                                        adopt=adopt, write_rows=_write_metrics)  # fmt: skip
    if restored is not None:
        run = restored
    else:
        from mbrax.data.files import save_npz
        from mbrax.runs.checkpoint import tree_arrays

        save_npz(out / STUDENT, tree_arrays(student))
    recorder = SACRecorder(out, run_hash, info["task"], rows)
    iterate = make_iterate(sac, task, steps=steps, every=args.eval_every, eval_key=eval_key,
                           recorder=recorder)  # fmt: skip
    done = len(rows)
    total = done + len(eval_points(int(run.sac.env_steps), steps, args.eval_every))
    if not rows and not quiet and info.get("return") is not None:
        print(f"the student of {info['run']} returned {info['return']:.1f} at its last "
              "evaluation")  # fmt: skip
    run_stepped(iterate, run, recorder, done=done, total=total, quiet=quiet,
                label=f"finetune on {info['task']}", bar_total=steps,
                bar_done=int(run.sac.env_steps), loss_key="critic_loss", loss_name="critic loss",
                title=f"finetune (sac from a distilled student) on {info['task']}, seed "
                      f"{args.seed}")  # fmt: skip
    return out


__all__ = ["DEFAULT_STEPS", "FinetuneArgs", "load_student", "train_finetune"]
