"""MPQ and MBPO acting by planning, with and without a policy's candidates in the planner's
population at equal population (issue 17, "MPC with policies").

    .venv/bin/python benchmarks/policy_candidates.py [--mpq-episodes 8] [--mbpo-steps 1800]
        [--seeds 0 1] [--share 0.25]

cartpole-swingup (200 steps an episode), seeds 0 and 1, a budget sized for a shared core:

- MPQ: `mbrax train mpq` with MPQConfig's defaults but MPPI's population 100 (of 200) and 2 Q
  rounds (of 8) per episode; one random seed episode, then MPC. With `--share s`, `round(s *
  100)` of MPPI's candidates follow the student behaviour-cloned on the executed actions
  (`MPQConfig.policy_share`, noise std 0.2), MPPI sampling as many fewer. The share of plans
  from the policy is MPPI's weight on the policy's candidates in its last iteration.
- MBPO(plan): `mbrax train mbpo --preset cartpole-swingup --act plan`: iCEM (horizon 10,
  population 100, 10 elites, 2 iterations) through MBPO's ensemble, closed by the SAC critic,
  SAC learning as in MBPO; two random episodes, then one planned episode per 200-step chunk.
  With `--share s`, `round(s * 100)` candidates follow the SAC actor (its own noise) through the
  ensemble's mean. iCEM executes its best candidate: the share is the steps whose plan was one
  of the actor's. At the end the SAC actor alone is evaluated on 10 episodes.

Both variants of a seed start from the same seed. Per episode: the return and the share of plans
from the policy. Resumable per (algorithm, variant, seed) cell: each finished cell is kept in
benchmarks/out/policy_candidates.json and skipped on the next run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import jax
import numpy as np

from _report import loaded, machine, update_section, write_results
from mbrax import tasks
from mbrax.algos.mbpo import MBPO
from mbrax.algos.mbpo_config import PRESETS
from mbrax.algos.mpq import MPQ, MPQConfig
from mbrax.algos.mpq_config import DEFAULT_PLANNER
from mbrax.policies.sac import evaluate as sac_evaluate

CELLS = Path(__file__).parent / "out" / "policy_candidates.json"
TASK = "cartpole-swingup"
MPQ_POPULATION, MPQ_Q_ROUNDS = 100, 2
EVAL_EPISODES = 10


def mpq_cell(share: float, episodes: int, seed: int) -> dict:
    planner = dataclasses.replace(DEFAULT_PLANNER, population=MPQ_POPULATION)
    cfg = MPQConfig(episodes=episodes, planner=planner, q_rounds=MPQ_Q_ROUNDS, policy_share=share)
    mpq = MPQ(tasks.make(TASK), cfg, seed=seed)
    returns, plans, ms = [], [], []
    for _ in range(episodes):
        mpq.state, row = mpq.iterate(mpq.state)
        returns.append(row["return"])
        plans.append(row.get("policy_plans", float("nan")))
        ms.append(row["plan_ms"])
        print(f"mpq share {share} seed {seed} episode {row['episode']}: {row['return']:.1f} "
              f"policy plans {plans[-1]:.3f} plan {row['plan_ms']:.0f} ms", flush=True)  # fmt: skip
    return {"returns": returns, "policy_plans": plans, "plan_ms": ms}


def mbpo_cell(share: float, steps: int, seed: int) -> dict:
    cfg = dataclasses.replace(PRESETS[TASK], act="plan", policy_share=share)
    task = tasks.make(TASK)
    mbpo = MBPO(task, cfg)
    k_init, k_eval = jax.random.split(jax.random.PRNGKey(seed))
    state = mbpo.init(k_init)
    returns, plans = [], []
    per_episode = task.spec.episode_len // cfg.model_train_freq  # chunks per episode (1 here)
    rewards = []
    while int(state.sac.env_steps) < steps:
        state, m = mbpo.iterate(state)
        rewards.append(float(m["reward"]) * cfg.model_train_freq)
        plans.append(float(m["policy_plans"]))
        if len(rewards) % per_episode == 0:
            returns.append(float(np.sum(rewards[-per_episode:])))
            print(f"mbpo share {share} seed {seed} steps {int(state.sac.env_steps)}: "
                  f"{returns[-1]:.1f} policy plans {plans[-1]:.3f}", flush=True)  # fmt: skip
    actor = np.asarray(sac_evaluate(state.sac, task, k_eval, EVAL_EPISODES), np.float64)
    return {"returns": returns, "policy_plans": plans, "actor_eval": float(actor.mean()),
            "random_episodes": cfg.init_steps // task.spec.episode_len}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--mpq-episodes", type=int, default=8)
    ap.add_argument("--mbpo-steps", type=int, default=1800)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--share", type=float, default=0.25)
    ap.add_argument("--last", type=int, default=3, help="episodes averaged at the end")
    args = ap.parse_args()
    cells = json.loads(CELLS.read_text()) if CELLS.exists() else {}
    budget = {"mpq": f"episodes={args.mpq_episodes}", "mbpo": f"steps={args.mbpo_steps}"}
    name = lambda algo, share, seed: f"{algo} share={share} seed={seed} {budget[algo]}"  # noqa: E731
    for algo in ("mpq", "mbpo"):
        for seed in args.seeds:
            for share in (0.0, args.share):
                key = name(algo, share, seed)
                if key in cells:
                    continue
                load0, t0 = os.getloadavg()[0], time.perf_counter()
                run = mpq_cell if algo == "mpq" else mbpo_cell
                cell = run(share, args.mpq_episodes if algo == "mpq" else args.mbpo_steps, seed)
                cell |= {"wall_s": time.perf_counter() - t0,
                         "load": [load0, os.getloadavg()[0]]}  # fmt: skip
                cells[key] = cell
                CELLS.parent.mkdir(exist_ok=True)
                CELLS.write_text(json.dumps(cells, indent=1))
    report(cells, args, name)


def report(cells: dict, args, name) -> None:
    get = lambda algo, share, seed: cells[name(algo, share, seed)]  # noqa: E731
    n = args.last

    def last(algo, share):
        return float(np.mean([np.mean(get(algo, share, s)["returns"][-n:]) for s in args.seeds]))

    def used(algo):
        vals = [p for s in args.seeds for p in get(algo, args.share, s)["policy_plans"]]
        return float(np.nanmean(vals))

    figures = []
    for algo in ("mpq", "mbpo"):
        figures += [
            {"name": f"{algo}_last{n}_return", "value": last(algo, 0.0), "unit": "return"},
            {
                "name": f"{algo}_policy_last{n}_return",
                "value": last(algo, args.share),
                "unit": "return",
            },  # fmt: skip
            {"name": f"{algo}_policy_share_of_plans", "value": used(algo), "unit": "fraction"},
        ]
    write_results("policy_candidates", figures, {"cells": cells, "args": vars(args)})
    loads = [x for c in cells.values() for x in c["load"]]
    wall = sum(c["wall_s"] for c in cells.values())
    cmd = (f".venv/bin/python benchmarks/policy_candidates.py --mpq-episodes {args.mpq_episodes} "
           f"--mbpo-steps {args.mbpo_steps} --seeds {' '.join(map(str, args.seeds))} "
           f"--share {args.share}")  # fmt: skip
    busy = " (other jobs shared the cores: times are inflated)" if loaded(loads) else ""
    lines = [
        "## MPQ and MBPO(plan) with a policy's candidates in the planner's population",
        "",
        f"Machine: {machine()}. Date: {time.strftime('%Y-%m-%d')}. Command: `{cmd}`. 1-minute "
        f"load average {min(loads):.1f} to {max(loads):.1f} at the cells' starts and ends"
        f"{busy}; {wall / 60:.0f} min of wall time in all. cartpole-swingup. **MPQ**: "
        f"MPQConfig's defaults but MPPI's population {MPQ_POPULATION} and {MPQ_Q_ROUNDS} Q "
        "rounds per episode, one random seed episode; with the policy, "
        f"{args.share:.0%} of MPPI's candidates in each iteration follow the student "
        "behaviour-cloned on the executed actions, closed loop through the ensemble's mean "
        "(noise std 0.2), the sampled population as many fewer; its share of a plan is MPPI's "
        "weight on its candidates in the last iteration. **MBPO(plan)**: the cartpole-swingup "
        "preset with `--act plan` (iCEM through the ensemble, horizon 10, population 100, 2 "
        "iterations, the SAC critic as terminal Q; two random episodes); with the policy, "
        f"{args.share:.0%} of iCEM's candidates follow the SAC actor (its own noise) through the "
        "ensemble's mean; iCEM executes its best candidate, so a plan is the actor's or not.",
        "",
        "| algorithm | variant | seed | returns per episode | share of plans from the policy "
        "| wall s |",
        "|---|---|---|---|---|---|",
    ]
    for algo in ("mpq", "mbpo"):
        for seed in args.seeds:
            for share in (0.0, args.share):
                c = get(algo, share, seed)
                pol = ", ".join("-" if np.isnan(p) else f"{p:.2f}" for p in c["policy_plans"])
                variant = f"policy {share}" if share else "sampled only"
                lines.append(f"| {'MPQ' if algo == 'mpq' else 'MBPO(plan)'} | {variant} | {seed} "
                             f"| {', '.join(f'{r:.1f}' for r in c['returns'])} | "
                             f"{pol if share else '-'} | {c['wall_s']:.0f} |")  # fmt: skip
    actor = {s: float(np.mean([get("mbpo", s, k)["actor_eval"] for k in args.seeds]))
             for s in (0.0, args.share)}  # fmt: skip
    lines += [
        "",
        f"Mean of the last {n} episodes over the seeds: MPQ sampled only {last('mpq', 0.0):.1f}, "
        f"with the policy {last('mpq', args.share):.1f} (the policy's weight in the plans "
        f"{used('mpq'):.0%} on average); MBPO(plan) sampled only {last('mbpo', 0.0):.1f}, with "
        f"the policy {last('mbpo', args.share):.1f} (the actor's candidate executed on "
        f"{used('mbpo'):.0%} of the planned steps). The SAC actor alone at the end (10 "
        f"episodes): {actor[0.0]:.1f} and {actor[args.share]:.1f}.",
    ]
    update_section("policy_candidates", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
