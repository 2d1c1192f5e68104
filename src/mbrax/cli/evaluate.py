"""`mbrax eval` and `mbrax diagnose`: look at a finished run without changing it."""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import tyro

from mbrax.cli.common import UsageError
from mbrax.cli.train import _make_task, _pets_config, _stored_args
from mbrax.exploration import ExplorationConfig


@dataclass(frozen=True)
class DiagnoseArgs:
    """Diagnose a run's final model on the trajectory collected after its last fit (a
    world-model run: its open-loop predictions of the last episode, frames or states)."""

    run_dir: tyro.conf.Positional[Path]
    horizon: int | None = None
    """longest k for the k-step error (default: the run's planning horizon)"""
    recalibrate: Literal["isotonic", "temperature", "none"] = "isotonic"
    """also show the calibration after a recalibration: the model's own if it has one, else
    one of this kind fitted here on the episode before the held-out one"""
    context: int = 5
    """world-model runs (planet, dreamer): observations filtered before the open-loop prediction"""


def _load_model(run_dir: Path):
    from mbrax.runs.rundir import load_model

    try:
        return load_model(run_dir)
    except ValueError as err:
        raise UsageError(str(err)) from None


def _algo_of(config_path: Path) -> str | None:
    """The algorithm a run's config.json names (None without one; a broken one is a
    ``UsageError``)."""
    if not config_path.exists():
        return None
    try:
        return json.loads(config_path.read_text()).get("algo")
    except (ValueError, AttributeError) as err:
        raise UsageError(f"{config_path} is not an mbrax run config ({err})") from None


def diagnose_run(args: DiagnoseArgs) -> dict:
    from mbrax.data.buffer import load_buffer
    from mbrax.runs.diagnose import (
        CAL_K,
        diagnose,
        plot_diagnosis,
        split_episodes,
        write_summary,  # fmt: skip
    )

    run_dir = args.run_dir
    config_path = run_dir / "config.json"
    world = ("planet", "dreamer")
    if _algo_of(config_path) in world:
        from mbrax.cli.latent import diagnose_latent

        return diagnose_latent(run_dir, args.horizon, args.context)
    for name in ("config.json", "model.json", "model.npz", "buffer.npz"):
        if not (run_dir / name).exists():
            raise UsageError(
                f"{run_dir} is not a finished run with a learned model ({name} missing)"
            )
    config = json.loads((run_dir / "config.json").read_text())
    horizon = args.horizon or config["pets"]["planner"]["horizon"]
    if horizon <= 0:
        raise UsageError(f"horizon must be positive, got {horizon}")
    model, params, elites = _load_model(run_dir)
    buf = load_buffer(run_dir / "buffer.npz")
    size = int(buf.size)
    last = int(np.max(np.asarray(buf.data.episode[:size])))
    # the final model was fitted before the last episode, which it then controlled: that
    # episode is the data collected after the last fit
    held = split_episodes(buf.data, size, [last])
    recalibrated, source = _recalibrated(model, params, elites, buf, last, args.recalibrate)
    d = diagnose(model, params, elites, held, horizon, recalibrated=recalibrated)
    paths = plot_diagnosis(d, run_dir)
    summary = write_summary(run_dir, d, {"held_out_episodes": [last + 1], "horizon": horizon,
                                         "recalibration": source})  # fmt: skip
    print(f"held-out episode {last + 1} ({d.true_next.shape[0]} transitions)")
    ks = [1, 5, 10, horizon]
    print(
        "k-step RMSE / state std: "
        + ", ".join(
            f"k={k}: {d.k_step_rmse[k - 1]:.4f}" for k in sorted(set(ks)) if k <= len(d.k_step_rmse)
        )
    )
    ece_line = lambda e: ", ".join(f"{v:.3f}" for v in e) + f" (mean {np.mean(e):.3f})"
    print("expected calibration error per dim, one step: " + ece_line(d.ece))
    if d.ece_after is not None:
        print(f"  recalibrated ({source}): " + ece_line(d.ece_after))
        if d.ece_k is not None:
            print(f"  {CAL_K} steps, sampled: {ece_line(d.ece_k)}; recalibrated: "
                  f"{ece_line(d.ece_k_after)}")  # fmt: skip
    print(f"disagreement vs error (Spearman): {d.disagreement_error_corr:.2f}")
    for p in [*paths, summary]:
        print(f"  {p}")
    return d.summary()


