"""`mbrax train planet` and `mbrax train dreamer`: the agents on a latent world model, on a
built-in pure-JAX task, in a resumable run directory.

    mbrax train planet --task cartpole-swingup --obs pixels --steps 12000 --out DIR
    mbrax train dreamer --task cartpole-swingup --obs state --steps 20000 --out DIR
    mbrax train planet --resume DIR [--steps N]
    mbrax diagnose DIR          (the open-loop prediction of the last episode)

One iteration of the runner is one episode (:meth:`mbrax.algos.planet.PlaNet.iterate`,
:meth:`mbrax.algos.dreamer.Dreamer.iterate`: the updates, then one episode stored whole);
``--steps`` is the run's env (control) steps, a multiple of the task's episode length. The
checkpoint after each episode holds the agent's whole state (the world model, the behaviour,
the optimisers' states, the sequence replay, the key), so a resumed run continues with the
numbers an uninterrupted one gives; ``--resume DIR --steps N`` extends a finished run. Every
field of the agent's config is a flag (--action-repeat, --train-steps, --planner.population,
--horizon, ...); for PlaNet ``--horizon`` is ``--planner.horizon``.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Annotated, ClassVar

import tyro
from tyro.constructors import ConstructorRegistry

from mbrax.algos.dreamer_config import DreamerConfig
from mbrax.algos.planet_config import PlaNetConfig
from mbrax.cli.common import (
    UsageError,
    config_registry,
    open_run,
    run_stepped,
)
from mbrax.planners.config import PlannerConfig

DEFAULT_STEPS = 12_000


@dataclass(frozen=True)
class _RunArgs:
    """The run's own options, shared by the agents."""

    task: str = "cartpole-swingup"
    """built-in task (see `mbrax tasks`)"""
    obs: str = "pixels"
    """what the agent observes: pixels (64x64 frames), positions or state"""
    seed: int = 0
    """the run's random seed: the same seed gives the same run"""
    steps: int | None = None
    """env (control) steps in all (default 12000), a multiple of the task's episode length;
    with --resume, continue the run up to this many"""
    out: Path | None = None
    """run directory (default: runs/planet-<task>-<time>)"""
    resume: Path | None = None
    """continue the run saved in this directory (its own config is used; other flags but
    --steps and --quiet are ignored)"""
    quiet: bool = False
    """no progress bar"""


@dataclass(frozen=True)
class PlaNetArgs(_RunArgs):
    """Train with PlaNet: a recurrent state-space world model learned from the observations
    (frames, measurements or states), and CEM planning in its latent space on its learned
    reward."""

    planet: Annotated[PlaNetConfig, tyro.conf.arg(name="")] = field(default_factory=PlaNetConfig)

    registry: ClassVar[ConstructorRegistry]  # how tyro parses it (set below)


@dataclass(frozen=True)
class DreamerArgs(_RunArgs):
    """Train with Dreamer: a recurrent state-space world model learned from the observations,
    and an actor and a critic learned on trajectories imagined in its latent space."""

    dreamer: Annotated[DreamerConfig, tyro.conf.arg(name="")] = field(default_factory=DreamerConfig)

    registry: ClassVar[ConstructorRegistry]  # how tyro parses it (set below)


PlaNetArgs.registry = config_registry({PlaNetArgs: {}, PlaNetConfig: {"episodes": None},
                                       PlannerConfig: {"horizon": ("--horizon",)}})  # fmt: skip
DreamerArgs.registry = config_registry({DreamerArgs: {}, DreamerConfig: {"episodes": None}})
ARGS = {"planet": PlaNetArgs, "dreamer": DreamerArgs}


def _agent_class(algo: str):
    if algo == "planet":
        from mbrax.algos.planet import PlaNet

        return PlaNet
    from mbrax.algos.dreamer import Dreamer

    return Dreamer


RUN_OPTIONS = ("task", "obs", "seed", "steps")  # what config.json keeps of the run's options


def _make_task(name: str, obs: str):
    from mbrax import tasks

    if name not in tasks.BUILTIN_TASKS:
        names = ", ".join(sorted(tasks.BUILTIN_TASKS))
        raise UsageError(f"this agent runs on the built-in tasks: {names}; got '{name}'")
    try:
        return tasks.make(name, obs=obs)
    except ValueError as err:
        raise UsageError(str(err)) from None


def _algo(args) -> str:
    return "planet" if isinstance(args, PlaNetArgs) else "dreamer"


