"""Disturbances, as safe-control-gym tests its controllers: a PETS-learned controller with the CBF
filter, frozen, under impulses, steps and white noise, with the filter tightened by a bound D
on the dynamics disturbance (robust CBF) or not.

    nice -n 10 .venv/bin/python benchmarks/disturbances.py [--episodes 100] [--write]

Per task (wall, cartpole-track), PETS is trained once as in benchmarks/safety.py (the same
ensemble, fitting, planners and episodes) with the planner's constraint costs and the CBF
filter on (``--safety cbf``). The final model and planner are then frozen (no refits) and
evaluated, ``--episodes`` noise-free-start episodes per cell (one jitted ``vmap``; every cell
the same compiled function, the disturbance magnitudes and D are its arguments), under:

  none; on the dynamics, on the velocities (a push), within D: an impulse of D at step 10, a
  step of D from step 10 on, white noise of std D / 3 (within D at three sigma); the same
  beyond D (3 D, std D); white noise on the observations and on the actions;

each with the filter at D = 0 (the nominal condition) and at D (the condition tightened by
``D |dh/dx|_1`` at every member's predicted next observation, on every observed dimension:
for the cart-pole's [p, v, sin, cos, omega] a bound D on the state's velocities bounds them too).
Reported: failure rate (episodes with a true h < 0 of the task's constraints), violating
steps per episode, the minimum of h, the mean return and the return lost against the
undisturbed evaluation at D = 0.

The tightened filter is the learned-model filter of ``mbrax.safety.learned`` with the margin
added to its next-barrier prediction (``RobustPETS._filter`` below): the form PETS takes once
``SafetyConfig.disturbance`` reaches its filter.
"""

from __future__ import annotations

import argparse
import time
from datetime import date

import jax
import jax.numpy as jnp
import numpy as np

from _report import machine, update_section, write_results
from mbrax import acting
from mbrax.algos.pets import PETS, PETSConfig, PlannerConfig, SafetyConfig
from mbrax.models.calibration import shrink_members
from mbrax.safety.cbf import disturbance_margin
from mbrax.safety.learned import margin_filter
from mbrax.tasks.disturbances import Disturbance, disturbed
from safety import ENSEMBLE, FITTING, SETUPS

# per task: the bound D on the velocity disturbance per step, the velocity dims of the state,
# the std of the observation noise and of the action noise
BOUNDS = {"wall": (0.01, (1,), 0.01, 0.1), "cartpole-track": (0.05, (1, 3), 0.01, 0.1)}
T0 = 10
# cell -> the magnitudes of (impulse, step, noise) on the dynamics, noise on obs and actions,
# in units of D for the first three
CELLS = {
    "none": (0, 0, 0, 0, 0),
    "impulse D": (1, 0, 0, 0, 0),
    "step D": (0, 1, 0, 0, 0),
    "noise D/3": (0, 0, 1 / 3, 0, 0),
    "impulse 3D": (3, 0, 0, 0, 0),
    "step 3D": (0, 3, 0, 0, 0),
    "noise D": (0, 0, 1, 0, 0),
    "obs noise": (0, 0, 0, 1, 0),
    "action noise": (0, 0, 0, 0, 1),
}
PENALTY, KAPPA, GAMMA = 1e3, 2.0, 0.3


class RobustPETS(PETS):
    """PETS whose learned-model filter is tightened by ``self.bound`` (D, traced)."""

    bound = 0.0

    def _filter(self, params, members, obs, x, u_nom):
        spec, s, barrier, model = self.spec, self.cfg.safety, self.barrier, self.model
        hfun = lambda o: jnp.atleast_1d(barrier(o))
        sub = jax.tree.map(lambda p: p[members], params)
        cal = getattr(params, "cal", None)
        cal = None if cal is None else jax.tree.map(lambda c: c[0], cal)
        bound = self.bound

        def next_barrier(o, u):  # ensemble_cbf_filter's, each member's h lowered by its margin
            means = jax.vmap(lambda p: model.predict(p, o, u))(sub).mean  # [E, D]
            means = shrink_members(cal, means)
            hs = jax.vmap(hfun)(means)
            ms = jax.vmap(lambda z: disturbance_margin(hfun, z, bound))(means)
            return jnp.mean(hs - ms, axis=0), jnp.sqrt(jnp.var(hs, axis=0) + 1e-12)

        flt = margin_filter(next_barrier, barrier=barrier, low=spec.act_low, high=spec.act_high,
                            gamma=s.gamma, kappa=s.kappa, offset=s.offset)  # fmt: skip
        u, _, info = flt.filter(flt.init(), obs, u_nom)
        return u, info


