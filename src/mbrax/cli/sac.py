"""`mbrax train sac`: soft actor-critic on a built-in pure-JAX task, or on a Gymnasium or
DeepMind Control one (``dmc:...``), in a resumable run directory.

One iteration of the runner is the ``SAC.train_chunk`` calls up to the next evaluation point
(every ``--eval-every`` env steps, and the run's last step), then the deterministic policy's
evaluation over :data:`EVAL_EPISODES` episodes (the same start states every time). The
checkpoint after each holds :class:`RunState`, the SAC state and the environments' state as
one value, so a resumed run continues with the numbers an uninterrupted one gives; the run's
identity leaves out its step count, so ``--resume DIR --steps N`` extends a finished run.

On a Gymnasium or DMC task the environment is stepped in Python (``SAC.gym_chunk``: one
jitted act and one jitted add-and-update call per env step) and evaluated in an instance of
its own; the checkpoint holds the SAC state only (``RunState.envs`` is None), so a resumed run
starts a new episode and its numbers are not those of an uninterrupted run.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Annotated, ClassVar, Literal, NamedTuple

import tyro
from tyro.constructors import ConstructorRegistry

from mbrax.acting import EnvsState
from mbrax.cli.common import (
    UsageError,
    config_registry,
    open_run,
    run_stepped,
)
from mbrax.policies.sac import SACConfig, SACState
from mbrax.runs.runner import RunRecorder

DEFAULT_STEPS = 100_000
EVAL_EPISODES = 10  # episodes of the deterministic policy at every evaluation
LOSSES = ("critic_loss", "actor_loss", "alpha", "entropy", "q")  # chunk metrics kept per row
# metrics.csv: one row per evaluation ("episode" is the evaluation's number)
FIELDS = ("episode", "env_steps", "return", "return_std", *LOSSES, "train_reward", "updates",
          "wall_s")  # fmt: skip


@dataclass(frozen=True)
class SACArgs:
    """Train with SAC (soft actor-critic) on a built-in pure-JAX task (the environments' steps
    and the updates run as one compiled program) or a Gymnasium or dmc: id (the environment
    stepped in Python, a compiled act and a compiled update call per step), and the
    deterministic policy is evaluated every --eval-every env steps. Every field of SACConfig is
    a flag (--hidden, --batch-size, --warmup-steps, ...)."""

    task: str = "cartpole-swingup"
    """built-in task (see `mbrax tasks`), or a Gymnasium or dmc: id with continuous actions and
    a registered reward (stepped in Python)"""
    seed: int = 0
    """the run's random seed: the same seed gives the same run"""
    obs: Literal["state"] = "state"
    """what the agent observes: the task's state vector (positions and pixels join with the
    tasks and models that need them)"""
    steps: int | None = None
    """env steps in all, every environment's together (default 100000); with --resume,
    continue the run up to this many (more than it was started with extends it)"""
    eval_every: int = 5000
    """env steps between evaluations of the deterministic policy (10 episodes); like --steps,
    a multiple of --chunk-steps x --n-envs"""
    out: Path | None = None
    """run directory (default: runs/sac-<task>-<time>)"""
    resume: Path | None = None
    """continue the run saved in this directory (its own config is used; other flags but
    --steps and --quiet are ignored)"""
    quiet: bool = False
    """no progress bar"""
    sac: Annotated[SACConfig, tyro.conf.arg(name="")] = field(default_factory=SACConfig)

    registry: ClassVar[ConstructorRegistry]  # how tyro parses it (set below)


SACArgs.registry = config_registry({SACArgs: {}, SACConfig: {}})

# what a run directory stores of its arguments, besides the SACConfig
RUN_OPTIONS = tuple(f.name for f in dataclasses.fields(SACArgs)
                    if f.name not in ("sac", "out", "resume", "quiet"))  # fmt: skip


class RunState(NamedTuple):
    """What a SAC run carries between evaluations, checkpointed by key path."""

    sac: SACState
    envs: EnvsState | None  # None on a Python-stepped task: the environment is not checkpointed


def make_stepped_task(name: str, algo: str):
    """The Gymnasium or DeepMind Control task ``name`` (stepped in Python) for ``train
    ALGO``: one with continuous actions and a registered JAX reward, else a ``UsageError``."""
    from mbrax import tasks

    try:
        task = tasks.make_gym_task(name)
    except ValueError as err:
        raise UsageError(f"{err}; train {algo} takes a built-in task or a Gymnasium or dmc: id "
                         "with a registered reward") from None  # fmt: skip
    if task.spec.num_actions is not None:
        task.close()
        raise UsageError(f"train {algo} needs continuous actions; '{name}' has "
                         f"{task.spec.num_actions} discrete ones")  # fmt: skip
    return task


