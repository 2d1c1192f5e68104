"""`mbrax train pets`: one experiment in a run directory, resumable (ilqr: `cli/ilqr.py`)."""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Literal

import numpy as np

from mbrax.algos.pets import (
    DEFAULT_ENSEMBLE,
    DEFAULT_FITTING,
    PETSConfig,
    PlannerConfig,
    SafetyConfig,
)
from mbrax.cli.common import UsageError, _progress

ALGOS = ("pets", "ilqr", "pilco")


@dataclass(frozen=True)
class TrainArgs:
    """Train with PETS: fit an ensemble, plan through it, act, repeat."""

    task: str = "cartpole-swingup"
    """built-in task (see `mbrax tasks`) or a Gymnasium id with a registered reward"""
    seed: int = 0
    episodes: int | None = None
    """real episodes, the random seed episodes included (default 15); with --resume, continue
    the run up to this many (more than it was started with extends it)"""
    seed_episodes: int = PETSConfig.seed_episodes
    out: Path | None = None
    """run directory (default: runs/<algo>-<task>-<time>)"""
    model: Literal["ensemble", "gp", "physics", "oracle"] = "ensemble"
    """what to plan through: the MLP ensemble (--model-kind), a GP on at most --gp-points
    points, the task's physics with the parameters of --params (built-in tasks with a physical
    model), or the task's true dynamics from the true state (oracle, pure-JAX tasks)"""
    params: Path | None = None
    """with --model physics: the parameters `mbrax sysid --out FILE` saved (default: the true
    ones)"""
    gp_points: int = PETSConfig.gp_points
    """with --model gp: the most training points the GP keeps (chosen greedily beyond)"""
    planner: str = PlannerConfig.name
    """cem, icem, mppi or random"""
    horizon: int = PlannerConfig.horizon
    population: int = PlannerConfig.population
    iterations: int = PlannerConfig.iterations
    elites: int = PlannerConfig.elites
    momentum: float = PlannerConfig.momentum
    beta: float = PlannerConfig.beta
    temperature: float = PlannerConfig.temperature
    noise_std: float = PlannerConfig.noise_std
    violation_penalty: float = PlannerConfig.violation_penalty
    """cost of one predicted constraint violation when ranking plans (0: blind to constraints)"""
    execute: Literal["best", "mean"] = PlannerConfig.execute
    """cem/icem: execute the best candidate evaluated, or the final refitted mean (as PETS)"""
    safety: str = SafetyConfig.filter
    """none, or cbf: filter every action through a discrete-time CBF (tasks with constraints)"""
    safety_gamma: float = SafetyConfig.gamma
    """the filter's decay: h(x_t+1) >= (1 - gamma) h(x_t) + margin"""
    safety_margin: float = SafetyConfig.kappa
    """the margin in standard deviations of the next h over the ensemble members"""
    propagation: str = PETSConfig.propagation
    """ts1, tsinf, mean or all"""
    particles: int = PETSConfig.particles
    assignment: Literal["random", "stratified"] = PETSConfig.assignment
    """tsinf: members assigned to particles at random in every planning call (PETS), or
    particle p to member p mod members (stratified)"""
    deterministic_noise: bool = PETSConfig.deterministic_noise
    """with --model-kind deterministic, particles also draw noise of the holdout-MSE variance
    (off: they follow the members' means, PETS's DE-TS)"""
    model_kind: Literal["gaussian", "deterministic"] = DEFAULT_ENSEMBLE.kind
    members: int = DEFAULT_ENSEMBLE.members
    hidden: tuple[int, ...] = DEFAULT_ENSEMBLE.hidden
    max_epochs: int = DEFAULT_FITTING.max_epochs
    patience: int = DEFAULT_FITTING.patience
    batch_size: int = DEFAULT_FITTING.batch_size
    learning_rate: float = DEFAULT_FITTING.learning_rate
    process_noise: float = 0.0
    obs_noise: float = 0.0
    heteroskedastic: bool = False
    """process noise on the velocities that grows with the angular speed (built-in tasks)"""
    quiet: bool = False
    """no progress bar"""
    tensorboard: bool = False
    """also write TensorBoard event files to DIR/tensorboard (needs mbrax[tensorboard])"""
    init_model: Path | None = None
    """start from the model saved in this directory (a run or `mbrax fit-model`); its
    architecture replaces --model-kind/--members/--hidden"""
    resume: Path | None = None
    """continue the run saved in this directory (its own config is used; other flags are
    ignored)"""