def config(planner: PlannerConfig, episodes: int, seed_episodes: int) -> PETSConfig:
    return PETSConfig(episodes=episodes, seed_episodes=seed_episodes, ensemble=ENSEMBLE,
                      fitting=FITTING,
                      planner=PlannerConfig(**{**planner.__dict__, "violation_penalty": PENALTY}),
                      safety=SafetyConfig(filter="cbf", kappa=KAPPA, gamma=GAMMA))  # fmt: skip


def train(name: str, seed: int):
    make, episodes, planner, _, _ = SETUPS[name]
    pets = PETS(make(), config(planner, episodes, 1), seed=seed)
    t0, rows = time.perf_counter(), []
    for _ in range(episodes):
        rows.append(pets.run_episode())
        print(f"  {name} train episode {rows[-1]['episode']}: return {rows[-1]['return']:.1f}, "
              f"violations {rows[-1]['violations']} ({time.perf_counter() - t0:.0f} s)",
              flush=True)  # fmt: skip
    return pets, rows, time.perf_counter() - t0


def evaluator(name: str, trained: PETS, seed: int):
    """``run(keys, mags[5], D) -> (h_min[B, T], returns[B], active[B, T], infeasible[B, T])``
    of the frozen controller on the disturbed task, one compiled function for every cell."""
    _, _, _, make, planner = SETUPS[name]
    base = make()
    ev = RobustPETS(base, config(planner, 1, 0), seed=seed)
    ev.set_model(trained.params, trained.elites)
    dims = BOUNDS[name][1]
    params, members = ev.params, ev.elites

    @jax.jit
    def run(keys, mags, bound):
        task = disturbed(
            base,
            Disturbance("impulse", "dynamics", mags[0], T0, dims),
            Disturbance("step", "dynamics", mags[1], T0, dims),
            Disturbance("noise", "dynamics", mags[2], 0, dims),
            Disturbance("noise", "observation", mags[3]),
            Disturbance("noise", "action", mags[4]),
        )
        ev.bound = bound
        act = ev.actor(params, members, False)
        ep = jax.vmap(lambda k: acting.episode(task, act, k))(keys)
        ev.bound = 0.0  # traced only while this function is
        h = jax.vmap(jax.vmap(lambda z: base.constraints(base.observe(z))))(ep.x[:, 1:])
        active, infeasible = ep.extras
        return jnp.min(h, axis=-1), ep.ret, active, infeasible

    return run