def _make_task(args: SACArgs):
    from mbrax import tasks

    if args.task not in tasks.BUILTIN_TASKS:
        return make_stepped_task(args.task, "sac")
    try:
        return tasks.make(args.task, obs=args.obs)
    except ValueError as err:
        raise UsageError(str(err)) from None


def _steps(args: SACArgs) -> int:
    """The run's total env steps, checked against the evaluation period and the chunk size."""
    steps = DEFAULT_STEPS if args.steps is None else args.steps
    if steps <= 0 or args.eval_every <= 0:
        raise UsageError(f"steps and eval every must be positive, got {steps} and "
                         f"{args.eval_every}")  # fmt: skip
    chunk = args.sac.chunk_steps * args.sac.n_envs
    for flag, n in (("--eval-every", args.eval_every), ("--steps", steps)):
        if n % chunk:
            raise UsageError(f"{flag} ({n}) must be a multiple of the env steps of one compiled "
                             f"chunk (--chunk-steps x --n-envs = {chunk})")  # fmt: skip
    return steps


def eval_points(env_steps: int, steps: int, every: int) -> list[int]:
    """The evaluation points after ``env_steps``: the multiples of ``every`` below ``steps``,
    then ``steps``."""
    if env_steps >= steps:
        return []
    return [*range((env_steps // every + 1) * every, steps, every), steps]


def stored_run_args(run_dir: Path, algo: str, build):
    """The arguments of the ``train ALGO`` run saved in ``run_dir``: ``build(stored)`` makes
    them from its config.json; a missing, foreign or broken one is a ``UsageError``."""
    path = run_dir / "config.json"
    if not path.exists():
        raise UsageError(f"cannot resume: {path} not found")
    try:
        stored = json.loads(path.read_text())
        if stored.get("algo") != algo:
            raise UsageError(f"cannot resume {run_dir} with train {algo}: it holds a "
                             f"'{stored.get('algo')}' run")  # fmt: skip
        return build(stored)
    except (AttributeError, KeyError, TypeError, ValueError) as err:
        raise UsageError(
            f"cannot resume: {path} is not an mbrax {algo} run config ({err})"
        ) from None


def _stored_args(run_dir: Path) -> SACArgs:
    """The arguments of the SAC run saved in ``run_dir``."""
    from mbrax.cli.train import _from_json

    def build(stored):
        run = {k: stored["args"][k] for k in RUN_OPTIONS}
        return SACArgs(**run, sac=_from_json(SACConfig, stored["sac"]), out=run_dir)

    return stored_run_args(run_dir, "sac", build)


def _identity(resolved: dict) -> dict:
    """What makes two runs the same run: the resolved config without its step count."""
    out = json.loads(json.dumps(resolved))
    out["args"].pop("steps", None)
    return out


def _write_metrics(out: Path, rows: list[dict], fields=FIELDS) -> None:
    """``metrics.csv`` with exactly ``rows`` in the columns ``fields``, written atomically."""
    from mbrax.data.files import write_atomic

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, extrasaction="ignore", lineterminator="\r\n")
    w.writeheader()
    for row in rows:
        w.writerow({k: row.get(k, "") for k in fields})
    write_atomic(out / "metrics.csv", lambda f: f.write(buf.getvalue().encode()))


class SACRecorder(RunRecorder):
    """The runner's recorder with fixed columns in ``metrics.csv`` (``fields``: SAC's; MBPO's
    recorder sets its own): the metrics first, then the checkpoint (a resume rewrites the
    metrics from the checkpoint's rows)."""

    fields: tuple[str, ...] = FIELDS

    def record(self, row: dict, state, episode: int) -> None:
        from mbrax.runs.checkpoint import save_tree_checkpoint

        self.rows.append(row)
        _write_metrics(self.out, self.rows, self.fields)
        header = {"config_hash": self.run_hash, "task": self.task, "episode": episode,
                  "rows": self.rows}  # fmt: skip
        save_tree_checkpoint(self.out, state, header)


def make_iterate(sac, task, *, steps: int, every: int, eval_key, recorder: SACRecorder,
                 eval_task=None):  # fmt: skip
    """``iterate(run) -> (run, row)``: train chunks up to the next evaluation point, then
    evaluate. The row's losses are means over the env steps that were followed by updates
    (NaN when none were: the warm-up). On a Python-stepped task the chunks step ``task`` in
    Python and the evaluation runs in ``eval_task``, an instance of its own."""
    import jax
    import numpy as np

    from mbrax.policies.sac import evaluate

    per_step = sac.config.updates_per_env_step
    stepped = {}  # the Python-stepped environment, made at the first chunk (so on resume)

    def chunk(state, envs):
        if not sac.python_stepped:
            return sac.train_chunk(state, envs)
        held = stepped.get("stepper")
        if held is None or held.at != int(state.env_steps):
            held = stepped["stepper"] = sac.stepper(task, state)
        state, m = sac.gym_chunk(state, held)
        return state, envs, m

    def iterate(run: RunState):
        state, envs = run
        target = eval_points(int(state.env_steps), steps, every)[0]
        sums, learned, rewards = dict.fromkeys(LOSSES, 0.0), 0, []
        updates = int(state.updates)
        while int(state.env_steps) < target:
            state, envs, m = chunk(state, envs)
            m = jax.device_get(m)
            n = (int(m["updates"]) - updates) // per_step  # this chunk's steps that learned
            updates = int(m["updates"])
            for k in LOSSES:
                sums[k] += n * float(m[k])
            learned += n
            rewards.append(float(m["reward"]))
        rets = np.asarray(evaluate(state, task if eval_task is None else eval_task, eval_key,
                                   EVAL_EPISODES), np.float64)  # fmt: skip
        row = {"episode": len(recorder.rows) + 1, "env_steps": int(state.env_steps),
               "return": float(rets.mean()), "return_std": float(rets.std()),
               **{k: sums[k] / learned if learned else math.nan for k in LOSSES},
               "train_reward": float(np.mean(rewards)), "updates": updates}  # fmt: skip
        return RunState(state, envs), row

    return iterate


def train_sac(args: SACArgs) -> Path:
    """Run one SAC experiment (or continue one with ``--resume``); returns the run directory."""
    import jax

    from mbrax.policies.sac import SAC
    from mbrax.runs.rundir import to_jsonable

    resume_dir, quiet = args.resume, args.quiet
    if resume_dir is not None:
        extend_to = args.steps
        args = _stored_args(resume_dir)
        if extend_to is not None:
            args = dataclasses.replace(args, steps=extend_to)
    steps = _steps(args)
    task = _make_task(args)
    out = args.out or Path("runs") / f"sac-{args.task}-{datetime.now():%Y%m%d-%H%M%S}"
    try:
        sac = SAC(task, args.sac)
    except (ValueError, TypeError) as err:
        raise UsageError(str(err)) from None
    k_init, k_envs, eval_key = jax.random.split(jax.random.PRNGKey(args.seed), 3)
    eval_task = None
    if sac.python_stepped:  # the evaluation's own instance; the environment lives outside
        eval_task = make_stepped_task(args.task, "sac")
        run = RunState(sac.init(k_init), None)
    else:
        run = RunState(sac.init(k_init), sac.envs_init(k_envs))
    run_args = {k: getattr(args, k) for k in RUN_OPTIONS} | {"steps": steps}
    resolved = {"algo": "sac", "task": args.task, "task_spec": to_jsonable(task.spec._asdict()),
                "seed": args.seed, "eval_episodes": EVAL_EPISODES, "args": to_jsonable(run_args),
                "sac": to_jsonable(args.sac)}  # fmt: skip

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
    recorder = SACRecorder(out, run_hash, args.task, rows)
    iterate = make_iterate(sac, task, steps=steps, every=args.eval_every, eval_key=eval_key,
                           recorder=recorder, eval_task=eval_task)  # fmt: skip
    done = len(rows)
    total = done + len(eval_points(int(run.sac.env_steps), steps, args.eval_every))
    run_stepped(iterate, run, recorder, done=done, total=total, quiet=quiet,
                label=f"sac on {args.task}", bar_total=steps, bar_done=int(run.sac.env_steps),
                loss_key="critic_loss", loss_name="critic loss",
                title=f"sac on {args.task}, seed {args.seed} (evaluation every "
                      f"{args.eval_every} env steps)")  # fmt: skip
    return out


__all__ = ["EVAL_EPISODES", "FIELDS", "RunState", "SACArgs", "eval_points", "make_stepped_task",
           "train_sac"]  # fmt: skip
