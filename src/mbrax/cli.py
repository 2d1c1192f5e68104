"""The ``mbrax`` command.

    mbrax train pets --task cartpole-swingup --seed 0 --episodes 15 --out DIR
    mbrax tasks

Errors a user can cause print one line and exit with status 2; nothing saved is lost.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import re
import sys
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Literal

import jax.numpy as jnp
import numpy as np
import tyro

from mbrax.algos.pets import DEFAULT_ENSEMBLE, DEFAULT_FITTING, PETSConfig, PlannerConfig

ALGOS = ("pets", "ilqr")


class UsageError(Exception):
    """A mistake of the user's: reported as one line, exit status 2."""


@dataclass(frozen=True)
class TrainArgs:
    """Train with PETS: fit an ensemble, plan through it, act, repeat."""

    task: str = "cartpole-swingup"
    """built-in task (see `mbrax tasks`) or a Gymnasium id with a registered reward"""
    seed: int = 0
    episodes: int = PETSConfig.episodes
    """real episodes, the random seed episodes included"""
    seed_episodes: int = PETSConfig.seed_episodes
    out: Path | None = None
    """run directory (default: runs/<algo>-<task>-<time>)"""
    model: Literal["learned", "oracle"] = "learned"
    """'oracle' plans with the task's true dynamics (pure-JAX tasks only)"""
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
    propagation: str = PETSConfig.propagation
    """ts1, tsinf, mean or all"""
    particles: int = PETSConfig.particles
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
    from mbrax.models import ModelConfig

    meta = path / "model.json"
    if not meta.exists():
        raise UsageError(f"no saved model in {path} (model.json missing)")
    c = json.loads(meta.read_text())["config"]
    return ModelConfig(**{**c, "hidden": tuple(c["hidden"])}), json.loads(meta.read_text())


def _load_init_model(pets, path: Path) -> None:
    from mbrax.runs.rundir import load_model

    model, params, elites = load_model(path)
    if (model.obs_dim, model.act_dim) != (pets.spec.obs_dim, pets.spec.act_dim):
        raise UsageError(
            f"the model in {path} has obs/action sizes {model.obs_dim}/"
            f"{model.act_dim}, the task {pets.spec.obs_dim}/{pets.spec.act_dim}"
        )
    pets.params = params
    pets.elites = jnp.asarray(np.sort(elites), jnp.int32)


def _pets_config(args: TrainArgs):
    from mbrax.algos.pets import PETSConfig, PlannerConfig
    from mbrax.models import FitConfig, ModelConfig

    try:
        return PETSConfig(
            episodes=args.episodes,
            seed_episodes=args.seed_episodes,
            model=args.model,
            propagation=args.propagation,
            particles=args.particles,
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
            ),
            ensemble=(
                _init_model_config(args.init_model)[0]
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
        )
    except ValueError as err:
        raise UsageError(str(err)) from None


