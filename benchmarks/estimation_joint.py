"""Joint state and parameter estimation online against batch identification, from positions only.

    .venv/bin/python benchmarks/estimation_joint.py [--steps 300] [--runs 5]

cartpole-swingup observed as `--obs positions` (cart position and pole angle, noise std 0.01),
driven by random steps (the excitation iLQR-MPC identifies from). The EKF and the UKF on the
state augmented with the log of the four free parameters (cart mass, pole mass, pole length,
cart friction; `estimation.joint`), the guess 1.4 times the truth with a prior log-std 0.5, run
online; `sysid.identify` fits the same measurements in batch, output error over windows of 20
steps with their initial states free (velocities started from central differences of the
measurements, residuals on the measured position and angle only), from the same guess, on the
first t steps. Figures: the largest relative parameter error over the four, against t, the
median over `--runs` excitation runs.
"""

from __future__ import annotations

import argparse
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from _report import machine, update_section, write_results
from mbrax import acting, sysid, tasks
from mbrax.data import excitation
from mbrax.estimation import make_estimator
from mbrax.estimation.joint import joint_prior, joint_system, parameters
from mbrax.models import physics
from mbrax.models.physics_model import task_params

NOISE = 0.01
GUESS = 1.4


def measured_run(task, steps: int, seed: int):
    acts = jnp.clip(excitation.random_steps(jax.random.PRNGKey(seed), steps, 1), -1, 1)
    ep = acting.episode(task, acting.sequence_actor(acts), jax.random.PRNGKey(1000 + seed),
                        length=steps)  # fmt: skip
    ys = jnp.concatenate([ep.transitions.obs[:1], ep.transitions.next_obs])
    return ys, ep.transitions.action


def online(kind, js, m0, P0, ys, us):
    est = make_estimator(kind, js.system, state_dim=len(m0))

    def run(ys, us):
        b = est.correct(est.init(None, m0, P0), ys[0], None)

        def f(b, yu):
            b = est.update(b, yu[0], yu[1], None)
            return b, (b.mean, b.ok)

        return jax.lax.scan(f, b, (ys[1:], us))[1]

    ms, ok = jax.jit(run)(ys, us)
    return np.asarray(parameters(js, ms)), bool(ok[-1])


def batch(task, true, guess, free, ys, us, t: int, horizon: int = 20):
    """Output-error identification on the first t steps of the measurements."""
    y = np.asarray(ys[: t + 1], np.float64)
    p, th = y[:, 0], np.unwrap(y[:, 1])
    dt = task.spec.dt
    v, w = np.gradient(p, dt), np.gradient(th, dt)
    xs = np.stack([p, th, v, w], axis=1)  # the model's layout [q, q']
    step_fn = physics.make_step(dt, "rk4", 2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", sysid.SysIdWarning)
        res = sysid.identify(
            step_fn,
            (xs, np.asarray(us[:t])),
            guess,
            free,
            horizon=horizon,
            free_initial_states=True,
            weights=np.array([1.0, 1.0, 0.0, 0.0]),
        )
    return np.array([getattr(res.params, f) for f in free])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args()
    task = tasks.make("cartpole-swingup", obs="positions", obs_noise=NOISE,
                      episode_len=args.steps)  # fmt: skip
    true = task_params(task)
    js = joint_system(task)
    guess = true._replace(**{f: getattr(true, f) * GUESS for f in js.free})
    tv = np.array([getattr(true, f) for f in js.free])
    m0, P0 = joint_prior(task, js, guess)
    marks = [t for t in (25, 50, 100, 200, 300, 500, 1000) if t <= args.steps]
    err = {"ekf": [], "ukf": [], "batch": []}
    finals = {"ekf": [], "ukf": [], "batch": []}
    t0 = time.perf_counter()
    for r in range(args.runs):
        ys, us = measured_run(task, args.steps, r)
        for kind in ("ekf", "ukf"):
            th, ok = online(kind, js, m0, P0, ys, us)
            rel = np.abs(th / tv - 1)
            err[kind].append([float(np.max(rel[t - 1])) for t in marks])
            finals[kind].append((th[-1] / tv - 1).tolist())
        rows = [batch(task, true, guess, js.free, ys, us, t) / tv - 1 for t in marks if t >= 40]
        err["batch"].append([float("nan")] * (len(marks) - len(rows))
                            + [float(np.max(np.abs(x))) for x in rows])  # fmt: skip
        finals["batch"].append(rows[-1].tolist())
        print(f"run {r}: " + ", ".join(f"{k} {np.round(v[-1], 4)}" for k, v in err.items()),
              flush=True)  # fmt: skip
    wall = time.perf_counter() - t0
    med = {k: np.median(np.array(v), axis=0) for k, v in err.items()}
    figures = [{"name": f"joint_{k}_max_rel_error_{args.steps}", "value": float(med[k][-1]),
                "unit": "fraction"} for k in med]  # fmt: skip
    write_results(
        "estimation_joint",
        figures,
        {"marks": marks, "errors": err, "finals": finals, "args": vars(args)},
    )
    cmd = f".venv/bin/python benchmarks/estimation_joint.py --steps {args.steps} --runs {args.runs}"
    lines = [
        "## Joint state and parameter estimation: online EKF / UKF against batch sysid",
        "",
        f"Machine: {machine()}. Date: {time.strftime('%Y-%m-%d')}. Command: `{cmd}` "
        f"({wall:.0f} s). cartpole-swingup from its cart position and pole angle (noise "
        f"{NOISE}), random-step excitation; the four free parameters (cart mass, pole mass, "
        f"pole length, cart friction) start at {GUESS} times the truth. Online: the EKF and "
        "UKF on [x, log theta] (`estimation.joint`); batch: `sysid.identify` on the same "
        "measurements (output error, windows of 20 steps with free initial states, residuals "
        "on the position and angle). The largest relative error of the four, median over "
        f"{args.runs} runs, after t steps (batch needs 40):",
        "",
        "| t (steps) | " + " | ".join(str(t) for t in marks) + " |",
        "|---|" + "---|" * len(marks),
    ]
    for k, v in med.items():
        lines.append(f"| {k} | " + " | ".join("-" if x != x else f"{x:.4f}" for x in v) + " |")
    update_section("estimation_joint", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