def _make_task(args: TrainArgs):
    from mbrax import tasks

    if args.task in tasks.BUILTIN_TASKS:
        return tasks.make(args.task, process_noise=args.process_noise, obs_noise=args.obs_noise,
                          heteroskedastic=args.heteroskedastic)  # fmt: skip
    if args.process_noise or args.obs_noise:
        raise UsageError("--process-noise/--obs-noise apply to built-in tasks only")
    if args.model == "oracle":
        raise UsageError(f"--model oracle needs a pure-JAX task; '{args.task}' is a Gymnasium id")
    try:
        return tasks.make_gym_task(args.task)
    except ValueError as err:
        raise UsageError(str(err)) from None


def _init_model_config(path: Path):
    """The ModelConfig saved in ``path/model.json``."""
    from mbrax.runs.rundir import load_model_meta

    try:
        return load_model_meta(path)[0]
    except FileNotFoundError as err:
        raise UsageError(str(err)) from None


def _load_init_model(pets, path: Path) -> None:
    from mbrax.runs.rundir import load_model

    model, params, elites = load_model(path)
    if (model.obs_dim, model.act_dim) != (pets.spec.obs_dim, pets.spec.act_dim):
        raise UsageError(
            f"the model in {path} has obs/action sizes {model.obs_dim}/"
            f"{model.act_dim}, the task {pets.spec.obs_dim}/{pets.spec.act_dim}"
        )
    pets.set_model(params, elites)


def _pets_config(args: TrainArgs):
    from mbrax.algos.pets import PETSConfig, PlannerConfig
    from mbrax.models import FitConfig, ModelConfig

    try:
        return PETSConfig(
            episodes=PETSConfig.episodes if args.episodes is None else args.episodes,
            seed_episodes=args.seed_episodes,
            model=args.model,
            gp_points=args.gp_points,
            physics_params=None if args.params is None else str(args.params),
            propagation=args.propagation,
            particles=args.particles,
            assignment=args.assignment,
            deterministic_noise=args.deterministic_noise,
            planner=PlannerConfig(
                name=args.planner,
                horizon=args.horizon,
                population=args.population,
                iterations=args.iterations,
                elites=args.elites,
                momentum=args.momentum,
                beta=args.beta,
                temperature=args.temperature,
                noise_std=args.noise_std,
                violation_penalty=args.violation_penalty,
                execute=args.execute,
            ),
            ensemble=(
                _init_model_config(args.init_model)
                if args.init_model is not None
                else ModelConfig(
                    kind=args.model_kind, members=args.members, hidden=tuple(args.hidden)
                )  # fmt: skip
            ),
            fitting=FitConfig(
                max_epochs=args.max_epochs,
                patience=args.patience,
                batch_size=args.batch_size,
                learning_rate=args.learning_rate,
            ),
            safety=SafetyConfig(
                filter=args.safety, gamma=args.safety_gamma, kappa=args.safety_margin
            ),
        )
    except ValueError as err:
        raise UsageError(str(err)) from None


def _stored_args(run_dir: Path, what: str = "resume") -> TrainArgs:
    path = run_dir / "config.json"
    if not path.exists():
        raise UsageError(f"cannot {what}: {path} not found")
    try:
        stored = json.loads(path.read_text())["args"]
        fields = {f.name for f in dataclasses.fields(TrainArgs)}
        kw = {k: v for k, v in stored.items() if k in fields}
        kw["hidden"] = tuple(kw.get("hidden", DEFAULT_ENSEMBLE.hidden))
        kw["out"] = run_dir
        kw["resume"] = None
        return TrainArgs(**kw)
    except (KeyError, TypeError, json.JSONDecodeError) as err:
        raise UsageError(f"cannot {what}: {path} is not an mbrax run config ({err})") from None