@dataclass(frozen=True)
class ILQRArgs:
    """Train with iLQR-MPC: identify the physical parameters, plan with iLQR, act, refit."""

    task: str = "cartpole-swingup"
    """cartpole-swingup or pendulum-swingup"""
    seed: int = 0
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
                         refit=args.refit)  # fmt: skip
        agent = ILQRMPC(tasks.make(args.task), cfg, seed=args.seed)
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
        from mbrax.algos import sysid

        table = sysid.format_table(agent.last_fit, agent.true)
        (out / "sysid.txt").write_text(table + "\n")
        print(table)
    print(f"done in {time.perf_counter() - t0:.0f} s; last return {rows[-1]['return']:.1f}")
    for name in ("config.json", "metrics.csv", "learning_curve.png", "sysid.txt"):
        if (out / name).exists():
            print(f"  {out / name}")
    return out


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
    from mbrax.algos.pets import PETS, NonFiniteObservation
    from mbrax.data.buffer import save_buffer
    from mbrax.runs.checkpoint import CheckpointError, config_hash, load_latest, save_checkpoint
    from mbrax.runs.rundir import (
        RunDirError,
        append_metrics,
        plot_learning_curve,
        prepare_run_dir,
        rewrite_metrics,
        save_model,
        to_jsonable,
    )

    if algo not in ALGOS:
        raise UsageError(f"unknown algorithm '{algo}'; choose one of: {', '.join(ALGOS)}")
    resume_dir = args.resume
    if resume_dir is not None:
        args = _stored_args(resume_dir)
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
    run_hash = config_hash(resolved)
    rows: list[dict] = []
    if resume_dir is not None:
        try:
            stored = json.loads((out / "config.json").read_text())
            if config_hash(stored) != run_hash:
                raise UsageError(f"cannot resume {out}: its config.json does not match its run")
            arrays, header, _ = load_latest(out, run_hash, warn=lambda m: print(m,
                                            file=sys.stderr))  # fmt: skip
            pets.load_state_arrays(arrays)
        except (CheckpointError, ValueError) as err:
            raise UsageError(f"cannot resume: {err}") from None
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
            save_checkpoint(out, pets.state_arrays(), {"config_hash": run_hash,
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
    if cfg.model == "learned":
        save_model(out, pets.model, pets.params, np.asarray(pets.elites))
    plot_learning_curve(out, f"{algo} ({cfg.model} model) on {args.task}, seed {args.seed}")
    best = max(r["return"] for r in rows)
    print(f"done in {time.perf_counter() - t_start:.0f} s; last return {rows[-1]['return']:.1f}, "
          f"best {best:.1f}")  # fmt: skip
    for name in ("config.json", "metrics.csv", "learning_curve.png", "model.npz", "buffer.npz",
                 "checkpoint.npz"):  # fmt: skip
        if (out / name).exists():
            print(f"  {out / name}")
    return out


@dataclass(frozen=True)
class DiagnoseArgs:
    """Diagnose a run's final model on the trajectory collected after its last fit."""

    run_dir: tyro.conf.Positional[Path]
    horizon: int | None = None
    """longest k for the k-step error (default: the run's planning horizon)"""


def diagnose_run(args: DiagnoseArgs) -> dict:
    from mbrax.data.buffer import load_buffer
    from mbrax.runs.diagnose import diagnose, plot_diagnosis, split_episodes, write_summary
    from mbrax.runs.rundir import load_model

    run_dir = args.run_dir
    for name in ("config.json", "model.json", "model.npz", "buffer.npz"):
        if not (run_dir / name).exists():
            raise UsageError(
                f"{run_dir} is not a finished run with a learned model ({name} missing)"
            )
    config = json.loads((run_dir / "config.json").read_text())
    horizon = args.horizon or config["pets"]["planner"]["horizon"]
    if horizon <= 0:
        raise UsageError(f"horizon must be positive, got {horizon}")
    model, params, elites = load_model(run_dir)
    buf = load_buffer(run_dir / "buffer.npz")
    size = int(buf.size)
    last = int(np.max(np.asarray(buf.data.episode[:size])))
    # the final model was fitted before the last episode, which it then controlled: that
    # episode is the data collected after the last fit
    held = split_episodes(buf.data, size, [last])
    d = diagnose(model, params, elites, held, horizon)
    paths = plot_diagnosis(d, run_dir)
    summary = write_summary(run_dir, d, {"held_out_episodes": [last + 1], "horizon": horizon})
    print(f"held-out episode {last + 1} ({d.true_next.shape[0]} transitions)")
    ks = [1, 5, 10, horizon]
    print(
        "k-step RMSE / state std: "
        + ", ".join(
            f"k={k}: {d.k_step_rmse[k - 1]:.4f}" for k in sorted(set(ks)) if k <= len(d.k_step_rmse)
        )
    )
    print("expected calibration error per dim: " + ", ".join(f"{e:.3f}" for e in d.ece)
          + f" (mean {d.ece.mean():.3f})")  # fmt: skip
    print(f"disagreement vs error (Spearman): {d.disagreement_error_corr:.2f}")
    for p in [*paths, summary]:
        print(f"  {p}")
    return d.summary()


@dataclass(frozen=True)
class EvalArgs:
    """Run a saved run's controller (its final model and planner) without learning."""

    run_dir: tyro.conf.Positional[Path]
    episodes: int = 5
    seed: int = 1000
    video: bool = False
    """write the first episode as eval.gif (built-in tasks: the pure-JAX renderer; Gymnasium
    envs: their rgb_array renderer, where an OpenGL backend exists)"""


def eval_run(args: EvalArgs) -> dict:
    from mbrax import tasks
    from mbrax.algos.pets import PETS
    from mbrax.runs.rundir import load_model

    if args.episodes <= 0:
        raise UsageError(f"episodes must be positive, got {args.episodes}")
    stored = _stored_args(args.run_dir, "evaluate")
    cfg = _pets_config(stored)
    if args.video and stored.task not in tasks.BUILTIN_TASKS:
        try:
            task = tasks.make_gym_task(stored.task, render_mode="rgb_array")
        except ValueError as err:
            raise UsageError(str(err)) from None
    else:
        task = _make_task(stored)
    pets = PETS(task, cfg, seed=args.seed)
    if cfg.model == "learned":
        if not (args.run_dir / "model.npz").exists():
            raise UsageError(f"{args.run_dir} has no saved model (model.npz missing)")
        model, params, elites = load_model(args.run_dir)
        if model.config != pets.model.config:
            raise UsageError(f"the saved model in {args.run_dir} does not match its config")
        pets.params, pets.elites = params, jnp.asarray(np.sort(elites), jnp.int32)
    if args.video and pets.is_jax is False:
        pets.frames = []
    t0 = time.perf_counter()
    try:
        results = pets.evaluate(args.episodes)
    except Exception as err:  # a renderer without an OpenGL backend fails here
        if pets.frames is not None:
            raise UsageError(f"cannot render {stored.task}: {err} (MuJoCo needs an OpenGL "
                             "backend: set MUJOCO_GL=egl or osmesa)") from None  # fmt: skip
        raise
    returns = np.array([r.ret for r in results])
    summary = {"episodes": args.episodes, "seed": args.seed, "returns": returns.tolist(),
               "mean": float(returns.mean()), "std": float(returns.std()),
               "plan_ms": float(np.mean([r.plan_ms for r in results])),
               "wall_s": time.perf_counter() - t0}  # fmt: skip
    print(
        f"{stored.task}: return {returns.mean():.1f} +- {returns.std():.1f} over "
        f"{args.episodes} episodes (min {returns.min():.1f}, max {returns.max():.1f})"
    )
    (args.run_dir / "eval.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"  {args.run_dir / 'eval.json'}")
    if args.video:
        import imageio.v2 as imageio

        from mbrax.tasks.render import render_episode

        if pets.is_jax:
            frames = np.asarray(render_episode(stored.task, results[0].transitions.obs))
        else:
            frames = np.asarray(pets.frames[: results[0].transitions.obs.shape[0]])
        path = args.run_dir / "eval.gif"
        imageio.mimsave(path, list(frames[::2]), duration=2 * task.spec.dt, loop=0)
        print(f"  {path}")
    return summary


@dataclass(frozen=True)
class ExportArgs:
    """Export a run's transitions as a Minari dataset."""

    run_dir: tyro.conf.Positional[Path]
    dataset_id: str
    """Minari id, e.g. mbrax/cartpole-swingup/pets-v0"""


def export_run(args: ExportArgs) -> None:
    from mbrax import tasks
    from mbrax.data.buffer import load_buffer
    from mbrax.data.datasets import export_minari

    stored = _stored_args(args.run_dir, "export")
    if not (args.run_dir / "buffer.npz").exists():
        raise UsageError(f"{args.run_dir} holds no transitions (buffer.npz missing)")
    buf = load_buffer(args.run_dir / "buffer.npz")
    if stored.task in tasks.BUILTIN_TASKS:
        tasks.register_jax_tasks_with_gymnasium()
        env_id = f"mbrax/{stored.task}-v0"
        spec = tasks.make(stored.task).spec
    else:
        env_id = stored.task
        spec = tasks.make_gym_task(stored.task).spec
    try:
        ds = export_minari(buf, args.dataset_id, env_id=env_id, act_low=spec.act_low,
                           act_high=spec.act_high, algorithm_name="mbrax-pets")  # fmt: skip
    except ValueError as err:
        raise UsageError(str(err).splitlines()[0]) from None
    print(f"exported {ds.total_episodes} episodes ({ds.total_steps} steps) of {stored.task} as "
          f"Minari dataset '{args.dataset_id}'")  # fmt: skip


@dataclass(frozen=True)
class FitModelArgs:
    """Fit a dynamics-model ensemble offline on a Minari dataset."""

    dataset: str
    """a local Minari dataset id"""
    out: Path
    task: str | None = None
    """the task the model is for (default: from the dataset's environment)"""
    seed: int = 0
    model_kind: Literal["gaussian", "deterministic"] = DEFAULT_ENSEMBLE.kind
    members: int = DEFAULT_ENSEMBLE.members
    hidden: tuple[int, ...] = DEFAULT_ENSEMBLE.hidden
    max_epochs: int = 200
    patience: int = 20
    batch_size: int = DEFAULT_FITTING.batch_size
    learning_rate: float = DEFAULT_FITTING.learning_rate


def fit_model_cmd(args: FitModelArgs) -> Path:
    import jax

    from mbrax import tasks
    from mbrax.data.datasets import import_minari
    from mbrax.models import FitConfig, ModelConfig, fit, make_model
    from mbrax.runs.rundir import RunDirError, prepare_run_dir, save_model, to_jsonable

    try:
        buf, info = import_minari(args.dataset)
        model_cfg = ModelConfig(kind=args.model_kind, members=args.members,
                                hidden=tuple(args.hidden))  # fmt: skip
        fit_cfg = FitConfig(
            max_epochs=args.max_epochs,
            patience=args.patience,
            batch_size=args.batch_size,
            learning_rate=args.learning_rate,
        )
    except ValueError as err:
        raise UsageError(str(err)) from None
    task = args.task
    if task is None:
        env_id = info["env_id"] or ""
        prefix = "mbrax/"
        task = env_id[len(prefix) : -3] if env_id.startswith(prefix) else env_id
        if not task:
            raise UsageError(f"dataset '{args.dataset}' names no environment; pass --task")
    if task not in tasks.BUILTIN_TASKS and task not in tasks.GYM_REWARDS:
        raise UsageError(f"unknown task '{task}'")
    train_args = TrainArgs(task=task, seed=args.seed, model_kind=args.model_kind,
                           members=args.members, hidden=tuple(args.hidden),
                           particles=args.members, max_epochs=args.max_epochs,
                           patience=args.patience)  # fmt: skip
    config = {"algo": "fit-model", "task": task, "dataset": args.dataset, "dataset_info": info,
              "args": to_jsonable(train_args), "fitting": to_jsonable(fit_cfg),
              "pets": to_jsonable(_pets_config(train_args))}  # fmt: skip
    try:
        prepare_run_dir(args.out, config)
    except RunDirError as err:
        raise UsageError(str(err)) from None
    model = make_model(model_cfg, info["obs_dim"], info["act_dim"])
    key = jax.random.PRNGKey(args.seed)
    params, res = fit(model, model.init(key), buf, jax.random.fold_in(key, 1), fit_cfg)
    save_model(args.out, model, params, res.elites)
    summary = {"holdout_score": res.holdout_mse.tolist(), "elite_score": res.elite_mse,
               "epochs": res.epochs, "diverged": res.diverged, "steps": info["steps"]}  # fmt: skip
    (args.out / "fit.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"fitted on {info['steps']} transitions of '{args.dataset}' in {res.epochs} epochs; "
          f"holdout score {res.elite_mse:.4f}")  # fmt: skip
    for name in ("config.json", "model.npz", "fit.json"):
        print(f"  {args.out / name}")
    return args.out


SYSID_FREE = {
    "cartpole-swingup": ("cart_mass", "pole_mass", "pole_length", "cart_friction"),
    "pendulum-swingup": ("mass", "length", "damping"),
}


@dataclass(frozen=True)
class SysidArgs:
    """Identify a built-in task's physical parameters from data of its own simulator."""

    task: str = "cartpole-swingup"
    signal: Literal["random-steps", "chirp", "prbs", "zero"] = "random-steps"
    """excitation; 'zero' shows what unexciting data look like"""
    steps: int = 300
    seed: int = 0
    free: tuple[str, ...] | None = None
    """parameters to identify (default: all that are identifiable with the gear known)"""
    guess_scale: float = 1.4
    """initial guess: every free parameter times this factor"""
    horizon: int = 1
    """residuals of k-step rollouts (multiple shooting) instead of one-step ones"""
    substeps: int = 2
    """RK4 substeps of the identified model (the simulator uses its own integrator)"""
    process_noise: float = 0.0
    obs_noise: float = 0.0
    """noise added to the recorded states"""
    out: Path | None = None
    """also write the result as JSON to this file"""


def sysid_cmd(args: SysidArgs) -> dict:
    import jax

    from mbrax import tasks
    from mbrax.algos import sysid
    from mbrax.data import excitation
    from mbrax.models import physics

    if args.task not in SYSID_FREE:
        raise UsageError(f"sysid supports the built-in tasks {', '.join(SYSID_FREE)}; "
                         f"got '{args.task}'")  # fmt: skip
    for name in ("steps", "horizon", "substeps"):
        if getattr(args, name) <= 0:
            raise UsageError(f"{name} must be positive, got {getattr(args, name)}")
    if args.guess_scale <= 0:
        raise UsageError(f"guess scale must be positive, got {args.guess_scale}")
    true = physics.CartPoleParams() if args.task == "cartpole-swingup" else physics.PendulumParams()
    free = args.free or SYSID_FREE[args.task]
    unknown = [f for f in free if f not in true._fields]
    if unknown:
        raise UsageError(f"unknown parameter(s) {', '.join(unknown)}; "
                         f"{args.task} has {', '.join(true._fields)}")  # fmt: skip
    task = tasks.make(args.task, process_noise=args.process_noise)
    key = jax.random.PRNGKey(args.seed)
    k_sig, k_run, k_noise = jax.random.split(key, 3)
    if args.signal == "random-steps":
        actions = excitation.random_steps(k_sig, args.steps, 1)
    elif args.signal == "chirp":
        actions = excitation.chirp(k_sig, args.steps, 1, dt=task.spec.dt)
    elif args.signal == "prbs":
        actions = excitation.prbs(k_sig, args.steps, 1)
    else:
        actions = jnp.zeros((args.steps, 1))
    xs, us = sysid.collect(task, k_run, actions)
    xs = physics.from_task_state(true, xs)
    if args.obs_noise > 0:
        xs = xs + args.obs_noise * jax.random.normal(k_noise, xs.shape)
    guess = true._replace(**{f: getattr(true, f) * args.guess_scale for f in free})
    step = physics.make_step(task.spec.dt, "rk4", args.substeps)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", sysid.SysIdWarning)  # printed in the table below
        res = sysid.identify(step, (xs, us), guess, free, horizon=args.horizon)
    print(f"{args.task}: {args.steps} steps of {args.signal} excitation, seed {args.seed}")
    print(sysid.format_table(res, true))
    summary = {"task": args.task, "signal": args.signal, "steps": args.steps,
               "names": list(res.names),
               "estimates": {n: float(getattr(res.params, n)) for n in res.names},
               "std_errors": dict(zip(res.names, map(float, res.std_errors), strict=True)),
               "true": {n: float(getattr(true, n)) for n in res.names},
               "warnings": list(res.warnings), "converged": bool(res.converged)}  # fmt: skip
    if args.out is not None:
        args.out.write_text(json.dumps(summary, indent=2) + "\n")
        print(f"  {args.out}")
    return summary


def _progress(quiet: bool):
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("episodes  return {task.fields[ret]}  model loss {task.fields[loss]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=Console(stderr=True),
        disable=quiet,
    )


def list_tasks() -> None:
    from mbrax import tasks

    print("built-in tasks (pure JAX):")
    for name in sorted(tasks.BUILTIN_TASKS):
        spec = tasks.make(name).spec
        print(f"  {name:26s} obs {spec.obs_dim}, action {spec.act_dim}, "
              f"{spec.episode_len} steps of {spec.dt} s")  # fmt: skip
    print("Gymnasium ids with a registered JAX reward (use as --task):")
    for env_id, entry in sorted(tasks.GYM_REWARDS.items()):
        print(f"  {env_id:26s} {'exact' if entry.exact else 'approximate'} reward")


USAGE = (
    "usage: mbrax train ALGO [--task TASK] [--seed N] [--episodes N] [--out DIR] ...\n"
    "       mbrax eval DIR [--episodes N] [--video]\n"
    "       mbrax diagnose DIR\n"
    "       mbrax sysid --task cartpole-swingup [--signal chirp] [--steps N]\n"
    "       mbrax export DIR --dataset-id ID;  mbrax fit-model --dataset ID --out DIR\n"
    "       mbrax tasks\n"
    "algorithms: " + ", ".join(ALGOS) + "; `mbrax train pets --help` lists every flag"
)


def _parse(cls, argv: list[str], prog: str):
    """tyro, with its parse errors turned into one line."""
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            return tyro.cli(cls, args=argv, prog=prog)
    except SystemExit as exc:
        if exc.code in (0, None):
            sys.stderr.write(err.getvalue())
            raise
        text = re.sub(r"\x1b\[[0-9;]*m", "", err.getvalue())
        lines = [ln.strip(" │╭╮╰╯─┃━") for ln in text.splitlines()]
        lines = [ln for ln in lines if ln and not ln.lower().startswith(("usage", "for full"))]
        msg = " ".join(" ".join(lines).split()) or "invalid arguments"
        raise UsageError(msg[:300]) from None


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        if not argv or argv[0] in ("-h", "--help"):
            print(USAGE)
            return 0 if argv else 2
        verb, rest = argv[0], argv[1:]
        if verb == "tasks":
            list_tasks()
            return 0
        if verb == "sysid":
            sysid_cmd(_parse(SysidArgs, rest, prog="mbrax sysid"))
            return 0
        if verb == "export":
            export_run(_parse(ExportArgs, rest, prog="mbrax export"))
            return 0
        if verb == "fit-model":
            fit_model_cmd(_parse(FitModelArgs, rest, prog="mbrax fit-model"))
            return 0
        if verb == "eval":
            eval_run(_parse(EvalArgs, rest, prog="mbrax eval"))
            return 0
        if verb == "diagnose":
            diagnose_run(_parse(DiagnoseArgs, rest, prog="mbrax diagnose"))
            return 0
        if verb == "train":
            if not rest or rest[0].startswith("-"):
                raise UsageError(f"train needs an algorithm: one of {', '.join(ALGOS)}")
            algo = rest[0]
            if algo not in ALGOS:
                raise UsageError(f"unknown algorithm '{algo}'; choose one of: {', '.join(ALGOS)}")
            if algo == "ilqr":
                train_ilqr(_parse(ILQRArgs, rest[1:], prog="mbrax train ilqr"))
                return 0
            args = _parse(TrainArgs, rest[1:], prog=f"mbrax train {algo}")
            train(algo, args)
            return 0
        raise UsageError(
            f"unknown command '{verb}'; choose train, eval, diagnose, export, fit-model or tasks"
        )
    except UsageError as err:
        print(f"mbrax: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("mbrax: interrupted; everything saved so far is kept", file=sys.stderr)
        return 130


def entrypoint() -> None:
    sys.exit(main())


if __name__ == "__main__":
    entrypoint()
