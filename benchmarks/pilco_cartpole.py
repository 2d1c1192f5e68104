"""PILCO on cart-pole swing-up in PILCO's setting (dt 0.1 s, a 4 s horizon by default), against
the oracle (PETS's iCEM planner through the true dynamics) and PETS with a learned ensemble.

    .venv/bin/python benchmarks/pilco_cartpole.py [--horizon 40] [--trials 10]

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

# One thread for XLA's linear algebra: PILCO's float64 work comes in small pieces (6 x 6 solves,
# N x N kernel sums) that two threads ran slower than one on this machine.
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")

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
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--policy-iterations", type=int, default=PILCOConfig.policy_iterations)
    ap.add_argument("--min-bucket", type=int, default=PILCOConfig.min_bucket)
    ap.add_argument("--max-exact", type=int, default=PILCOConfig.max_exact)
    ap.add_argument("--restarts", type=int, default=PILCOConfig.restarts)
    ap.add_argument("--pets-trials", type=int, default=10)
    ap.add_argument("--keep-going", action="store_true", help="run all PILCO trials")
    args = ap.parse_args()
    task = cartpole_swingup(dt=DT, episode_len=args.horizon)
    t = time.perf_counter()
    oracle = oracle_return(task, 10, args.seed)
    oracle_s = time.perf_counter() - t
    o = float(np.mean(oracle))
    threshold = 0.9 * o
    print(f"oracle: {o:.2f} ({oracle_s:.0f} s); solved at {threshold:.2f}", flush=True)

    cfg = PILCOConfig(trials=args.trials, policy_iterations=args.policy_iterations,
                      min_bucket=args.min_bucket, max_exact=args.max_exact,
                      restarts=args.restarts)  # fmt: skip
    rows, solved, compiles = run_pilco(task, cfg, threshold, args.seed, args.keep_going)
    pets_rows, pets_solved = run_pets(task, args.pets_trials, threshold, args.seed)

    def exp_s(rs, at):
        return None if at is None else rs[at - 1]["env_steps"] * DT

    def wall(rs, at):
        return rs[(at or len(rs)) - 1]["wall_s"]

    last = rows[-1]
    figures = [
        {"name": "oracle_return", "value": o, "unit": "return"},
        {"name": "pilco_trials_to_solve", "value": solved or float("nan"), "unit": "trials",
         "target": {"max": 10}},
        {"name": "pilco_experience_s", "value": exp_s(rows, solved) or float("nan"), "unit": "s"},
        {"name": "pilco_wall_s", "value": wall(rows, solved), "unit": "s",
         "target": {"max": 600}},
        {"name": "pets_trials_to_solve", "value": pets_solved or float("nan"), "unit": "trials"},
        {"name": "pets_experience_s", "value": exp_s(pets_rows, pets_solved) or float("nan"),
         "unit": "s"},
        {"name": "pets_wall_s", "value": wall(pets_rows, pets_solved), "unit": "s"},
        {"name": "pilco_final_predicted_cost_mm", "value": last["predicted_cost"], "unit": "cost"},
        {"name": "pilco_final_predicted_cost_particles",
         "value": last.get("particle_cost", float("nan")), "unit": "cost"},
        {"name": "pilco_final_real_cost", "value": last["cost"], "unit": "cost"},
    ]  # fmt: skip
    write_results("pilco_cartpole", figures, {"pilco": rows, "pets": pets_rows,
                  "oracle": oracle, "horizon": args.horizon, "dt": DT,
                  "compiles": [list(c) for c in compiles]})  # fmt: skip

    cmd = (f".venv/bin/python benchmarks/pilco_cartpole.py --horizon {args.horizon} "
           f"--trials {args.trials} --policy-iterations {args.policy_iterations} "
           f"--min-bucket {args.min_bucket} --max-exact {args.max_exact} "
           f"--restarts {args.restarts} --seed {args.seed}")  # fmt: skip
    cmd += " --keep-going" if args.keep_going else ""
    fmt = lambda v: "not solved" if v is None else f"{v}"  # noqa: E731
    lines = [
        f"## PILCO on cart-pole swing-up (dt {DT} s, {args.horizon} steps = "
        f"{args.horizon * DT:.1f} s)",
        "",
        f"Machine: {machine()}; load average {os.getloadavg()[0]:.1f} at the end. "
        f"Date: {time.strftime('%Y-%m-%d')}. "
        f"Command: `{cmd}`. Seed {args.seed}.",
        "",
        f"Oracle (PETS's iCEM through the true dynamics, mean of 10 episodes): **{o:.2f}** "
        f"(episodes {min(oracle):.1f} to {max(oracle):.1f}); solved = mean of 10 evaluation "
        f"rollouts >= {threshold:.2f} (90%).",
        "",
        "| | trials to solve | experience (s) | wall time (s) |",
        "|---|---|---|---|",
        f"| PILCO (RBF controller, {cfg.basis} centres, L-BFGS <= {cfg.policy_iterations} steps, "
        f"{cfg.restarts} searches per trial) | "
        f"{fmt(solved)} | {fmt(exp_s(rows, solved))} | {wall(rows, solved):.0f} |",
        f"| PETS (default config) | {fmt(pets_solved)} | {fmt(exp_s(pets_rows, pets_solved))} | "
        f"{wall(pets_rows, pets_solved):.0f} |",
        "",
        "Experience counts every real step, the random first trial included; wall time includes "
        "compilation and excludes the evaluation rollouts. Targets: PILCO within 10 trials "
        "(paper: 7 trials, 17.5 s), whole run <= 600 s.",
        "",
        "| trial | return | eval return (10) | real cost | predicted: moment matching | "
        "particles (1000) | GP points | fit s | policy s (steps) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['episode']} | {r['return']:.2f} | {r.get('eval_return', float('nan')):.2f} | "
            f"{r['cost']:.3f} | {r['predicted_cost']:.3f} | "
            f"{r.get('particle_cost', float('nan')):.3f} | {r['gp_points']} | "
            f"{r['fit_s']:.0f} | {r['policy_s']:.0f} ({r['policy_steps']}) |"
        )
    lines += [
        "",
        "Costs are PILCO's saturating cost averaged over the horizon (the real cost from the "
        f"trial itself). Compiled shapes (what, GP size): {compiles}.",
    ]
    update_section("pilco_cartpole", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
