"""`mbrax train distill`: distilled MPC with DAgger on a built-in pure-JAX task, in a
resumable run directory.

One iteration of the runner is one DAgger iteration (``algos.distill.Distill.iterate``: the
mixture's episodes, every state labelled by the teacher, the student refitted on all the data),
then the student's evaluation over :data:`EVAL_EPISODES` episodes (the same start states every
time). The checkpoint after each holds the :class:`~mbrax.algos.distill.DistillState` (student,
optimiser, the aggregated dataset, key), so a resumed run continues with the numbers an
uninterrupted one gives; ``--resume DIR --iterations N`` extends a finished run. The teacher is
rebuilt from the config (a PETS run's saved model: a changed one refuses the resume). At the end
``summary.json`` holds the return and the compute per control step of teacher and student.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Annotated, ClassVar, Literal

import tyro
from tyro.constructors import ConstructorRegistry

from mbrax.algos.distill_config import DistillConfig
from mbrax.cli.common import UsageError, config_registry, open_run, run_stepped
from mbrax.cli.sac import SACRecorder, stored_run_args
from mbrax.cli.sac import _write_metrics as write_metrics
from mbrax.planners.config import PlannerConfig

DEFAULT_ITERATIONS = 10
EVAL_EPISODES = 10  # episodes of the student at every evaluation (and of the teacher at the end)
# metrics.csv: one row per DAgger iteration ("episode" is the iteration's number)
FIELDS = ("episode", "labels", "beta", "teacher_share", "rollout_return", "return",
          "return_std", "loss_before", "loss_after", "dataset", "rollout_s", "fit_s",
          "wall_s")  # fmt: skip


@dataclass(frozen=True)
class DistillArgs:
    """Distil a planner into a neural policy with DAgger: the student acts (mixed with the
    teacher early on), the teacher labels every state visited, the student is refitted on all
    of them; it is evaluated after every iteration. Every field of DistillConfig is a flag
    (--teacher, --teacher-run, --rollouts, --beta-decay, --hidden, --planner.horizon, ...)."""

    task: str = "cartpole-swingup"
    """built-in task (see `mbrax tasks`)"""
    seed: int = 0
    """the run's random seed: the same seed gives the same run"""
    obs: Literal["state"] = "state"
    """what the agent observes: the task's state vector"""
    iterations: int | None = None
    """DAgger iterations (default 10); with --resume, continue the run up to this many"""
    teacher_episodes: int = EVAL_EPISODES
    """episodes of the teacher alone evaluated at the end, on the student's start states (0:
    none)"""
    out: Path | None = None
    """run directory (default: runs/distill-<task>-<time>)"""
    resume: Path | None = None
    """continue the run saved in this directory (its own config is used; other flags but
    --iterations, --teacher-episodes and --quiet are ignored)"""
    quiet: bool = False
    """no progress bar"""
    distill: Annotated[DistillConfig, tyro.conf.arg(name="")] = field(default_factory=DistillConfig)

    registry: ClassVar[ConstructorRegistry]  # how tyro parses it (set below)


DistillArgs.registry = config_registry({DistillArgs: {}, DistillConfig: {}, PlannerConfig: {}})

RUN_OPTIONS = ("task", "seed", "obs", "iterations")  # what config.json stores of the arguments


def _make_task(args: DistillArgs):
    from mbrax import tasks

    if args.task not in tasks.BUILTIN_TASKS:
        names = ", ".join(sorted(tasks.BUILTIN_TASKS))
        raise UsageError(f"train distill supports the built-in tasks: {names}; got '{args.task}'")
    try:
        return tasks.make(args.task, obs=args.obs)
    except ValueError as err:
        raise UsageError(str(err)) from None


def _iterations(args: DistillArgs) -> int:
    n = DEFAULT_ITERATIONS if args.iterations is None else args.iterations
    if n <= 0:
        raise UsageError(f"iterations must be positive, got {n}")
    if args.teacher_episodes < 0:
        raise UsageError(f"teacher episodes must be non-negative, got {args.teacher_episodes}")
    return n


def _model_digest(run_dir: Path) -> str | None:
    path = run_dir / "model.npz"
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16] if path.exists() else None


