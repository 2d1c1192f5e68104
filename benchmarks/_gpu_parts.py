"""The measurements of ``gpu_speed.py``, one function per part; each returns one row (a dict).

Every part builds its program from another benchmark's setup (``mppi_rally.py``,
``planning_vs_mbrl.py``, ``world_model_speed.py``) or from the library (SAC), so the GPU figures
measure the same programs as the CPU ones. ``precision`` (a value of
``jax_default_matmul_precision``, None for JAX's default) applies while the program is traced;
``on_cpu`` runs it on the host CPU instead of the default device (the baseline in the same run).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.metadata
import subprocess

import jax
import jax.numpy as jnp

import mppi_rally
import planning_vs_mbrl
import world_model_speed
from _timing import Timed, matmul_precision, timed
from mbrax import tasks
from mbrax.data.buffer import buffer_add
from mbrax.models.ensemble import make_model
from mbrax.planners.mppi import mppi
from mbrax.policies.sac import SAC, SACConfig
from mbrax.types import Transition

__all__ = ["mppi_rally", "world_model_speed"]  # re-exported for the driver

MLP_FLOPS = 2 * (5 * 32 + 32 * 32 + 32 * 3)  # per trajectory step of the 2 x 32 tanh MLP
SAC_BUFFER = 100_000


def gpu_facts() -> dict:
    """The CUDA plugin's version and ``nvidia-smi``'s line for the first GPU, where present."""
    out = {}
    for dist in ("jax-cuda12-plugin", "jax-cuda13-plugin"):
        try:
            out["cuda_plugin"] = f"{dist} {importlib.metadata.version(dist)}"
            break
        except importlib.metadata.PackageNotFoundError:
            pass
    query = ["nvidia-smi", "--query-gpu=name,driver_version,memory.total",
             "--format=csv,noheader"]  # fmt: skip
    try:
        lines = subprocess.run(query, capture_output=True, text=True, timeout=30).stdout
        if lines.strip():
            out["nvidia_smi"] = lines.strip().splitlines()[0]
    except (OSError, subprocess.SubprocessError):
        pass
    return out


def _run(fn, args, *, reps, max_s, chain=None, precision=None, on_cpu=False) -> Timed:
    with contextlib.ExitStack() as stack:
        if precision is not None:
            stack.enter_context(jax.default_matmul_precision(precision))
        if on_cpu:
            cpu = jax.devices("cpu")[0]
            stack.enter_context(jax.default_device(cpu))
            args = jax.device_put(args, cpu)
        return timed(fn, args, reps=reps, max_s=max_s, chain=chain)


def _common(t: Timed, precision, on_cpu) -> dict:
    platform = "cpu" if on_cpu else jax.devices()[0].platform
    return dict(precision=matmul_precision(precision, platform), on_cpu=on_cpu,
                trace_s=t.trace_s, compile_s=t.compile_s, first_s=t.first_s,
                calls=len(t.calls_s), ms=1e3 * t.median_s)  # fmt: skip


# ----------------------------------------------------------------------------- MPPI


def random_rally_net() -> mppi_rally.Net:
    """The rally MLP (2 x 32 tanh) with its initial random weights, normalisers folded in."""
    model = make_model(mppi_rally.MODEL, 3, 2)
    return mppi_rally.fold_network(model.init(jax.random.key(0)))


def mppi_call(net, samples: int, horizon: int, *, quick: bool, precision=None, on_cpu=False):
    """One MPPI planning call from the rally start (the warm start carried from call to call):
    ms per call and trajectories per second."""
    planner = mppi(**{**mppi_rally._PLANNER_KW, "horizon": horizon, "population": samples})

    def plan(pstate, key, x0, net):
        key, k = jax.random.split(key)
        actions, pstate, _ = planner.plan(pstate, k, x0, mppi_rally.fast_objective(net, x0))
        return actions[0], pstate, key

    args = (planner.init(), jax.random.key(0), mppi_rally._start().x, net)
    t = _run(plan, args, reps=5 if quick else 20, max_s=5.0 if quick else 10.0,
             chain=lambda a, o: (o[1], o[2], a[2], a[3]), precision=precision,
             on_cpu=on_cpu)  # fmt: skip
    sec = t.median_s
    return dict(samples=samples, horizon=horizon, traj_per_s=samples / sec,
                mlp_gflops=samples * horizon * MLP_FLOPS / sec / 1e9,
                **_common(t, precision, on_cpu))  # fmt: skip


def mppi_episode(net, steps: int) -> dict:
    """The closed loop at the AutoRally size fused in one ``lax.scan`` (``mppi_rally``'s
    ``fast_episode``: plan, step the true task, plan, ...): wall time per control step."""
    keys = jax.random.split(jax.random.key(0), steps)
    args = (net, mppi_rally._start(), mppi_rally.PLANNER.init(), keys)
    t = timed(mppi_rally.fast_episode, args, reps=3, max_s=10.0)
    per_step = t.median_s / steps
    return dict(steps=steps, ms_per_step=1e3 * per_step, hz=1.0 / per_step,
                traj_per_s=mppi_rally.SAMPLES / per_step, trace_s=t.trace_s,
                compile_s=t.compile_s, calls=len(t.calls_s))  # fmt: skip


# ----------------------------------------------------------------------------- planning


def pets_plan(name: str, *, quick: bool, precision=None, on_cpu=False) -> dict:
    """One planning call of ``planning_vs_mbrl.configs()[name]`` (warm start carried)."""
    c = planning_vs_mbrl.configs()[name]
    act, params, state, obs = planning_vs_mbrl.mbrax_act(c)

    def fn(params, state, key, obs):
        key, k = jax.random.split(key)
        a, state = act(params, state, k, obs)
        return a, state, key

    reps = 3 if quick else 10
    t = _run(fn, (params, state, jax.random.PRNGKey(1), obs), reps=reps,
             max_s=10.0 if quick or on_cpu else 20.0, chain=lambda a, o: (a[0], o[1], o[2], a[3]),
             precision=precision, on_cpu=on_cpu)  # fmt: skip
    evals = c["population"] * c["particles"] * c["horizon"] * c["iterations"]
    return dict(config=name, model_evals_per_s=evals / t.median_s,
                **_common(t, precision, on_cpu))  # fmt: skip


# ----------------------------------------------------------------------------- SAC


def _random_transitions(key, n: int, obs_dim: int, act_dim: int) -> Transition:
    k1, k2, k3, k4 = jax.random.split(key, 4)
    return Transition(
        obs=jax.random.normal(k1, (n, obs_dim), jnp.float32),
        action=jax.random.uniform(k2, (n, act_dim), jnp.float32, -1.0, 1.0),
        reward=jax.random.normal(k3, (n,), jnp.float32),
        next_obs=jax.random.normal(k4, (n, obs_dim), jnp.float32),
        terminated=jnp.zeros((n,), bool),
        truncated=jnp.zeros((n,), bool),
        episode=jnp.zeros((n,), jnp.int32),
    )


def sac_updates(batch: int, *, quick: bool) -> dict:
    """``SAC.update_many``: ``n`` updates in one ``lax.scan``, minibatches of ``batch`` drawn
    from a buffer of random transitions of cartpole-swingup's sizes; networks 2 x 256 ReLU."""
    n = 100 if quick else 1000
    task = tasks.make("cartpole-swingup")
    spec = task.spec
    cfg = SACConfig(batch_size=batch, updates_per_step=float(n), buffer_capacity=SAC_BUFFER,
                    warmup_steps=0)  # fmt: skip
    sac = SAC(task, cfg)
    state = sac.init(jax.random.PRNGKey(0))
    data = _random_transitions(jax.random.PRNGKey(1), SAC_BUFFER, spec.obs_dim, spec.act_dim)
    state = state._replace(buffer=buffer_add(state.buffer, data))
    t = _run(sac._update_many, (state,), reps=3 if quick else 5, max_s=10.0,
             chain=lambda a, o: (o[0],))  # fmt: skip
    return dict(batch=batch, updates_per_call=n, hidden=list(cfg.hidden),
                obs_dim=spec.obs_dim, act_dim=spec.act_dim, updates_per_s=n / t.median_s,
                transitions_per_s=n * batch / t.median_s, **_common(t, None, False))  # fmt: skip


# ----------------------------------------------------------------------------- world model


def wm_updates(latent: str, replay, *, quick: bool) -> dict:
    """``world_model_speed.bench`` at its preset (batch 16 x 32, depth 16, GRU 200):
    updates per second after warm-up; its ``compile_s`` is the first update's wall time."""
    task, buf = replay
    ns = argparse.Namespace(seed=0, batch=16, length=32, warmup=1 if quick else 3,
                            updates=2 if quick else 60, windows=1 if quick else 3)  # fmt: skip
    r = world_model_speed.bench(latent, buf, task.spec.act_dim, ns)
    r.update(batch=ns.batch, length=ns.length, updates=ns.updates, windows=ns.windows,
             precision=matmul_precision(None))  # fmt: skip
    return r
