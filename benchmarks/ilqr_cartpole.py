"""Receding-horizon iLQR (``ilqr_mpc``) swinging up the cart-pole with the true dynamics.

    .venv/bin/python benchmarks/ilqr_cartpole.py [--seeds 0 1 2] [--horizon 40] [--iterations 5]
                                                 [--cost quad|cos|reward] [--write]

Each episode starts from ``task.reset`` (hanging down, small noise) and runs 200 steps of
``task.step`` (noise-free by default), the controller solving from the true state with the true
``task.dynamics`` and the previous plan shifted as warm start; the return is the task's reward
summed. Target: at least 90% of the oracle sampling planner's return (PETS's CEM on the true
dynamics, ~180; read from benchmarks/out/oracle_seed*.json when present).

Costs (``--cost``), on the state [p, v, theta, omega] (theta = pi upright):

* ``quad`` (default): ``wp p^2 + wth (theta - pi)^2 + wv (v^2 + omega^2) + r a^2``, not wrapped
  (the pole swings up through theta = pi, never a full turn);
* ``cos``: the same with ``2 (1 + cos theta)`` in place of ``(theta - pi)^2`` (periodic);
* ``reward``: ``-task.reward`` (saturating: its gradient vanishes far from upright).

The final cost is ``final_weight`` times the stage cost at zero action. Timing: ``ms/step
(scan)`` is the wall time of the whole jitted episode (``lax.scan``) divided by its steps;
``ms/step (call)`` is the median latency of one jitted ``mpc.step`` called from Python, as a
real-time controller would. ``--write`` also saves benchmarks/results/ilqr_cartpole.json.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from _report import ROOT, machine, write_results
from mbrax import tasks
from mbrax.planners import ilqr_mpc


def make_cost(kind: str, task, *, wp: float, wth: float, wv: float, r: float):
    if kind == "quad":
        angle = lambda th: (th - jnp.pi) ** 2
    elif kind == "cos":
        angle = lambda th: 2.0 * (1.0 + jnp.cos(th))
    elif kind == "reward":
        return lambda x, u: -task.reward(task.observe(x), u, task.observe(x)) + r * u[0] ** 2
    else:
        raise ValueError(f"unknown cost {kind!r}")
    return lambda x, u: (
        wp * x[0] ** 2 + wth * angle(x[2]) + wv * (x[1] ** 2 + x[3] ** 2) + r * u[0] ** 2
    )


def oracle_return() -> float:
    rows = []
    for path in sorted((ROOT / "benchmarks" / "out").glob("oracle_seed*.json")):
        rows += [r["return"] for r in json.loads(path.read_text())]
    return float(np.mean(rows)) if rows else 180.0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--horizon", type=int, default=40)
    ap.add_argument("--iterations", type=int, default=5)
    ap.add_argument("--cost", choices=["quad", "cos", "reward"], default="quad")
    ap.add_argument("--wp", type=float, default=0.5)
    ap.add_argument("--wth", type=float, default=1.0)
    ap.add_argument("--wv", type=float, default=0.05)
    ap.add_argument("--r", type=float, default=0.01)
    ap.add_argument("--final-weight", type=float, default=10.0)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()

    task = tasks.make("cartpole-swingup")
    cost = make_cost(args.cost, task, wp=args.wp, wth=args.wth, wv=args.wv, r=args.r)
    final = lambda x: args.final_weight * cost(x, jnp.zeros(1))
    mpc = ilqr_mpc(dynamics=task.dynamics, cost=cost, final_cost=final, horizon=args.horizon,
                   act_dim=1, state_dim=4, low=task.spec.act_low, high=task.spec.act_high,
                   iterations=args.iterations)  # fmt: skip

    @jax.jit
    def episode(key):
        ts, _ = task.reset(key)

        def body(carry, _):
            ts, ms = carry
            u, ms, info = mpc.step(ms, ts.x)
            ts, _, r, _ = task.step(ts, u)
            return (ts, ms), (r, ts.x, info.iterations)

        _, (rs, xs, its) = jax.lax.scan(body, (ts, mpc.init()), None, length=args.steps)
        return jnp.sum(rs), xs, its

    t0 = time.perf_counter()
    jax.block_until_ready(episode(jax.random.key(args.seeds[0])))
    compile_s = time.perf_counter() - t0

    rows = []
    for seed in args.seeds:
        key = jax.random.key(seed)
        walls = []
        for _ in range(3):
            t0 = time.perf_counter()
            ret, xs, its = jax.block_until_ready(episode(key))
            walls.append(time.perf_counter() - t0)
        err = np.abs(np.angle(np.exp(1j * (np.asarray(xs[:, 2], np.float64) - np.pi))))
        up = np.flatnonzero(err < 0.2)  # |theta - pi| < 0.2, wrapped
        rows.append({"seed": seed, "return": float(ret),
                     "ms_per_step_scan": 1e3 * float(np.median(walls)) / args.steps,
                     "first_upright_step": int(up[0]) + 1 if up.size else None,
                     "upright_at_end": bool(err[-1] < 0.05),
                     "mean_iterations": float(np.mean(its))})  # fmt: skip
        print(f"seed {seed}: return {rows[-1]['return']:.1f}, upright (|theta - pi| < 0.2) from "
              f"step {rows[-1]['first_upright_step']}, "
              f"{rows[-1]['ms_per_step_scan']:.2f} ms/step (scan)", flush=True)  # fmt: skip

    # Latency of one jitted control step called from Python (one episode, seed 0).
    step = jax.jit(mpc.step)
    ts, _ = task.reset(jax.random.key(args.seeds[0]))
    ms = mpc.init()
    jax.block_until_ready(step(ms, ts.x))
    lat = []
    for _ in range(args.steps):
        t0 = time.perf_counter()
        u, ms, _ = jax.block_until_ready(step(ms, ts.x))
        lat.append(time.perf_counter() - t0)
        ts, _, _, _ = task.step(ts, u)
    call_ms = 1e3 * float(np.median(lat))
    call_p95_ms = 1e3 * float(np.percentile(lat, 95))

    returns = np.array([r["return"] for r in rows])
    oracle = oracle_return()
    scan_ms = float(np.median([r["ms_per_step_scan"] for r in rows]))
    print(f"\nilqr_mpc (H={args.horizon}, {args.iterations} iterations/step, cost {args.cost}): "
          f"return {returns.mean():.1f} (min {returns.min():.1f}) = "
          f"{100 * returns.mean() / oracle:.0f}% of the oracle's {oracle:.1f} (target 90%); "
          f"{scan_ms:.2f} ms/step (scan), {call_ms:.2f} ms/step (call; p95 {call_p95_ms:.2f}), "
          f"compile {compile_s:.1f} s. {machine()}")  # fmt: skip
    if args.write:
        figures = [
            {"name": "ilqr_mpc_return", "value": float(returns.mean()), "unit": "return"},
            {"name": "ilqr_mpc_over_oracle", "value": float(returns.mean() / oracle),
             "unit": "ratio", "target": {"min": 0.9}},
            {"name": "ilqr_mpc_ms_per_step_scan", "value": scan_ms, "unit": "ms"},
            {"name": "ilqr_mpc_ms_per_step_call", "value": call_ms, "unit": "ms"},
            {"name": "ilqr_mpc_ms_per_step_call_p95", "value": call_p95_ms, "unit": "ms"},
        ]  # fmt: skip
        path = write_results("ilqr_cartpole", figures, {"config": vars(args), "episodes": rows,
                                                        "oracle": oracle})  # fmt: skip
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
