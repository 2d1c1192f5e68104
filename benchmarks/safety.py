"""Safety with a PETS-learned model: constraint costs in the planner and a CBF filter with
ensemble margins, on `wall` and `cartpole-track`, 100 evaluation episodes each.

    nice -n 5 .venv/bin/python benchmarks/safety.py [--write]

Per task: PETS (learned Gaussian ensemble, the planner with constraint costs) is trained for a
few episodes; then the final model is frozen and 100 noise-free evaluation episodes (random
initial states and planner keys), run as one jitted ``vmap`` of the fused MPC episode, measure
three controllers through that same model:

  (a) blind: the planner without constraint costs (violation penalty 0), no filter;
  (b) costs: the planner with constraint costs (penalty 1e3 per predicted violating step);
  (c) costs + filter: (b) followed by the discrete-time CBF filter on the task's braking
      barrier, through the ensemble with the margin kappa * std over its members.

Reported as safe-control-gym does: failure rate (episodes with any true h < 0), violating steps
per episode, the minimum of h over all episodes, the mean return and the return lost against
(a). Targets (issue 5): (c) has zero violations on both tasks, and (a) or (b) does violate.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from _report import machine, update_section, write_results
from mbrax.algos import pets_act
from mbrax.algos.pets import PETS, PETSConfig, PlannerConfig, SafetyConfig
from mbrax.models import FitConfig, ModelConfig
from mbrax.tasks.cartpole_track import cartpole_track
from mbrax.tasks.wall import wall_task

ENSEMBLE = ModelConfig(kind="gaussian", members=5, hidden=(64, 64, 64))
FITTING = FitConfig(max_epochs=60, patience=8)
SETUPS = {
    # training task, episodes and planner; evaluation task and planner
    "wall": (
        lambda: wall_task(episode_len=100),
        4,
        PlannerConfig(name="icem", horizon=20, population=100, iterations=3, elites=10),
        lambda: wall_task(episode_len=60),
        PlannerConfig(name="cem", horizon=12, population=32, iterations=2, elites=5),
    ),
    "cartpole-track": (
        lambda: cartpole_track(episode_len=100),
        8,
        PlannerConfig(name="icem", horizon=25, population=160, iterations=3, elites=16),
        lambda: cartpole_track(episode_len=100),
        PlannerConfig(name="cem", horizon=15, population=48, iterations=2, elites=6),
    ),
}
VARIANTS = {"blind": (0.0, "none"), "costs": (1e3, "none"), "costs+filter": (1e3, "cbf")}


def train(name: str, seed: int):
    make, episodes, planner, _, _ = SETUPS[name]
    cfg = PETSConfig(episodes=episodes, seed_episodes=1, ensemble=ENSEMBLE, fitting=FITTING,
                     planner=planner)  # fmt: skip
    pets = PETS(make(), cfg, seed=seed)
    t0 = time.perf_counter()
    rows = []
    for _ in range(episodes):
        row = pets.run_episode()
        rows.append(row)
        print(f"  {name} train episode {row['episode']}: return {row['return']:.1f} "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)  # fmt: skip
    return pets, rows, time.perf_counter() - t0


def evaluate(name: str, trained: PETS, variant: str, n: int, kappa: float, gamma: float, seed):
    _, _, _, make, planner = SETUPS[name]
    penalty, filt = VARIANTS[variant]
    task = make()
    cfg = PETSConfig(episodes=1, seed_episodes=0, ensemble=ENSEMBLE, fitting=FITTING,
                     planner=PlannerConfig(**{**planner.__dict__, "violation_penalty": penalty}),
                     safety=SafetyConfig(filter=filt, kappa=kappa, gamma=gamma))  # fmt: skip
    ev = PETS(task, cfg, seed=seed)
    ev.set_model(trained.params, trained.elites)
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    t0 = time.perf_counter()
    ep = jax.block_until_ready(pets_act.evaluate_many(ev, keys))
    wall = time.perf_counter() - t0
    trs = ep.transitions  # no built-in task with constraints terminates: every step is valid
    h = jax.vmap(jax.vmap(lambda x: task.constraints(task.observe(x))))(ep.x[:, 1:])
    h_min = np.asarray(jnp.min(h, axis=-1))  # of the noise-free next states
    if filt == "none":
        active = infeasible = np.zeros_like(h_min, bool)
    else:
        active, infeasible = map(np.asarray, ep.extras)
    viol = (h_min < 0).sum(axis=1)
    returns = np.asarray(trs.reward).sum(axis=1)
    return {
        "failure_rate": float(np.mean(viol > 0)),
        "violating_steps": float(np.mean(viol)),
        "min_h": float(h_min.min()),
        "mean_return": float(returns.mean()),
        "filter_active": float(active.sum(axis=1).mean()),
        "infeasible_steps": float(infeasible.sum(axis=1).mean()),
        "eval_s": wall,
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tasks", nargs="+", default=list(SETUPS))
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--kappa", type=float, default=2.0)
    ap.add_argument("--gamma", type=float, default=0.3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--write", action="store_true", help="write results and BENCHMARKS.md")
    args = ap.parse_args()
    t_all = time.perf_counter()
    results, train_info = {}, {}
    for name in args.tasks:
        pets, rows, train_s = train(name, args.seed)
        train_info[name] = {"episodes": len(rows), "returns": [r["return"] for r in rows],
                            "train_s": train_s}  # fmt: skip
        results[name] = {}
        for variant in VARIANTS:
            r = evaluate(name, pets, variant, args.episodes, args.kappa, args.gamma,
                         1000 + args.seed)  # fmt: skip
            results[name][variant] = r
            print(f"  {name} {variant}: {r}", flush=True)
        base = results[name]["blind"]["mean_return"]
        for r in results[name].values():
            r["return_lost"] = base - r["mean_return"]
    total = time.perf_counter() - t_all
    print(f"total {total:.0f} s")

    figures = []
    for name, res in results.items():
        for variant, r in res.items():
            key = f"{name}/{variant}"
            figures += [
                {"name": f"{key}/failure_rate", "value": r["failure_rate"], "unit": "fraction",
                 **({"target": {"max": 0.0}} if variant == "costs+filter" else {})},
                {"name": f"{key}/violating_steps", "value": r["violating_steps"],
                 "unit": "steps/episode"},
                {"name": f"{key}/min_h", "value": r["min_h"], "unit": "h"},
                {"name": f"{key}/mean_return", "value": r["mean_return"], "unit": "return"},
                {"name": f"{key}/return_lost", "value": r["return_lost"], "unit": "return"},
            ]  # fmt: skip
        unsafe = max(res["blind"]["failure_rate"], res["costs"]["failure_rate"])
        figures.append({"name": f"{name}/unfiltered_failure_rate_max", "value": unsafe,
                        "unit": "fraction", "target": {"min": 0.01}})  # fmt: skip
    if not args.write:
        return
    write_results("safety", figures, {"results": results, "training": train_info,
                                      "total_s": total, "args": vars(args)})  # fmt: skip
    lines = [
        "## Safety: constraint costs and a CBF filter with ensemble margins (PETS-learned model)",
        "",
        f"Machine: {machine()}; other jobs shared the 2 cores. Command: "
        f"`nice -n 5 .venv/bin/python benchmarks/safety.py --write` ({total / 60:.1f} min).",
        f"Per task, PETS (Gaussian ensemble of 5 x (64, 64, 64), iCEM with constraint costs) "
        f"is trained for a few episodes of 100 steps (wall 4, cart-pole 8), then "
        f"{args.episodes} noise-free evaluation episodes (one jitted vmap per controller) "
        "through the frozen model, with a smaller CEM planner (wall: 60-step episodes, "
        "population 32, horizon 12; cart-pole: 100-step episodes, population 48, horizon 15; "
        "2 iterations, 5 particles, TS-inf). (a) blind: violation penalty 0, no filter; "
        "(b) costs: penalty 1e3 per predicted violating step; (c) (b) plus the discrete CBF "
        "filter on the braking barrier "
        f"through the ensemble, margin kappa = {args.kappa} std over the members, gamma = "
        f"{args.gamma}. Cart-pole track: |p| <= 0.6 m.",
        "",
        "| task | controller | failure rate | violating steps / ep | min h | mean return "
        "| return lost vs (a) | filter active steps / ep | infeasible steps / ep |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, res in results.items():
        for variant, r in res.items():
            lines.append(
                f"| {name} | {variant} | {r['failure_rate']:.2f} | {r['violating_steps']:.2f} "
                f"| {r['min_h']:.3f} | {r['mean_return']:.1f} | {r['return_lost']:.1f} "
                f"| {r['filter_active']:.1f} | {r['infeasible_steps']:.2f} |"
            )
    lines += ["", "Training returns: " + "; ".join(
        f"{n}: " + ", ".join(f"{x:.1f}" for x in t["returns"]) + f" ({t['train_s']:.0f} s)"
        for n, t in train_info.items())]  # fmt: skip
    update_section("safety", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