def _config(args, episode_len: int):
    """The run's env steps and its checked config (episodes from the steps)."""
    steps = DEFAULT_STEPS if args.steps is None else args.steps
    if steps <= 0 or steps % episode_len:
        raise UsageError(f"--steps must be a positive multiple of the episode length "
                         f"({episode_len} on {args.task}), got {steps}")  # fmt: skip
    episodes = steps // episode_len
    cfg = getattr(args, _algo(args))
    if cfg.seed_episodes >= episodes:
        raise UsageError(f"--steps {steps} leaves no learning episode after the "
                         f"{cfg.seed_episodes} seed episodes")  # fmt: skip
    try:
        return steps, dataclasses.replace(cfg, episodes=episodes)
    except ValueError as err:
        raise UsageError(str(err)) from None


def _stored_args(run_dir: Path, algo: str):
    from mbrax.cli.sac import stored_run_args
    from mbrax.cli.train import _from_json

    cls, cfg_cls = ARGS[algo], (PlaNetConfig if algo == "planet" else DreamerConfig)

    def build(stored):
        run = {k: stored["args"][k] for k in RUN_OPTIONS}
        return cls(**run, **{algo: _from_json(cfg_cls, stored[algo])}, out=run_dir)

    return stored_run_args(run_dir, algo, build)


def _identity(resolved: dict) -> dict:
    """What makes two runs the same run: the resolved config without its length."""
    out = json.loads(json.dumps(resolved))
    out["args"].pop("steps", None)
    out[out["algo"]].pop("episodes", None)
    return out


def train_latent(args) -> Path:
    """Run one PlaNet or Dreamer experiment (``PlaNetArgs`` or ``DreamerArgs``; or continue
    one with ``--resume``); returns the run directory."""
    from mbrax.runs.rundir import rewrite_metrics, to_jsonable
    from mbrax.runs.runner import RunRecorder

    algo = _algo(args)
    resume_dir, quiet, started_with = args.resume, args.quiet, None
    if resume_dir is not None:
        extend_to = args.steps
        args = _stored_args(resume_dir, algo)
        started_with = getattr(args, algo).episodes  # what its replay holds room for
        if extend_to is not None:
            args = dataclasses.replace(args, steps=extend_to)
    task = _make_task(args.task, args.obs)
    steps, cfg = _config(args, task.spec.episode_len)
    out = args.out or Path("runs") / f"{algo}-{args.task}-{datetime.now():%Y%m%d-%H%M%S}"
    try:
        agent = _agent_class(algo)(task, cfg, seed=args.seed)
    except (ValueError, TypeError) as err:
        raise UsageError(str(err)) from None
    run_args = {"task": args.task, "obs": args.obs, "seed": args.seed, "steps": steps}
    resolved = {"algo": algo, "task": args.task, "task_spec": to_jsonable(agent.spec._asdict()),
                "seed": args.seed, "args": run_args, algo: to_jsonable(cfg)}  # fmt: skip
    like = None
    if resume_dir is not None:  # the checkpoint's replay has the room of its own length
        like = agent.with_capacity(agent.state, started_with)

    def adopt(restored, header):
        if header["episode"] > cfg.episodes:
            raise UsageError(f"cannot resume {out} to {steps} env steps: it has "
                             f"{header['episode'] * task.spec.episode_len} already")  # fmt: skip
        return agent.with_capacity(restored, cfg.episodes)

    run_hash, restored, rows = open_run(out, resolved, _identity, resume_like=like, adopt=adopt,
                                        write_rows=rewrite_metrics)  # fmt: skip
    if restored is not None:
        agent.state = restored
    recorder = RunRecorder(out, run_hash, args.task, rows)
    done = int(agent.state.episode)
    agent.state = run_stepped(
        agent.iterate, agent.state, recorder, done=done, total=cfg.episodes, quiet=quiet,
        label=f"{algo} on {args.task} ({args.obs})", bar_total=steps,
        bar_done=done * task.spec.episode_len, loss_key="nelbo", loss_name="-ELBO", digits=3,
        title=f"{algo} ({args.obs}, action repeat {cfg.action_repeat}) on {args.task}, seed "
              f"{args.seed}")  # fmt: skip
    return out


