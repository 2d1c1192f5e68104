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
- MBPO(plan), two configurations: `mbrax train mbpo --preset cartpole-swingup --act plan`
  (`preset`: iCEM with horizon 10, population 100, 10 elites, 2 iterations, through MBPO's
  ensemble refitted for at most 5 epochs every 200 steps, closed by the SAC critic), and
  `fitted`, the same with horizon 25 and refits of up to 50 epochs (patience 10, as PETS's and
  MPQ's). SAC learns as in MBPO; two random episodes, then one planned episode per 200-step
  chunk. With `--share s`, `round(s * 100)` candidates follow the SAC actor (its own noise)
  through the ensemble's mean. iCEM executes its best candidate: the share is the steps whose
  plan was one of the actor's. At the end the SAC actor alone is evaluated on 10 episodes.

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
FITTED_HORIZON = 25
ALGOS = ("mpq", "mbpo", "mbpo-fitted")  # the cells' names: MPQ, MBPO(plan) preset, fitted
LABELS = {"mpq": "MPQ", "mbpo": "MBPO(plan), preset", "mbpo-fitted": "MBPO(plan), fitted"}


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


def mbpo_config(kind: str, share: float):
    cfg = dataclasses.replace(PRESETS[TASK], act="plan", policy_share=share)
    if kind == "fitted":  # a longer horizon through a model refitted to convergence
        cfg = dataclasses.replace(
            cfg,
            planner=dataclasses.replace(cfg.planner, horizon=FITTED_HORIZON),
            fitting=dataclasses.replace(cfg.fitting, max_epochs=50, patience=10),
        )
    return cfg


def mbpo_cell(share: float, steps: int, seed: int, kind: str) -> dict:
    cfg = mbpo_config(kind, share)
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
            print(f"{kind} share {share} seed {seed} steps {int(state.sac.env_steps)}: "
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
    budget = {"mpq": f"episodes={args.mpq_episodes}", "mbpo": f"steps={args.mbpo_steps}",
              "mbpo-fitted": f"steps={args.mbpo_steps}"}  # fmt: skip
    name = lambda algo, share, seed: f"{algo} share={share} seed={seed} {budget[algo]}"  # noqa: E731
    for algo in ALGOS:
        for seed in args.seeds:
            for share in (0.0, args.share):
                key = name(algo, share, seed)
                if key in cells:
                    continue
                load0, t0 = os.getloadavg()[0], time.perf_counter()
                if algo == "mpq":
                    cell = mpq_cell(share, args.mpq_episodes, seed)
                else:
                    kind = "fitted" if algo == "mbpo-fitted" else "preset"
                    cell = mbpo_cell(share, args.mbpo_steps, seed, kind)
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
    for algo in ALGOS:
        tag = algo.replace("-", "_")
        figures += [
            {"name": f"{tag}_last{n}_return", "value": last(algo, 0.0), "unit": "return"},
            {
                "name": f"{tag}_policy_last{n}_return",
                "value": last(algo, args.share),
                "unit": "return",
            },  # fmt: skip
            {"name": f"{tag}_policy_share_of_plans", "value": used(algo), "unit": "fraction"},
        ]
    used_cells = {name(a, sh, s): get(a, sh, s) for a in ALGOS for s in args.seeds
                  for sh in (0.0, args.share)}  # fmt: skip
    write_results("policy_candidates", figures, {"cells": used_cells, "args": vars(args)})
    loads = [x for c in used_cells.values() for x in c["load"]]
    wall = {a: sum(c["wall_s"] for k, c in used_cells.items() if k.split()[0] == a)
            for a in ALGOS}  # fmt: skip
    cmd = (f".venv/bin/python benchmarks/policy_candidates.py --mpq-episodes {args.mpq_episodes} "
           f"--mbpo-steps {args.mbpo_steps} --seeds {' '.join(map(str, args.seeds))} "
           f"--share {args.share}")  # fmt: skip
    busy = " (other jobs shared the cores: times are inflated)" if loaded(loads) else ""
    minutes = ", ".join(f"{LABELS[a]} {wall[a] / 60:.0f}" for a in ALGOS)
    lines = [
        "## MPQ and MBPO(plan) with a policy's candidates in the planner's population",
        "",
        f"Machine: {machine()}. Date: {time.strftime('%Y-%m-%d')}. Command: `{cmd}` (`nice -n "
        "5`, single-threaded XLA and BLAS). 1-minute load average "
        f"{min(loads):.1f} to {max(loads):.1f} at the cells' starts and ends{busy}; wall time "
        f"in minutes: {minutes}. cartpole-swingup, 200 steps an episode, both variants of a "
        "seed from the same seed, at equal population. **MPQ**: MPQConfig's defaults (MPPI, "
        f"horizon 8, 2 iterations) but MPPI's population {MPQ_POPULATION} (of 200) and "
        f"{MPQ_Q_ROUNDS} Q rounds (of 8) per episode, one random seed episode; with the "
        f"policy, {args.share:.0%} of MPPI's candidates in each iteration follow the student "
        "behaviour-cloned on the executed actions (`--policy-share`), closed loop through the "
        "ensemble's mean (noise std 0.2), the sampled population as many fewer; its share of "
        "a plan is MPPI's weight on its candidates in the last iteration. **MBPO(plan)**: "
        "`--preset cartpole-swingup --act plan`, iCEM (population 100, 10 elites, 2 "
        "iterations, executing its best candidate) through MBPO's ensemble, the SAC critic as "
        "terminal Q, SAC learning as in MBPO, two random episodes; *preset*: horizon 10, the "
        "preset's refits of at most 5 epochs; *fitted*: horizon "
        f"{FITTED_HORIZON} and refits of up to 50 epochs (patience 10). With the policy, "
        f"{args.share:.0%} of iCEM's candidates follow the SAC actor (its own noise) through "
        "the ensemble's mean; a plan is the actor's when iCEM executed one of its candidates.",
        "",
        "| algorithm | variant | seed | returns per episode | share of plans from the policy "
        "| wall s |",
        "|---|---|---|---|---|---|",
    ]
    for algo in ALGOS:
        for seed in args.seeds:
            for share in (0.0, args.share):
                c = get(algo, share, seed)
                pol = ", ".join("-" if np.isnan(p) else f"{p:.2f}" for p in c["policy_plans"])
                variant = f"policy {share}" if share else "sampled only"
                lines.append(f"| {LABELS[algo]} | {variant} | {seed} "
                             f"| {', '.join(f'{r:.1f}' for r in c['returns'])} | "
                             f"{pol if share else '-'} | {c['wall_s']:.0f} |")  # fmt: skip
    lines += ["", f"Mean of the last {n} episodes over the seeds (sampled only / with the "
              "policy), the policy's share of the plans, and for MBPO the SAC actor alone at the "
              "end (10 episodes, sampled only / with the policy):", ""]  # fmt: skip
    for algo in ALGOS:
        line = (f"- {LABELS[algo]}: {last(algo, 0.0):.1f} / {last(algo, args.share):.1f}; "
                f"share {used(algo):.0%}")  # fmt: skip
        if algo != "mpq":
            actor = [np.mean([get(algo, sh, k)["actor_eval"] for k in args.seeds])
                     for sh in (0.0, args.share)]  # fmt: skip
            line += f"; the actor alone {actor[0]:.1f} / {actor[1]:.1f}"
        lines.append(line + ".")
    update_section("policy_candidates", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
