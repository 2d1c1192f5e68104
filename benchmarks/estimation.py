"""State estimation on cart-pole from positions only: EKF, UKF and particle filter.

    .venv/bin/python benchmarks/estimation.py [--runs 50] [--noise 0.01] [--particles 1000]

cartpole-swingup observed as `--obs positions` (the cart position and the pole angle, read in
[-pi, pi), measurement noise std 0.01) with process noise std 0.01 (per sqrt(s), on every state
component: what the filters assume too, through the task's own physics). The cart is driven at
the pole's natural frequency with a random part, so the pole swings up and turns through +-pi.
Per filter over ``--runs`` Monte-Carlo episodes of 200 steps: the RMSE of each state component
against the true state (the angle's error wrapped), and the consistency: the normalised
estimation error squared (NEES, e^T P^-1 e, 4 degrees of freedom) averaged over the runs at
each step, against the chi-square 95% interval of that average.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats

from _report import machine, update_section, write_results
from mbrax import acting, tasks
from mbrax.estimation import make_estimator, wrap
from mbrax.estimation.acting import estimating_actor, task_system

DIMS = ["p", "v", "theta", "omega"]
OMEGA_N = float(np.sqrt(3 * 9.82 / (2 * 0.6)))  # the pole's small-swing frequency (rad/s)


def drive(dt: float) -> acting.Actor:
    """Resonant forcing plus uniform noise (open loop: what is estimated does not matter)."""

    def act(t, key, obs, task_state):
        u = 0.6 * jnp.sin(OMEGA_N * dt * t) + 0.4 * jax.random.uniform(key, (1,), minval=-1)
        return jnp.clip(u, -1.0, 1.0), t + 1, ()

    return acting.actor(act, lambda key, obs: jnp.zeros((), jnp.int32))


def run(kind: str, task, runs: int, particles: int, seed: int) -> dict:
    system = task_system(task)
    est = make_estimator(kind, system, state_dim=4, particles=particles)
    actor = estimating_actor(drive(task.spec.dt), est, task)
    keys = jax.random.split(jax.random.PRNGKey(seed), runs)
    go = jax.jit(jax.vmap(lambda k: acting.episode(task, actor, k)))
    jax.block_until_ready(go(keys))  # compile
    t0 = time.perf_counter()
    ep = jax.block_until_ready(go(keys))
    wall = time.perf_counter() - t0
    _, e = ep.extras
    x = ep.x[:, :-1]  # the state each estimate is of (after the measurement at that step)
    err = e.mean - x
    err = err.at[..., 2].set(wrap(err[..., 2]))
    nees = jnp.einsum("rti,rti->rt", err, jnp.linalg.solve(e.cov, err[..., None])[..., 0])
    avg = np.asarray(jnp.mean(nees, axis=0))  # [T]
    lo, hi = (stats.chi2.ppf(q, 4 * runs) / runs for q in (0.025, 0.975))
    turned = float(np.mean(np.max(np.abs(np.asarray(x[..., 2])), axis=1) > np.pi))
    return {
        "rmse": np.sqrt(np.mean(np.asarray(err) ** 2, axis=(0, 1))).tolist(),
        "nees_mean": float(np.mean(avg)),
        "nees_within": float(np.mean((avg >= lo) & (avg <= hi))),
        "bounds": [float(lo), float(hi)],
        "ok": float(np.mean(np.asarray(e.ok[:, -1]))),
        "turned": turned,
        "us_per_step": 1e6 * wall / (runs * task.spec.episode_len),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--noise", type=float, default=0.01)
    ap.add_argument("--process-noise", type=float, default=0.01)
    ap.add_argument("--particles", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    task = tasks.make("cartpole-swingup", obs="positions", obs_noise=args.noise,
                      process_noise=args.process_noise)  # fmt: skip
    results = {}
    for kind in ("ekf", "ukf", "pf"):
        results[kind] = run(kind, task, args.runs, args.particles, args.seed)
        print(kind, results[kind], flush=True)
    figures = []
    for kind, r in results.items():
        figures += [{"name": f"rmse_theta_{kind}", "value": r["rmse"][2], "unit": "rad"},
                    {"name": f"nees_{kind}", "value": r["nees_mean"], "unit": "NEES",
                     "target": {"max": r["bounds"][1]}}]  # fmt: skip
    write_results("estimation", figures, {"per_filter": results, "args": vars(args)})
    lo, hi = results["ekf"]["bounds"]
    cmd = (f".venv/bin/python benchmarks/estimation.py --runs {args.runs} --noise {args.noise} "
           f"--particles {args.particles}")  # fmt: skip
    lines = [
        "## State estimation: cart-pole from positions only (EKF, UKF, particle filter)",
        "",
        f"Machine: {machine()}. Date: {time.strftime('%Y-%m-%d')}. Command: `{cmd}`. "
        f"cartpole-swingup with `--obs positions` (cart position and pole angle, noise std "
        f"{args.noise}), process noise {args.process_noise}; the filters run on the task's own "
        f"physics with the true noise levels, the prior the reset's. The cart is driven at the "
        f"pole's natural frequency plus noise; {args.runs} Monte-Carlo episodes of "
        f"{task.spec.episode_len} steps; the PF has {args.particles} particles. NEES: "
        f"e^T P^-1 e (4 dof) averaged over the runs per step; its chi-square 95% interval for "
        f"{args.runs} runs is [{lo:.2f}, {hi:.2f}].",
        "",
        "| filter | " + " | ".join(f"RMSE {d}" for d in DIMS) + " | mean NEES | steps with "
        "NEES in the 95% interval | finite beliefs | us per step (batched) |",
        "|---|" + "---|" * (len(DIMS) + 4),
    ]
    for kind, r in results.items():
        lines.append(f"| {kind} | " + " | ".join(f"{v:.4f}" for v in r["rmse"])
                     + f" | {r['nees_mean']:.2f} | {100 * r['nees_within']:.0f}% | "
                     f"{100 * r['ok']:.0f}% | {r['us_per_step']:.1f} |")  # fmt: skip
    turned = results["ekf"]["turned"]
    lines += ["", f"Units: m, m/s, rad, rad/s (the angle's error wrapped). In "
              f"{100 * turned:.0f}% of the runs the pole turned past +-pi."]  # fmt: skip
    update_section("estimation", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