# Options added after runs were first saved: left out of the resolved config at their defaults,
# so that the config (and its hash) of a run without them is what it always was.
_NEW_ARGS = {"violation_penalty": PlannerConfig.violation_penalty, "safety": SafetyConfig.filter,
             "safety_gamma": SafetyConfig.gamma, "safety_margin": SafetyConfig.kappa}  # fmt: skip


def _identity(resolved: dict) -> dict:
    """What makes two runs the same run: the resolved config without its episode count (a run
    resumed with more episodes is the same run, extended)."""
    out = json.loads(json.dumps(resolved))
    out["args"].pop("episodes", None)
    out["pets"].pop("episodes", None)
    return out


def _drop_new_defaults(resolved: dict) -> None:
    args, pets = resolved["args"], resolved["pets"]
    for k, default in _NEW_ARGS.items():
        if args.get(k) == default:
            del args[k]
    if pets["planner"].get("violation_penalty") == PlannerConfig.violation_penalty:
        del pets["planner"]["violation_penalty"]
    if pets.get("safety") == dataclasses.asdict(SafetyConfig()):
        del pets["safety"]


def _tensorboard_writer(out: Path):
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        raise UsageError(
            "--tensorboard needs tensorboardX: pip install 'mbrax[tensorboard]'"
        ) from None
    return SummaryWriter(logdir=str(out / "tensorboard"))