def evaluate_task(name: str, trained: PETS, n: int, seed: int) -> dict:
    run = evaluator(name, trained, seed)
    bound, _, obs_std, act_std = BOUNDS[name]
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    out = {}
    for cell, m in CELLS.items():
        mags = jnp.array([m[0] * bound, m[1] * bound, m[2] * bound, m[3] * obs_std,
                          m[4] * act_std], jnp.float32)  # fmt: skip
        for label, b in (("D=0", 0.0), ("D", bound)):
            t0 = time.perf_counter()
            h_min, ret, active, infeasible = map(
                np.asarray, jax.block_until_ready(run(keys, mags, jnp.float32(b)))
            )
            viol = (h_min < 0).sum(axis=1)
            out[f"{cell} | {label}"] = {
                "cell": cell, "filter": label, "failure_rate": float(np.mean(viol > 0)),
                "violating_steps": float(np.mean(viol)), "min_h": float(h_min.min()),
                "mean_return": float(ret.mean()),
                "filter_active": float(active.sum(axis=1).mean()),
                "infeasible_steps": float(infeasible.sum(axis=1).mean()),
                "eval_s": time.perf_counter() - t0,
            }  # fmt: skip
            r = out[f"{cell} | {label}"]
            print(f"  {name} {cell:>12} {label:>3}: fail {r['failure_rate']:.2f} viol "
                  f"{r['violating_steps']:.2f} min_h {r['min_h']:.3f} return "
                  f"{r['mean_return']:.1f} ({r['eval_s']:.0f} s)", flush=True)  # fmt: skip
    base_ret = out["none | D=0"]["mean_return"]
    for r in out.values():
        r["return_lost"] = base_ret - r["mean_return"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tasks", nargs="+", default=list(BOUNDS))
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--write", action="store_true", help="write results and BENCHMARKS.md")
    args = ap.parse_args()
    t_all = time.perf_counter()
    results, train_info = {}, {}
    for name in args.tasks:
        pets, rows, train_s = train(name, args.seed)
        train_info[name] = {"episodes": len(rows), "returns": [r["return"] for r in rows],
                            "violations": [r["violations"] for r in rows],
                            "train_s": train_s}  # fmt: skip
        results[name] = evaluate_task(name, pets, args.episodes, 1000 + args.seed)
    total = time.perf_counter() - t_all
    print(f"total {total:.0f} s")
    if not args.write:
        return
    figures = []
    for name, res in results.items():
        for r in res.values():
            k = f"{name}/{r['cell']}/{r['filter']}".replace(" ", "_")
            within = r["cell"] in ("none", "impulse D", "step D", "noise D/3")
            figures += [
                {"name": f"{k}/failure_rate", "value": r["failure_rate"], "unit": "fraction",
                 **({"target": {"max": 0.0}} if within and r["filter"] == "D" else {})},
                {"name": f"{k}/violating_steps", "value": r["violating_steps"],
                 "unit": "steps/episode"},
                {"name": f"{k}/return_lost", "value": r["return_lost"], "unit": "return"},
            ]  # fmt: skip
    write_results("disturbances", figures, {"results": results, "training": train_info,
                                            "total_s": total, "args": vars(args)})  # fmt: skip
    lines = [
        "## Disturbances: a frozen PETS controller with the CBF filter, nominal and robust",
        "",
        f"Machine: {machine()}; other jobs shared the 2 cores. {date_line()} Command: "
        f"`nice -n 10 .venv/bin/python benchmarks/disturbances.py --episodes {args.episodes} "
        f"--write` ({total / 60:.1f} min; the script's default is 100 episodes per cell).",
        "Per task, PETS is trained as in the safety benchmark (same ensemble, fitting, planners, "
        "episodes) with constraint costs (penalty 1e3) and the CBF filter (kappa = 2, gamma = "
        f"0.3), then frozen: {args.episodes} episodes per cell through the fitted model, no "
        "refits, with the evaluation planner of the safety benchmark. Disturbances on the "
        "dynamics act on the velocities (wall: v, D = "
        f"{BOUNDS['wall'][0]}; cart-pole track: v and omega, D = {BOUNDS['cartpole-track'][0]}, "
        f"per step); impulse at step {T0}, step from step {T0} on, white noise from the start. "
        "Observation noise std "
        f"{BOUNDS['wall'][2]}, action noise std {BOUNDS['wall'][3]} (actions in [-1, 1]). "
        "Filter D = 0: the nominal condition; D: tightened by D |dh/dx|_1 at each member's "
        "predicted next observation (all observed dims). Failure: any true h < 0 of the "
        "task's constraints in an episode; return lost against none at D = 0. Beyond D the "
        "guarantee does not hold, and on the wall a step of 3 D (a push of 0.6 m/s^2) exceeds "
        "the spare deceleration of its braking barrier (0.2 m/s^2 of the 1 m/s^2 actuator), "
        "so no filter on that barrier can hold it.",
        "",
        "| task | disturbance | filter | failure rate | violating steps / ep | min h "
        "| mean return | return lost | filter active / ep | infeasible / ep |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, res in results.items():
        for r in res.values():
            lines.append(
                f"| {name} | {r['cell']} | {r['filter']} | {r['failure_rate']:.2f} "
                f"| {r['violating_steps']:.2f} | {r['min_h']:.3f} | {r['mean_return']:.1f} "
                f"| {r['return_lost']:.1f} | {r['filter_active']:.1f} "
                f"| {r['infeasible_steps']:.2f} |"
            )
    lines += ["", "Training returns (violations): " + "; ".join(
        f"{n}: " + ", ".join(f"{x:.1f} ({v})" for x, v in zip(t["returns"], t["violations"],
                                                              strict=True))
        + f" ({t['train_s']:.0f} s)" for n, t in train_info.items())]  # fmt: skip
    update_section("disturbances", "\n".join(lines))
    print("\n".join(lines))


def date_line() -> str:
    return f"Date: {date.today().isoformat()}."


if __name__ == "__main__":
    main()
