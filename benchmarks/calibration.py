"""Calibration of the Gaussian ensemble against a deterministic one, on heteroskedastic noise.

    .venv/bin/python benchmarks/calibration.py [--episodes 8] [--noise 0.2]

Two PETS runs on cartpole-swingup whose process noise acts on the velocities and grows with the
angular speed: one with the Gaussian ensemble (learned, state-dependent variance), one with a
deterministic ensemble whose fixed variance is its own holdout MSE per dimension. Each final
model is diagnosed on the episode collected after its last fit (`mbrax diagnose`): expected
calibration error (ECE) per dimension and the k-step error.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from _report import ROOT, machine, update_section, write_results
from mbrax import tasks
from mbrax.algos.pets import DEFAULT_ENSEMBLE, PETS, PETSConfig
from mbrax.runs.diagnose import diagnose, split_episodes

DIMS = ["p", "v", "sin", "cos", "omega"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--noise", type=float, default=0.2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    (ROOT / "benchmarks" / "out").mkdir(parents=True, exist_ok=True)
    results = {}
    for kind in ("gaussian", "deterministic"):
        task = tasks.make("cartpole-swingup", process_noise=args.noise, heteroskedastic=True)
        cfg = PETSConfig(episodes=args.episodes,
                         ensemble=dataclasses.replace(DEFAULT_ENSEMBLE, kind=kind))  # fmt: skip
        pets = PETS(task, cfg, seed=args.seed)
        t0 = time.perf_counter()
        rows = [pets.run_episode() for _ in range(args.episodes)]
        size = int(pets.buffer.size)
        held = split_episodes(pets.buffer.data, size, [args.episodes - 1])
        d = diagnose(pets.model, pets.params, np.asarray(pets.elites), held, cfg.planner.horizon)
        results[kind] = {"ece": d.ece.tolist(), "ece_mean": float(d.ece.mean()),
                         "k1": float(d.k_step_rmse[0]), "kH": float(d.k_step_rmse[-1]),
                         "returns": [r["return"] for r in rows],
                         "wall_s": time.perf_counter() - t0}  # fmt: skip
        print(kind, results[kind], flush=True)
    g, det = results["gaussian"], results["deterministic"]
    write_results(
        "calibration",
        [{"name": "ece_gaussian", "value": g["ece_mean"], "unit": "ECE"},
         {"name": "ece_deterministic", "value": det["ece_mean"], "unit": "ECE"}],
        {"per_model": results, "noise": args.noise, "episodes": args.episodes},
    )  # fmt: skip
    h = PETSConfig().planner.horizon
    lines = [
        "## Calibration: Gaussian ensemble against deterministic, heteroskedastic noise",
        "",
        f"Machine: {machine()}. Date: {time.strftime('%Y-%m-%d')}. Command: "
        f"`.venv/bin/python benchmarks/calibration.py --episodes {args.episodes} "
        f"--noise {args.noise}`. cartpole-swingup with process noise {args.noise} on the "
        "velocities, scaled by the angular speed; PETS with the default config, one run per "
        f"model; each final model diagnosed on the episode collected after its last fit.",
        "",
        "| model | " + " | ".join(f"ECE {d}" for d in DIMS) + " | ECE mean | 1-step RMSE | "
        f"{h}-step RMSE | last return |",
        "|---|" + "---|" * (len(DIMS) + 4),
    ]
    for kind, r in results.items():
        lines.append(f"| {kind} | " + " | ".join(f"{e:.3f}" for e in r["ece"])
                     + f" | **{r['ece_mean']:.3f}** | {r['k1']:.3f} | {r['kH']:.3f} | "
                     f"{r['returns'][-1]:.1f} |")  # fmt: skip
    lines += ["", "RMSE in units of the state's standard deviation on the held-out episode."]
    update_section("calibration", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
