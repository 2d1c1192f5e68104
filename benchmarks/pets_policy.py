"""PETS with and without a policy's candidates in its population, at equal population.

    .venv/bin/python benchmarks/pets_policy.py [--episodes 10] [--seeds 0 1] [--share 0.25]

cartpole-swingup, PETS's default config (iCEM, horizon 25, population 160, 5-member ensemble,
one random seed episode). With `--share s`, `round(s * 160)` of the candidates of every iCEM
iteration follow a student that imitates the actions PETS executed (behaviour cloning after
every model fit, `PETSConfig.policy_share`), closed loop through the ensemble's mean with
noise std 0.2 (half-widths of the action box), and the sampled population shrinks by as many:
both runs evaluate the same number of candidates in the first iteration (iCEM's later ones,
whose sampled populations decay, evaluate the policy's candidates again, about 15% more in
all). Per episode: the return, and with the policy
the share of executed plans that were one of its candidates. Both runs of a seed start from the
same seed (the same seed episode). Resumable per (variant, seed) cell: each finished cell is
kept in benchmarks/out/pets_policy.json and skipped on the next run.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from _report import machine, update_section, write_results
from mbrax import tasks
from mbrax.algos.pets import PETS, PETSConfig

CELLS = Path(__file__).parent / "out" / "pets_policy.json"


def run_cell(share: float, episodes: int, seed: int) -> dict:
    cfg = PETSConfig(episodes=episodes, policy_share=share)
    pets = PETS(tasks.make("cartpole-swingup"), cfg, seed=seed)
    rows, t0 = [], time.perf_counter()
    for _ in range(episodes):
        rows.append(pets.run_episode())
        r = rows[-1]
        print(f"share {share} seed {seed} episode {r['episode']}: {r['return']:.1f} "
              f"policy plans {r.get('policy_plans', float('nan')):.3f} "
              f"plan {r['plan_ms']:.0f} ms", flush=True)  # fmt: skip
    plans = [r.get("policy_plans", float("nan")) for r in rows]
    return {
        "returns": [r["return"] for r in rows],
        "policy_plans": plans,
        "plan_ms": [r["plan_ms"] for r in rows],
        "wall_s": time.perf_counter() - t0,
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--share", type=float, default=0.25)
    args = ap.parse_args()
    cells = json.loads(CELLS.read_text()) if CELLS.exists() else {}
    for seed in args.seeds:
        for share in (0.0, args.share):
            name = f"share={share} seed={seed} episodes={args.episodes}"
            if name not in cells:
                cells[name] = run_cell(share, args.episodes, seed)
                CELLS.parent.mkdir(exist_ok=True)
                CELLS.write_text(json.dumps(cells, indent=1))
    get = lambda share, seed: cells[f"share={share} seed={seed} episodes={args.episodes}"]
    last3 = lambda share: float(np.mean([np.mean(get(share, s)["returns"][-3:])
                                         for s in args.seeds]))  # fmt: skip
    best = lambda share: float(np.mean([max(get(share, s)["returns"]) for s in args.seeds]))
    used = float(np.nanmean([np.nanmean(get(args.share, s)["policy_plans"]) for s in args.seeds]))
    figures = [
        {"name": "pets_last3_return", "value": last3(0.0), "unit": "return"},
        {"name": "pets_policy_last3_return", "value": last3(args.share), "unit": "return"},
        {"name": "pets_policy_share_of_plans", "value": used, "unit": "fraction"},
    ]
    write_results("pets_policy", figures, {"cells": cells, "args": vars(args)})
    cmd = (f".venv/bin/python benchmarks/pets_policy.py --episodes {args.episodes} --seeds "
           f"{' '.join(map(str, args.seeds))} --share {args.share}")  # fmt: skip
    lines = [
        "## PETS with a policy's candidates in its population (MPC with policies)",
        "",
        f"Machine: {machine()}. Date: {time.strftime('%Y-%m-%d')}. Command: `{cmd}`. "
        f"cartpole-swingup, PETS's default config; with the policy, {args.share:.0%} of every "
        "iCEM iteration's 160 candidates follow the behaviour-cloned student closed loop "
        "through the ensemble (the sampled population shrinks by as many).",
        "",
        "| variant | seed | returns per episode | share of plans from the policy |",
        "|---|---|---|---|",
    ]
    for seed in args.seeds:
        for share in (0.0, args.share):
            c = get(share, seed)
            pol = ", ".join("-" if np.isnan(p) else f"{p:.2f}" for p in c["policy_plans"])
            lines.append(f"| {'policy ' + str(share) if share else 'sampled only'} | {seed} | "
                         f"{', '.join(f'{r:.1f}' for r in c['returns'])} | "
                         f"{pol if share else '-'} |")  # fmt: skip
    lines += ["", f"Mean of the last 3 episodes over the seeds: sampled only {last3(0.0):.1f}, "
              f"with the policy {last3(args.share):.1f}; best episode {best(0.0):.1f} and "
              f"{best(args.share):.1f}. The policy's candidates were the executed plan on "
              f"{used:.0%} of the planned steps."]  # fmt: skip
    update_section("pets_policy", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