def pets_teacher(run_dir: Path, task_name: str, task):
    """The controller of the finished PETS run in ``run_dir`` (its planner through its saved
    model) as a :class:`~mbrax.algos.distill.Teacher`."""
    from mbrax.algos.distill import Teacher
    from mbrax.algos.pets import PETS
    from mbrax.cli.train import _pets_config
    from mbrax.cli.train import _stored_args as pets_args
    from mbrax.data.buffer import load_buffer
    from mbrax.runs.rundir import load_model

    stored = pets_args(run_dir, "distill from")
    if stored.task != task_name:
        raise UsageError(f"the teacher run {run_dir} is on '{stored.task}', not '{task_name}'")
    cfg = _pets_config(stored)
    if cfg.model not in ("ensemble", "physics", "oracle"):
        raise UsageError(f"teacher pets plans through an ensemble, physics or oracle run; "
                         f"{run_dir} is a '{cfg.model}' run")  # fmt: skip
    pets = PETS(task, cfg, seed=stored.seed)
    if cfg.model == "ensemble":
        if not (run_dir / "model.npz").exists():
            raise UsageError(f"the teacher run {run_dir} has no saved model (model.npz): "
                             "finish it first")  # fmt: skip
        _, params, elites = load_model(run_dir)
        pets.set_model(params, elites)
    support = None
    if cfg.support_cost is not None and cfg.model == "ensemble":
        pets.buffer = load_buffer(run_dir / "buffer.npz")
        support = pets.support()
    params = (pets.params, pets.elites, support)
    return Teacher(lambda p: pets.actor(p[0], p[1], False, p[2]), params, f"pets-{cfg.model}")


def _stored_args(run_dir: Path) -> DistillArgs:
    from mbrax.cli.train import _from_json

    def build(stored):
        run = {k: stored["args"][k] for k in RUN_OPTIONS}
        return DistillArgs(**run, distill=_from_json(DistillConfig, stored["distill"]),
                           out=run_dir)  # fmt: skip

    return stored_run_args(run_dir, "distill", build)


def _identity(resolved: dict) -> dict:
    out = json.loads(json.dumps(resolved))
    out["args"].pop("iterations", None)
    return out


def _write_metrics(out: Path, rows: list[dict]) -> None:
    write_metrics(out, rows, FIELDS)


class DistillRecorder(SACRecorder):
    """The runner's recorder with distillation's columns."""

    fields = FIELDS


def summarise(distill, state, eval_key, teacher_episodes: int, rows: list[dict]) -> dict:
    """Return and compute per control step of teacher and student (``Distill.step_ms``)."""
    import numpy as np

    s = {"student_return": rows[-1]["return"], "student_return_std": rows[-1]["return_std"],
         "teacher": distill.teacher.name, "labels": rows[-1]["labels"]}  # fmt: skip
    if teacher_episodes:
        rets = distill.evaluate_teacher(eval_key, teacher_episodes)
        s.update(teacher_return=float(rets.mean()), teacher_return_std=float(rets.std()))
        s["return_ratio"] = s["student_return"] / s["teacher_return"]
        if teacher_episodes != EVAL_EPISODES:
            s["teacher_episodes"] = teacher_episodes
    ms = distill.step_ms(state.student, eval_key)
    s.update(ms)
    s["compute_ratio"] = ms["student_episode_ms"] / ms["teacher_episode_ms"]
    s["call_ratio"] = ms["student_call_ms"] / ms["teacher_call_ms"]
    s = {k: float(v) if isinstance(v, np.floating) else v for k, v in s.items()}
    return s


