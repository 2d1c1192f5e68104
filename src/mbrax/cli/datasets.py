"""`mbrax export` and `mbrax fit-model`: runs to Minari datasets and models fitted offline."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import tyro

from mbrax.algos.pets import DEFAULT_ENSEMBLE, DEFAULT_FITTING, PETSConfig
from mbrax.cli.common import UsageError
from mbrax.cli.train import TrainArgs, _pets_config, _stored_args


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
    pets_cfg = PETSConfig(particles=args.members, ensemble=model_cfg, fitting=fit_cfg)
    train_args = TrainArgs(task=task, seed=args.seed, pets=pets_cfg)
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
