"""PETS on Gymnasium's Pendulum-v1 through the bridge (stepped in Python, one jitted plan per
step, the registry's JAX reward for planning).

    .venv/bin/python benchmarks/pets_pendulum_gym.py [--seed 0] [--episodes 10]

Reports the return of every episode (Pendulum-v1 returns range from about -1500, random, to
about -150, swung up quickly and balanced).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from _report import ROOT, machine, update_section, write_results
from mbrax import tasks
from mbrax.algos.pets import PETS, PETSConfig


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=10)
    args = ap.parse_args()
    out = ROOT / "benchmarks" / "out"
    out.mkdir(parents=True, exist_ok=True)
    task = tasks.make_gym_task("Pendulum-v1")
    pets = PETS(task, PETSConfig(episodes=args.episodes), seed=args.seed)
    rows = []
    t0 = time.perf_counter()
    for _ in range(args.episodes):
        row = pets.run_episode()
        row["wall_s"] = time.perf_counter() - t0
        rows.append(row)
        (out / f"pendulum_gym_seed{args.seed}.json").write_text(json.dumps(rows, indent=1))
        print(f"episode {row['episode']:2d}: return {row['return']:8.1f} "
              f"({row['wall_s']:.0f} s)", flush=True)  # fmt: skip
    returns = [r["return"] for r in rows]
    best_late = float(np.mean(returns[-3:]))
    plan_ms = float(np.nanmedian([r["plan_ms"] for r in rows]))
    write_results(
        "pets_pendulum_gym",
        [{"name": "mean_return_last3", "value": best_late, "unit": "return"},
         {"name": "plan_ms_per_step", "value": plan_ms, "unit": "ms"},
         {"name": "wall_s", "value": rows[-1]["wall_s"], "unit": "s"}],
        {"returns": returns, "seed": args.seed},
    )  # fmt: skip
    lines = [
        "## PETS on Pendulum-v1 through the Gymnasium bridge",
        "",
        f"Machine: {machine()}. Date: {time.strftime('%Y-%m-%d')}. "
        f"Command: `.venv/bin/python benchmarks/pets_pendulum_gym.py --seed {args.seed} "
        f"--episodes {args.episodes}`. Default PETS config; episode 1 is random.",
        "",
        "| episode | " + " | ".join(str(r["episode"]) for r in rows) + " |",
        "|---|" + "---|" * len(rows),
        "| return | " + " | ".join(f"{v:.0f}" for v in returns) + " |",
        "",
        f"Mean of the last three episodes: **{best_late:.0f}**; planning {plan_ms:.0f} ms per "
        f"step (one jitted call per step, the env stepped in Python); {rows[-1]['wall_s']:.0f} s "
        "in all.",
    ]
    update_section("pets_pendulum_gym", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
