"""PILCO on cart-pole swing-up in PILCO's setting (dt 0.1 s, a 4 s horizon by default), against
the oracle (PETS's iCEM planner through the true dynamics) and PETS with a learned ensemble.

    .venv/bin/python benchmarks/pilco_cartpole.py [--horizon 40] [--trials 10] [--seeds 0 1 2]

Solved (issue 6): the mean task return of 10 evaluation rollouts of the current policy is at
least 90% of the oracle's on the same setting (the oracle's mean over 10 episodes as well: its
iCEM planner is stochastic, returns of single episodes spread by a factor of two). Reported:
trials to solve, seconds of experience (all real steps, the random trial included), wall time
of the whole run (compilation included; the evaluation rollouts are timed apart), for PILCO
and PETS. Also: the predicted cost of the final policy by moment matching, by particles through
the same GP, and the real cost. Figures go to benchmarks/results/pilco_cartpole.json and
BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import os
import time

# One thread for XLA's linear algebra: the policy search amplifies the rounding differences of
# another thread count into another run, so the figures are reproducible only with it fixed;
# and PILCO's float64 work (6 x 6 solves, N x N kernel sums) ran no faster on two threads here.
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")

import jax
import numpy as np

from _report import machine, update_section, write_results
from mbrax.algos.pets import PETS, PETSConfig
from mbrax.algos.pilco import PILCO, PILCOConfig
from mbrax.tasks.cartpole import cartpole_swingup

DT = 0.1


def oracle_return(task, episodes: int, seed: int) -> list[float]:
    pets = PETS(task, PETSConfig(episodes=episodes, seed_episodes=0, model="oracle"), seed=seed)
    return [pets.run_episode()["return"] for _ in range(episodes)]


def run_pilco(task, cfg: PILCOConfig, threshold: float, seed: int, keep_going: bool):
    agent = PILCO(task, cfg, seed=seed)
    rows, solved_at, eval_s = [], None, 0.0
    t0 = time.perf_counter()
    for _ in range(cfg.trials):
        row = agent.run_trial()
        if agent.trial > cfg.random_trials:
            t = time.perf_counter()
            row["eval_return"] = float(np.mean(agent.evaluate(10, seed=1000 + agent.trial)))
            row["particle_cost"] = agent.particle_cost(1000)
            eval_s += time.perf_counter() - t
        row["wall_s"] = time.perf_counter() - t0 - eval_s
        rows.append(row)
        print(f"  pilco trial {row['episode']:2d}: return {row['return']:5.2f}, eval "
              f"{row.get('eval_return', float('nan')):5.2f}, cost real {row['cost']:.3f} "
              f"predicted {row['predicted_cost']:.3f} particles "
              f"{row.get('particle_cost', float('nan')):.3f}, fit {row['fit_s']:.0f} s, "
              f"policy {row['policy_s']:.0f} s ({row['policy_steps']} steps), "
              f"{row['wall_s']:.0f} s",
              flush=True)  # fmt: skip
        if solved_at is None and row.get("eval_return", -np.inf) >= threshold:
            solved_at = row["episode"]
            if not keep_going:
                break
    return rows, solved_at, sorted(agent.compiles)


def run_pets(task, trials: int, threshold: float, seed: int):
    pets = PETS(task, PETSConfig(episodes=trials), seed=seed)
    rows, solved_at, eval_s = [], None, 0.0
    t0 = time.perf_counter()
    for _ in range(trials):
        row = pets.run_episode()
        # evaluate only a candidate (10 MPC episodes are costly): its own return reaches 90%
        if pets.episode > 1 and row["return"] >= threshold:
            t = time.perf_counter()
            row["eval_return"] = float(np.mean([e.ret for e in pets.evaluate(10)]))
            eval_s += time.perf_counter() - t
        row["wall_s"] = time.perf_counter() - t0 - eval_s
        rows.append(row)
        print(
            f"  pets episode {row['episode']:2d}: return {row['return']:5.2f}, eval "
            f"{row.get('eval_return', float('nan')):5.2f}, {row['wall_s']:.0f} s",
            flush=True,
        )
        if row.get("eval_return", -np.inf) >= threshold:
            solved_at = row["episode"]
            break
    return rows, solved_at


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--horizon", type=int, default=40)
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--policy-iterations", type=int, default=PILCOConfig.policy_iterations)
    ap.add_argument("--min-bucket", type=int, default=PILCOConfig.min_bucket)
    ap.add_argument("--max-exact", type=int, default=PILCOConfig.max_exact)
    ap.add_argument("--restarts", type=int, default=PILCOConfig.restarts)
    ap.add_argument("--pets-trials", type=int, default=10)
    ap.add_argument("--keep-going", action="store_true", help="run all PILCO trials")
    args = ap.parse_args()
    task = cartpole_swingup(dt=DT, episode_len=args.horizon)
    t = time.perf_counter()
    oracle = oracle_return(task, 10, args.seeds[0])
    oracle_s = time.perf_counter() - t
    o = float(np.mean(oracle))
    threshold = 0.9 * o
    print(f"oracle: {o:.2f} ({oracle_s:.0f} s); solved at {threshold:.2f}", flush=True)

    cfg = PILCOConfig(trials=args.trials, policy_iterations=args.policy_iterations,
                      min_bucket=args.min_bucket, max_exact=args.max_exact,
                      restarts=args.restarts)  # fmt: skip
    runs = []
    for seed in args.seeds:
        jax.clear_caches()  # every seed's wall time includes its compilation
        print(f"seed {seed}", flush=True)
        rows, solved, compiles = run_pilco(task, cfg, threshold, seed, args.keep_going)
        jax.clear_caches()
        pets_rows, pets_solved = run_pets(task, args.pets_trials, threshold, seed)
        runs.append(
            {
                "seed": seed,
                "pilco": rows,
                "pilco_solved": solved,
                "pets": pets_rows,
                "pets_solved": pets_solved,
                "compiles": [list(c) for c in compiles],
            }
        )

    def exp_s(rs, at):
        return None if at is None else rs[at - 1]["env_steps"] * DT

    def wall(rs, at):
        return rs[(at or len(rs)) - 1]["wall_s"]

    def median(vals):  # unsolved seeds count as worse than any solved one
        v = np.sort([np.inf if x is None else x for x in vals])
        m = v[(len(v) - 1) // 2]
        return float("nan") if np.isinf(m) else float(m)

    def per_seed(algo):
        return [(r[f"{algo}_solved"], exp_s(r[algo], r[f"{algo}_solved"]),
                 wall(r[algo], r[f"{algo}_solved"])) for r in runs]  # fmt: skip

    pilco, pets = per_seed("pilco"), per_seed("pets")
    last = runs[0]["pilco"][-1]
    figures = [
        {"name": "oracle_return", "value": o, "unit": "return"},
        {"name": "pilco_trials_to_solve", "value": median([p[0] for p in pilco]),
         "unit": "trials (median over seeds)", "target": {"max": 10}},
        {"name": "pilco_experience_s", "value": median([p[1] for p in pilco]),
         "unit": "s (median over seeds)"},
        {"name": "pilco_wall_s", "value": median([p[2] for p in pilco]),
         "unit": "s (median over seeds)", "target": {"max": 600}},
        {"name": "pilco_seeds_solved", "value": sum(p[0] is not None for p in pilco),
         "unit": f"of {len(pilco)} seeds"},
        {"name": "pets_trials_to_solve", "value": median([p[0] for p in pets]),
         "unit": "trials (median over seeds)"},
        {"name": "pets_seeds_solved", "value": sum(p[0] is not None for p in pets),
         "unit": f"of {len(pets)} seeds"},
        {"name": "pilco_final_predicted_cost_mm", "value": last["predicted_cost"], "unit": "cost"},
        {"name": "pilco_final_predicted_cost_particles",
         "value": last.get("particle_cost", float("nan")), "unit": "cost"},
        {"name": "pilco_final_real_cost", "value": last["cost"], "unit": "cost"},
    ]  # fmt: skip
    write_results("pilco_cartpole", figures, {"runs": runs, "oracle": oracle,
                  "horizon": args.horizon, "dt": DT})  # fmt: skip

    cmd = (f".venv/bin/python benchmarks/pilco_cartpole.py --horizon {args.horizon} "
           f"--trials {args.trials} --policy-iterations {args.policy_iterations} "
           f"--min-bucket {args.min_bucket} --max-exact {args.max_exact} "
           f"--restarts {args.restarts} --seeds {' '.join(map(str, args.seeds))}")  # fmt: skip
    cmd += " --keep-going" if args.keep_going else ""
    fmt = lambda v: "not solved" if v is None else f"{v:g}"  # noqa: E731
    lines = [
        f"## PILCO on cart-pole swing-up (dt {DT} s, {args.horizon} steps = "
        f"{args.horizon * DT:.1f} s)",
        "",
        f"Machine: {machine()}; load average {os.getloadavg()[0]:.1f} at the end. "
        f"Date: {time.strftime('%Y-%m-%d')}. Command: `{cmd}` (XLA on one thread).",
        "",
        f"Oracle (PETS's iCEM through the true dynamics, mean of 10 episodes): **{o:.2f}** "
        f"(episodes {min(oracle):.1f} to {max(oracle):.1f}); solved = mean of 10 evaluation "
        f"rollouts >= {threshold:.2f} (90%).",
        "",
        f"PILCO: RBF controller with {cfg.basis} centres, L-BFGS <= {cfg.policy_iterations} "
        f"steps, {cfg.restarts} searches per trial. PETS: the default config.",
        "",
        "| seed | PILCO trials to solve | experience (s) | wall time (s) | PETS trials to solve "
        "| experience (s) | wall time (s) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r, a, b in zip(runs, pilco, pets, strict=True):
        lines.append(f"| {r['seed']} | {fmt(a[0])} | {fmt(a[1])} | {a[2]:.0f} | {fmt(b[0])} | "
                     f"{fmt(b[1])} | {b[2]:.0f} |")  # fmt: skip
    lines += [
        "",
        "Experience counts every real step, the random first trial included; wall time (to "
        "solving, or of all trials) includes compilation (caches cleared for every seed) and "
        "excludes the evaluation rollouts. Targets: PILCO within 10 trials (paper: 7 trials, "
        "17.5 s), whole run <= 600 s.",
        "",
        "| seed | trial | return | eval return (10) | real cost | predicted: moment matching | "
        "particles (1000) | GP points | fit s | policy s (steps) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for run in runs:
        for r in run["pilco"]:
            lines.append(
                f"| {run['seed']} | {r['episode']} | {r['return']:.2f} | "
                f"{r.get('eval_return', float('nan')):.2f} | {r['cost']:.3f} | "
                f"{r['predicted_cost']:.3f} | {r.get('particle_cost', float('nan')):.3f} | "
                f"{r['gp_points']} | {r['fit_s']:.0f} | {r['policy_s']:.0f} ({r['policy_steps']}) |"
            )
    pets_best = ", ".join(f"{max(x['return'] for x in r['pets']):.1f}" for r in runs)
    lines += [
        "",
        "Costs are PILCO's saturating cost averaged over the horizon (the real cost from the "
        f"trial itself). PETS's best single-episode return per seed: {pets_best}. Compiled "
        f"shapes (what, GP size), seed {runs[0]['seed']}: {runs[0]['compiles']}.",
    ]
    update_section("pilco_cartpole", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