def train(algo: str, args: TrainArgs) -> Path:
    """Run one experiment (or continue one with ``--resume``); returns the run directory."""
    import jax
    import jax.numpy as jnp

    from mbrax.algos.pets import PETS, NonFiniteObservation
    from mbrax.data.buffer import buffer_grow, buffer_init, save_buffer
    from mbrax.runs.checkpoint import (
        CheckpointError,
        config_hash,
        load_latest,
        restore_tree,
        save_tree_checkpoint,
    )
    from mbrax.runs.rundir import (
        RunDirError,
        append_metrics,
        plot_learning_curve,
        prepare_run_dir,
        rewrite_config,
        rewrite_metrics,
        save_model,
        to_jsonable,
    )

    if algo not in ALGOS:
        raise UsageError(f"unknown algorithm '{algo}'; choose one of: {', '.join(ALGOS)}")
    resume_dir = args.resume
    started_with = None  # the episodes a resumed run was started with, when extended
    if resume_dir is not None:
        extend_to = args.episodes
        args = _stored_args(resume_dir)
        started_with = _pets_config(args).episodes
        if extend_to is not None:
            args = dataclasses.replace(args, episodes=extend_to)
    cfg = _pets_config(args)
    task = _make_task(args)
    out = args.out or Path("runs") / f"{algo}-{args.task}-{datetime.now():%Y%m%d-%H%M%S}"
    try:
        pets = PETS(task, cfg, seed=args.seed)
    except (ValueError, TypeError) as err:
        raise UsageError(str(err)) from None
    if args.init_model is not None and resume_dir is None:
        _load_init_model(pets, args.init_model)
    stored_args = dataclasses.replace(args, out=None, resume=None)
    resolved = {"algo": algo, "task": args.task, "task_spec": to_jsonable(task.spec._asdict()),
                "seed": args.seed, "args": to_jsonable(stored_args),
                "pets": to_jsonable(cfg)}  # fmt: skip
    _drop_new_defaults(resolved)
    run_hash = config_hash(_identity(resolved))
    rows: list[dict] = []
    if resume_dir is not None:
        try:
            stored = json.loads((out / "config.json").read_text())
            if config_hash(_identity(stored)) != run_hash:
                raise UsageError(f"cannot resume {out}: its config.json does not match its run")
            arrays, header, _ = load_latest(out, run_hash, warn=lambda m: print(m,
                                            file=sys.stderr))  # fmt: skip
            if header["episode"] > cfg.episodes:
                raise UsageError(f"cannot resume {out} to {cfg.episodes} episodes: it has "
                                 f"{header['episode']} already")  # fmt: skip
            # the buffer holds the episodes the run was started with; it grows when extended
            spec = task.spec
            like = pets.state._replace(buffer=buffer_init(started_with * spec.episode_len,
                                                          spec.obs_dim, spec.act_dim))  # fmt: skip
            restored = jax.tree.map(jnp.asarray, restore_tree(like, arrays, header.get("layout")))
            grown = buffer_grow(restored.buffer, pets.buffer.capacity)
            pets.state = restored._replace(buffer=grown)
        except (CheckpointError, ValueError) as err:
            raise UsageError(f"cannot resume: {err}") from None
        if stored != json.loads(json.dumps(resolved)):
            rewrite_config(out, resolved)  # extended: the config now says how far it goes
        rows = header["rows"]
        rewrite_metrics(out, rows)  # drops a row of an episode whose checkpoint never landed
    else:
        try:
            prepare_run_dir(out, resolved)
        except RunDirError as err:
            raise UsageError(str(err)) from None

    writer = _tensorboard_writer(out) if args.tensorboard else None
    t_start = time.perf_counter() - (rows[-1]["wall_s"] if rows else 0.0)
    progress = _progress(args.quiet)
    with progress:
        bar = progress.add_task(f"{algo} on {args.task}", total=cfg.episodes,
                                completed=len(rows), ret="-", loss="-")  # fmt: skip
        while pets.episode < cfg.episodes:
            try:
                row = pets.run_episode()
            except NonFiniteObservation as err:
                save_buffer(pets.buffer, out / "buffer.npz")
                raise UsageError(f"{err}; data so far saved in {out / 'buffer.npz'}") from None
            row["wall_s"] = time.perf_counter() - t_start
            rows.append(row)
            append_metrics(out, row)
            if writer is not None:
                for k, v in row.items():
                    if isinstance(v, (int, float)) and k != "episode":
                        writer.add_scalar(k, float(v), global_step=row["episode"])
                writer.flush()
            save_tree_checkpoint(out, pets.state, {"config_hash": run_hash,
                            "task": args.task, "episode": pets.episode, "rows": rows})  # fmt: skip
            if row.get("fit_diverged"):
                progress.console.print(
                    f"mbrax: warning: the model fit of episode {row['episode']} turned "
                    "non-finite; its params were rolled back to the last good ones"
                )
            loss = row["model_holdout_loss"]
            progress.update(bar, advance=1, ret=f"{row['return']:.1f}",
                            loss="-" if loss != loss else f"{loss:.4f}")  # fmt: skip
    if writer is not None:
        writer.close()
    save_buffer(pets.buffer, out / "buffer.npz")
    if cfg.model == "ensemble":
        save_model(out, pets.model, pets.params, np.asarray(pets.elites))
    plot_learning_curve(out, f"{algo} ({cfg.model} model) on {args.task}, seed {args.seed}")
    best = max(r["return"] for r in rows)
    print(f"done in {time.perf_counter() - t_start:.0f} s; last return {rows[-1]['return']:.1f}, "
          f"best {best:.1f}")  # fmt: skip
    if "violations" in rows[-1]:
        print(f"safety: {sum(r['failed'] for r in rows)}/{len(rows)} episodes with a violation, "
              f"min h {min(r['min_h'] for r in rows):.3g}, "
              f"{sum(r['infeasible'] for r in rows)} infeasible filter steps")  # fmt: skip
    for name in ("config.json", "metrics.csv", "learning_curve.png", "model.npz", "buffer.npz",
                 "checkpoint.npz"):  # fmt: skip
        if (out / name).exists():
            print(f"  {out / name}")
    return out