def train_distill(args: DistillArgs) -> Path:
    """Run one distillation (or continue one with ``--resume``); returns the run directory."""
    import jax

    from mbrax.algos.distill import Distill, dataset_capacity
    from mbrax.data.buffer import buffer_grow, buffer_init
    from mbrax.data.files import write_atomic
    from mbrax.runs.rundir import to_jsonable

    resume_dir, quiet, teacher_episodes = args.resume, args.quiet, args.teacher_episodes
    started_with = None
    if resume_dir is not None:
        extend_to = args.iterations
        args = _stored_args(resume_dir)
        started_with = _iterations(args)
        if extend_to is not None:
            args = dataclasses.replace(args, iterations=extend_to)
    args = dataclasses.replace(args, teacher_episodes=teacher_episodes)
    n_iter = _iterations(args)
    task = _make_task(args)
    cfg = args.distill
    out = args.out or Path("runs") / f"distill-{args.task}-{datetime.now():%Y%m%d-%H%M%S}"
    teacher, digest = None, None
    if cfg.teacher == "pets":
        teacher_dir = Path(cfg.teacher_run)
        teacher = pets_teacher(teacher_dir, args.task, task)
        digest = _model_digest(teacher_dir)
    try:
        distill = Distill(task, cfg, teacher, iterations=n_iter)
    except (ValueError, TypeError) as err:
        raise UsageError(str(err)) from None
    k_init, eval_key = jax.random.split(jax.random.PRNGKey(args.seed))
    state = distill.init(k_init)
    run_args = {k: getattr(args, k) for k in RUN_OPTIONS} | {"iterations": n_iter}
    resolved = {"algo": "distill", "task": args.task,
                "task_spec": to_jsonable(task.spec._asdict()), "seed": args.seed,
                "eval_episodes": EVAL_EPISODES, "args": to_jsonable(run_args),
                "distill": to_jsonable(cfg), "teacher_model": digest}  # fmt: skip
    like = None
    if resume_dir is not None:
        stored = json.loads((resume_dir / "config.json").read_text())
        if stored.get("teacher_model") != digest:
            raise UsageError(f"cannot resume {out}: the model of its teacher run "
                             f"{cfg.teacher_run} changed since it started")  # fmt: skip
        spec = task.spec  # the dataset holds the iterations the run was started with
        capacity = dataset_capacity(cfg, spec, started_with)
        like = state._replace(data=buffer_init(capacity, spec.obs_dim, spec.act_dim))

    def adopt(restored, header):
        if header["episode"] > n_iter:
            raise UsageError(f"cannot resume {out} to {n_iter} iterations: it has "
                             f"{header['episode']} already")  # fmt: skip
        return restored._replace(data=buffer_grow(restored.data, distill.capacity))

    run_hash, restored, rows = open_run(out, resolved, _identity, resume_like=like, adopt=adopt,
                                        write_rows=_write_metrics)  # fmt: skip
    if restored is not None:
        state = restored
    recorder = DistillRecorder(out, run_hash, args.task, rows)

    def iterate(state):
        state, row = distill.iterate(state)
        rets = distill.evaluate(state.student, eval_key, EVAL_EPISODES)
        row.update({"return": float(rets.mean()), "return_std": float(rets.std())})
        return state, row

    def summary(state, elapsed) -> None:  # summary.json, then the lines
        rows = recorder.rows
        s = summarise(distill, state, eval_key, args.teacher_episodes, rows)
        write_atomic(out / "summary.json", lambda f: f.write(json.dumps(s, indent=2).encode()))
        print(f"done in {elapsed():.0f} s; {rows[-1]['labels']} teacher labels, "
              f"student return {s['student_return']:.1f}")  # fmt: skip
        if s.get("teacher_return", 0) > 0:
            print(f"teacher return {s['teacher_return']:.1f}: the student has "
                  f"{100 * s['return_ratio']:.0f}% of it")  # fmt: skip
        print(f"per control step: teacher {s['teacher_episode_ms']:.3g} ms, student "
              f"{s['student_episode_ms']:.3g} ms (1/{1 / s['compute_ratio']:.0f}); one call "
              f"from Python: {s['teacher_call_ms']:.3g} ms and {s['student_call_ms']:.3g} "
              "ms")  # fmt: skip
        for name in ("config.json", "metrics.csv", "summary.json", "learning_curve.png",
                     "checkpoint.npz"):  # fmt: skip
            if (out / name).exists():
                print(f"  {out / name}")

    run_stepped(iterate, state, recorder, done=int(state.iteration), total=n_iter, quiet=quiet,
                label=f"distill {cfg.teacher} on {args.task}", bar_total=n_iter,
                bar_done=len(rows), loss_key="loss_after", loss_name="imitation loss",
                unit="iterations", per_iteration=True, summary=summary,
                title=f"distill ({cfg.teacher} teacher) on {args.task}, seed "
                      f"{args.seed}")  # fmt: skip
    return out


__all__ = ["EVAL_EPISODES", "FIELDS", "DistillArgs", "pets_teacher", "train_distill"]
