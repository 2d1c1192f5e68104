"""The run directory: resolved config, metrics, learning curve, saved model and data.

Layout of ``DIR``:

    config.json          everything the run was started with, resolved (defaults included)
    metrics.csv          one row per real episode, appended and flushed as the run goes
    learning_curve.png   return per episode
    model.npz            final model params (normalisers included) and the elite members
    model.json           what is needed to rebuild the model functions around model.npz
    buffer.npz           every real transition

Files are written atomically (a temporary file, fsync, rename), so a crash never leaves a
half-written file behind.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mbrax.data.files import save_npz, write_atomic
from mbrax.models.ensemble import DynamicsModel, EnsembleParams, ModelConfig, make_model
from mbrax.runs.checkpoint import CheckpointError, restore_tree, tree_arrays, tree_layout

METRIC_FIELDS = (
    "episode",
    "env_steps",
    "return",
    "model_holdout_loss",
    "plan_ms",
    "wall_s",
    "fit_s",
    "fit_epochs",
)
# with a safety filter (safe-control-gym metrics per episode), after the fields above
SAFETY_METRIC_FIELDS = ("violations", "failed", "min_h", "filter_active", "infeasible")
# PILCO's trials (rows with a predicted cost): its real and predicted cost and the search
PILCO_METRIC_FIELDS = ("experience_s", "cost", "predicted_cost", "eval_return", "gp_points",
                       "policy_s", "policy_steps")  # fmt: skip


def _metric_fields(row: dict) -> tuple[str, ...]:
    """The columns of a row: the common ones first, then the safety and PILCO groups when the
    row has them, then every other number it reports, in its order."""
    known = (
        METRIC_FIELDS
        + (SAFETY_METRIC_FIELDS if "violations" in row else ())
        + (PILCO_METRIC_FIELDS if "predicted_cost" in row else ())
    )
    extra = tuple(k for k, v in row.items() if k not in known and _is_number(v))
    return known + extra


def _is_number(v) -> bool:
    return isinstance(v, bool | int | float | np.integer | np.floating | np.bool_)


def _cell(v):
    """A bool as 0/1 (read_metrics reads every cell as a number)."""
    return int(v) if isinstance(v, bool | np.bool_) else v


class RunDirError(ValueError):
    """The output directory cannot take this run."""


def to_jsonable(obj):
    if dataclasses.is_dataclass(obj):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {k: to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _atomic_write(path: Path, data: bytes) -> None:
    write_atomic(path, lambda f: f.write(data))


def prepare_run_dir(out: Path, config: dict) -> None:
    """Create ``out`` and write ``config.json``, refusing a directory that holds a run.

    Nothing already on disk is touched when the directory is refused.
    """
    cfg_path = out / "config.json"
    if cfg_path.exists():
        try:
            old = json.loads(cfg_path.read_text())
        except (OSError, json.JSONDecodeError):
            old = None
        what = "this run already" if old == config else "a different run"
        raise RunDirError(f"output directory {out} already holds {what}; choose another --out")
    if out.exists() and not out.is_dir():
        raise RunDirError(f"output path {out} exists and is not a directory")
    if out.exists() and any(p.name in ("metrics.csv", "model.npz") for p in out.iterdir()):
        raise RunDirError(f"output directory {out} already holds run files; choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    rewrite_config(out, config)


def rewrite_config(out: Path, config: dict) -> None:
    """Write ``config.json`` atomically (a new run, or a resumed run extended to more
    episodes)."""
    text = json.dumps(config, indent=2, sort_keys=True) + "\n"
    _atomic_write(out / "config.json", text.encode())


def append_metrics(out: Path, row: dict) -> None:
    """Append ``row`` to ``metrics.csv``, every number it reports a column; a row with a column
    the file lacks rewrites the file (atomically) with the column added."""
    path = out / "metrics.csv"
    fields = _metric_fields(row)
    if path.exists():
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            header = tuple(reader.fieldnames or ())
            new_cols = tuple(k for k in fields if k not in header)
            old_rows = list(reader) if new_cols else []
        if new_cols:
            _write_rows(out, header + new_cols, [*old_rows, row])
            return
        fields = header
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        if f.tell() == 0:
            w.writeheader()
        w.writerow({k: _cell(row.get(k, "")) for k in fields})
        f.flush()
        os.fsync(f.fileno())


def _write_rows(out: Path, fields: tuple[str, ...], rows: list[dict]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, extrasaction="ignore", lineterminator="\r\n")
    w.writeheader()
    for row in rows:
        w.writerow({k: _cell(row.get(k, "")) for k in fields})
    _atomic_write(out / "metrics.csv", buf.getvalue().encode())


def rewrite_metrics(out: Path, rows: list[dict]) -> None:
    """Replace ``metrics.csv`` atomically with exactly ``rows``."""
    fields = list(METRIC_FIELDS if not rows else ())
    for row in rows:
        fields += [k for k in _metric_fields(row) if k not in fields]
    _write_rows(out, tuple(fields), rows)


def read_metrics(out: Path) -> list[dict]:
    with open(Path(out) / "metrics.csv", newline="") as f:
        return [{k: float(v) if v not in ("", None) else float("nan") for k, v in r.items()}
                for r in csv.DictReader(f)]  # fmt: skip


def plot_learning_curve(out: Path, title: str, reference: float | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_metrics(out)
    ep = [r["episode"] for r in rows]
    ret = [r["return"] for r in rows]
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=120)
    ax.plot(ep, ret, "o-", label="return")
    if reference is not None:
        ax.axhline(reference, color="gray", ls="--", label="reference")
    ax.set_xlabel("episode")
    ax.set_ylabel("return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    path = write_atomic(out / "learning_curve.png", lambda f: fig.savefig(f, format="png"))
    plt.close(fig)
    return path


def save_model(out: Path, model: DynamicsModel, params: EnsembleParams, elites: np.ndarray) -> Path:
    """Write ``model.npz`` (each params leaf under its key path, and the elites) and
    ``model.json`` (the config, sizes and the leaves' layout)."""
    arrays = tree_arrays(params)
    meta = {"config": to_jsonable(model.config), "obs_dim": model.obs_dim,
            "act_dim": model.act_dim, "layout": tree_layout(arrays)}  # fmt: skip
    save_npz(out / "model.npz", {**arrays, "elites": np.asarray(elites)})
    _atomic_write(out / "model.json", (json.dumps(meta, indent=2) + "\n").encode())
    return out / "model.npz"


def load_model_meta(run_dir: str | Path) -> tuple[ModelConfig, dict]:
    """The saved model's config and the rest of ``model.json`` (sizes, leaf count)."""
    run_dir = Path(run_dir)
    if not (run_dir / "model.json").exists():
        raise FileNotFoundError(f"no saved model in {run_dir} (model.json missing)")
    meta = json.loads((run_dir / "model.json").read_text())
    c = meta["config"]
    return ModelConfig(**{**c, "hidden": tuple(c["hidden"])}), meta


def load_model(run_dir: str | Path) -> tuple[DynamicsModel, EnsembleParams, np.ndarray]:
    """Load a saved model: ``(model, params, elites)``; ``model.predict`` works on members of
    ``params`` (see :func:`mbrax.models.member`)."""
    run_dir = Path(run_dir)
    config, meta = load_model_meta(run_dir)
    model = make_model(config, meta["obs_dim"], meta["act_dim"])
    template = jax.eval_shape(model.init, jax.random.PRNGKey(0))
    with np.load(run_dir / "model.npz") as z:
        arrays = {k: z[k] for k in z.files}
    elites = np.asarray(arrays.pop("elites"))
    if "layout" not in meta:
        raise ValueError(f"the model in {run_dir} was saved by an older mbrax (leaves by order, "
                         "not by key path); fit it again with this version")  # fmt: skip
    try:
        params = restore_tree(template, arrays, meta["layout"])
    except CheckpointError as err:
        raise ValueError(f"the model in {run_dir} does not match its config: {err}") from None
    return model, jax.tree.map(jnp.asarray, params), elites