def load_latent(run_dir: Path):
    """``(agent, state)``: the PlaNet or Dreamer of the run saved in ``run_dir`` and its
    newest checkpoint (``UsageError`` in one line when it has none that can be read)."""
    from mbrax.runs.checkpoint import CheckpointError, config_hash
    from mbrax.runs.runner import restore_state

    stored = json.loads((run_dir / "config.json").read_text())
    algo = stored.get("algo")
    args = _stored_args(run_dir, algo)
    agent = _agent_class(algo)(_make_task(args.task, args.obs), getattr(args, algo),
                               seed=args.seed)  # fmt: skip
    try:
        state, _ = restore_state(run_dir, config_hash(_identity(stored)), agent.state,
                                 warn=lambda m: None)  # fmt: skip
    except (CheckpointError, ValueError) as err:
        raise UsageError(f"cannot read {run_dir}: {err}") from None
    return agent, state


def diagnose_latent(run_dir: Path, horizon: int | None, context: int) -> dict:
    """``mbrax diagnose`` on a PlaNet or Dreamer run: the open-loop prediction of its last stored
    episode (:mod:`mbrax.runs.world_diagnose`), written into ``run_dir/diagnose``."""
    import numpy as np

    from mbrax.runs.world_diagnose import episode_steps, open_loop, write_open_loop

    agent, state = load_latent(run_dir)
    steps = state.buffer.steps
    size = int(state.buffer.size)
    ids = np.asarray(steps.episode[:size])
    idx = np.flatnonzero(ids == ids.max())
    ep = episode_steps(steps, idx)
    horizon = horizon or min(50, idx.size - context)
    if context < 1 or horizon < 1 or context + horizon > idx.size:
        raise UsageError(f"the last episode has {idx.size} steps: --context {context} and "
                         f"--horizon {horizon} do not fit in it")  # fmt: skip
    ol = open_loop(state.wm, ep.obs, ep.action, ep.reward, context, horizon)
    paths = write_open_loop(ol, run_dir / "diagnose", context=context)
    kind = "mean |pixel error|" if ol.real.ndim == 4 else "RMSE"
    marks = ", ".join(f"k={k}: {ol.error[k - 1]:.4f}" for k in (1, 5, 10, 20, 50) if k <= horizon)
    print(
        f"episode {int(ids.max()) + 1}: {context} steps filtered, {horizon} predicted open "
        f"loop; {kind}: {marks}"
    )
    for p in paths:
        print(f"  {p}")
    return json.loads(paths[-1].read_text())


def eval_latent(run_dir: Path, episodes: int, seed: int, video: bool) -> dict:
    """``mbrax eval`` on a PlaNet or Dreamer run: ``episodes`` episodes of the saved agent
    without exploration noise (PlaNet's planner without its noise, Dreamer's actor's mode),
    ``eval.json`` and, with ``video``, ``eval.gif`` of the first (its frames as the agent saw
    them, or the task's renderer on its true states)."""
    import jax
    import numpy as np

    from mbrax import tasks
    from mbrax.tasks.render import RENDERERS, render_episode

    agent, state = load_latent(run_dir)
    task_name = json.loads((run_dir / "config.json").read_text())["task"]
    if video and not agent.pixels and task_name not in RENDERERS:
        raise UsageError(f"no video renderer for '{task_name}' yet; run without --video")
    agent.state = state
    t0 = time.perf_counter()
    returns, first = [], None
    for i in range(episodes):
        ep = agent.evaluate_episode(jax.random.fold_in(jax.random.PRNGKey(seed), i), i)
        trs = ep.kept()
        returns.append(float(np.sum(trs.reward)))
        first = (ep, trs) if first is None else first
    returns = np.array(returns)
    summary = {"episodes": episodes, "seed": seed, "returns": returns.tolist(),
               "mean": float(returns.mean()), "std": float(returns.std()),
               "wall_s": time.perf_counter() - t0}  # fmt: skip
    print(f"{task_name}: return {returns.mean():.1f} +- {returns.std():.1f} over {episodes} "
          f"episodes (min {returns.min():.1f}, max {returns.max():.1f})")  # fmt: skip
    (run_dir / "eval.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"  {run_dir / 'eval.json'}")
    if video:
        import imageio.v2 as imageio

        ep, trs = first
        if agent.pixels:  # the frames the agent saw
            frames = np.asarray(trs.obs)
        else:  # the renderer on the true states (the agent may have seen positions only)
            observe = jax.vmap(tasks.make(task_name).observe)
            frames = np.asarray(render_episode(task_name, observe(ep.x[: trs.obs.shape[0]])))
        path = run_dir / "eval.gif"
        imageio.mimsave(path, list(frames), duration=1e3 * agent.spec.dt, loop=0)
        print(f"  {path}")
    return summary


__all__ = ["DreamerArgs", "PlaNetArgs", "diagnose_latent", "eval_latent", "load_latent",
           "train_latent"]  # fmt: skip