def _recalibrated(model, params, elites, buf, last: int, mode: str):
    """The recalibrated (model, params) diagnose reports beside the raw ones, and where the
    recalibration comes from (None, None without one)."""
    from mbrax.data.buffer import episode_transitions
    from mbrax.models.ensemble import fit_recalibration, with_calibration

    if getattr(params, "cal", None) is not None:
        return (model, params), f"the model's own ({model.config.recalibrate})"
    if mode == "none" or last < 1:
        return None, None
    cal = fit_recalibration(model, params, elites, episode_transitions(buf, last - 1), mode)
    return with_calibration(model, params, cal, mode), f"{mode}, fitted on episode {last}"


@dataclass(frozen=True)
class EvalArgs:
    """Run a saved run's controller (its final model and planner, or a world-model agent)
    without learning."""

    run_dir: tyro.conf.Positional[Path]
    episodes: int = 5
    seed: int = 1000
    video: bool = False
    """write the first episode as eval.gif (built-in tasks: the pure-JAX renderer; Gymnasium
    envs: their rgb_array renderer, where an OpenGL backend exists)"""


def eval_run(args: EvalArgs) -> dict:
    from mbrax import tasks
    from mbrax.algos.pets import PETS

    if args.episodes <= 0:
        raise UsageError(f"episodes must be positive, got {args.episodes}")
    config_path = args.run_dir / "config.json"
    world = ("planet", "dreamer")
    if _algo_of(config_path) in world:
        from mbrax.cli.latent import eval_latent

        return eval_latent(args.run_dir, args.episodes, args.seed, args.video)
    stored = _stored_args(args.run_dir, "evaluate")
    # the saved controller as it exploits: without the exploration bonus it was trained with
    cfg = dataclasses.replace(_pets_config(stored), exploration=ExplorationConfig())
    if args.video and stored.task in tasks.BUILTIN_TASKS:
        from mbrax.tasks.render import RENDERERS

        if stored.task not in RENDERERS:
            raise UsageError(f"no video renderer for '{stored.task}' yet; run without --video")
    if args.video and stored.task not in tasks.BUILTIN_TASKS:
        try:
            task = tasks.make_gym_task(stored.task, render_mode="rgb_array")
        except ValueError as err:
            raise UsageError(str(err)) from None
    else:
        task = _make_task(stored)
    pets = PETS(task, cfg, seed=args.seed)
    if cfg.model == "ensemble":
        if not (args.run_dir / "model.npz").exists():
            raise UsageError(f"{args.run_dir} has no saved model (model.npz missing)")
        model, params, elites = _load_model(args.run_dir)
        if model.config != pets.model.config:
            raise UsageError(f"the saved model in {args.run_dir} does not match its config")
        pets.set_model(params, elites)
    if args.video and pets.is_jax is False:
        pets.frames = []
    t0 = time.perf_counter()
    try:
        results = pets.evaluate(args.episodes)
    except Exception as err:  # a renderer without an OpenGL backend fails here
        if pets.frames is not None:
            msg = str(err).splitlines()[0] if str(err) else type(err).__name__
            if "gl" in msg.lower() or "mujoco" in msg.lower():
                msg += " (MuJoCo's renderer needs an OpenGL backend: MUJOCO_GL=egl or osmesa)"
            raise UsageError(f"cannot render {stored.task}: {msg}") from None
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
        # imageio hands GIF durations to Pillow in milliseconds, one per frame
        imageio.mimsave(path, list(frames[::2]), duration=2e3 * task.spec.dt, loop=0)
        print(f"  {path}")
    return summary
