"""The same planner through different models of the contract, on cartpole-swingup: the oracle
(true dynamics from the true state), the identified physics (`mbrax sysid`, 300 steps of
random-step excitation) and a GP capped at 256 points, learned over 10 episodes.

    .venv/bin/python benchmarks/pets_models.py [--seeds 0 1 2] [--gp-episodes 10]

Targets (issue: foundations): iCEM through the identified cart-pole reaches at least 95% of the
oracle; PETS through the GP reaches at least 80% of the oracle within 10 episodes. Each
finished run is kept in benchmarks/out/pets_models/ and skipped when the script runs again
(an interrupted GP run restarts from its first episode); figures go to
benchmarks/results/pets_models.json and BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from _report import ROOT, machine, update_section, write_results
from mbrax import tasks
from mbrax.algos.pets import PETS, PETSConfig, PlannerConfig
from mbrax.cli import main as mbrax_main

ICEM = PlannerConfig(name="icem")
OUT = ROOT / "benchmarks" / "out" / "pets_models"


def run(name: str, cfg: PETSConfig, seed: int) -> list[dict]:
    log = OUT / f"{name}_seed{seed}.json"
    if log.exists():
        rows = json.loads(log.read_text())
        if len(rows) == cfg.episodes:
            return rows
    pets = PETS(tasks.make("cartpole-swingup"), cfg, seed=seed)
    rows, t0 = [], time.perf_counter()
    for _ in range(cfg.episodes):
        row = pets.run_episode()
        row["wall_s"] = time.perf_counter() - t0
        rows.append(row)
        print(f"  {name} seed {seed} episode {row['episode']:2d}: return {row['return']:6.1f} "
              f"(fit {row['fit_s']:.0f} s, plan {row['plan_ms']:.0f} ms/step)",
              flush=True)  # fmt: skip
    log.write_text(json.dumps(rows, indent=1))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--gp-episodes", type=int, default=10)
    args = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    res = {}
    for seed in args.seeds:
        params = OUT / f"sysid_seed{seed}.json"
        if not params.exists():
            assert mbrax_main(["sysid", "--task", "cartpole-swingup", "--seed", str(seed),
                               "--out", str(params)]) == 0  # fmt: skip
        oracle = run("oracle", PETSConfig(episodes=1, seed_episodes=0, model="oracle",
                                          planner=ICEM), seed)  # fmt: skip
        cfg = PETSConfig(episodes=1, seed_episodes=0, model="physics",
                         physics_params=str(params), planner=ICEM)  # fmt: skip
        physics = run("physics", cfg, seed)
        gp = run("gp", PETSConfig(episodes=args.gp_episodes, seed_episodes=1, model="gp",
                                  gp_points=256, propagation="mean", particles=1,
                                  planner=ICEM), seed)  # fmt: skip
        res[seed] = {"oracle": oracle[0]["return"], "physics": physics[0]["return"],
                     "gp": [r["return"] for r in gp], "gp_fit_s": [r["fit_s"] for r in gp],
                     "gp_plan_ms": [r["plan_ms"] for r in gp], "gp_wall_s": gp[-1]["wall_s"],
                     "physics_plan_ms": physics[0]["plan_ms"],
                     "oracle_plan_ms": oracle[0]["plan_ms"]}  # fmt: skip
    o = np.array([res[s]["oracle"] for s in args.seeds])
    ph = np.array([res[s]["physics"] for s in args.seeds])
    gp = np.array([res[s]["gp"] for s in args.seeds])  # [S, E]
    best_gp = gp.max(axis=1)
    figures = [
        {"name": "physics_over_oracle", "value": float(np.median(ph / o)), "unit": "ratio",
         "target": {"min": 0.95}},
        {"name": "gp_best_within_10_over_oracle", "value": float(np.median(best_gp / o)),
         "unit": "ratio", "target": {"min": 0.80}},
    ]  # fmt: skip
    write_results("pets_models", figures, {"seeds": args.seeds, "runs": res})
    lines = [
        "## One planner through every model (cartpole-swingup, iCEM)",
        "",
        f"Machine: {machine()}. Date: {time.strftime('%Y-%m-%d')}. Command: "
        f"`.venv/bin/python benchmarks/pets_models.py --seeds {' '.join(map(str, args.seeds))}`.",
        "",
        "The oracle plans through the true dynamics from the true state; `physics` through the "
        "manipulator equations with the parameters `mbrax sysid` identified from 300 steps; "
        f"`gp` is PETS through a GP of at most 256 points (`--propagation mean`), "
        f"{args.gp_episodes} episodes, the first random.",
        "",
        "| seed | oracle | physics (% oracle) | GP: best of episodes 1-10 (% oracle) | GP episode "
        "returns | GP fit s (last) | GP plan ms/step |",
        "|---|---|---|---|---|---|---|",
    ]
    for i, s in enumerate(args.seeds):
        r = res[s]
        lines.append(
            f"| {s} | {o[i]:.1f} | {ph[i]:.1f} ({100 * ph[i] / o[i]:.0f}%) | {best_gp[i]:.1f} "
            f"({100 * best_gp[i] / o[i]:.0f}%) | {', '.join(f'{v:.0f}' for v in gp[i])} | "
            f"{r['gp_fit_s'][-1]:.0f} | {np.nanmedian(r['gp_plan_ms']):.0f} |"
        )
    lines += [
        "",
        f"- Physics over oracle (median): **{100 * np.median(ph / o):.0f}%** (target 95%).",
        f"- GP, best episode within {args.gp_episodes} over oracle (median): "
        f"**{100 * np.median(best_gp / o):.0f}%** (target 80%).",
    ]
    update_section("pets_models", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
