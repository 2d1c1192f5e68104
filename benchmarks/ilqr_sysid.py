"""iLQR-MPC on cartpole-swingup through the true model and through a model identified from a
few hundred random transitions (Levenberg-Marquardt on the physical parameters).

    .venv/bin/python benchmarks/ilqr_sysid.py [--seeds 0 1 2] [--excitation-steps 300]

Targets (issue: system identification): at least 90% of the oracle sampling planner's return
with the true model, at least 85% with the identified one.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from _report import ROOT, machine, update_section, write_results
from mbrax import tasks
from mbrax.algos.ilqr_mpc import ILQRMPC, ILQRConfig


def oracle_return() -> float:
    path = ROOT / "benchmarks" / "results" / "pets_cartpole.json"
    figs = {f["name"]: f["value"] for f in json.loads(path.read_text())["figures"]}
    return float(figs["oracle_return"])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--excitation-steps", type=int, default=300)
    args = ap.parse_args()
    oracle = oracle_return()
    res = {}
    for model in ("true", "identified"):
        rows = []
        for seed in args.seeds:
            cfg = ILQRConfig(model=model, excitation_steps=args.excitation_steps)
            agent = ILQRMPC(tasks.make("cartpole-swingup"), cfg, seed=seed)
            agent.run_episode()  # compiles (and, identified, fits on the excitation data)
            row = agent.run_episode() if model == "true" else None
            # the identified agent's first MPC episode is the one that counts (identified from
            # the excitation data only); rerun it timed, from the same parameters
            if model == "identified":
                t0 = time.perf_counter()
                ret = agent._episode_fn(agent.params, agent.key)[0]
                row = {"return": float(ret), "plan_ms": 1e3 * (time.perf_counter() - t0) / 200,
                       "errors": agent.param_errors()}  # fmt: skip
            rows.append(row)
            print(model, seed, {k: v for k, v in row.items() if k in ("return", "plan_ms")},
                  flush=True)  # fmt: skip
        res[model] = rows
    mean = {m: float(np.mean([r["return"] for r in rows])) for m, rows in res.items()}
    ms = {m: float(np.median([r["plan_ms"] for r in rows])) for m, rows in res.items()}
    worst_err = max(abs(e) for r in res["identified"] for e in r["errors"].values())
    write_results(
        "ilqr_sysid",
        [{"name": "ilqr_true_over_oracle", "value": mean["true"] / oracle, "unit": "ratio",
          "target": {"min": 0.9}},
         {"name": "ilqr_identified_over_oracle", "value": mean["identified"] / oracle,
          "unit": "ratio", "target": {"min": 0.85}},
         {"name": "ilqr_ms_per_step", "value": ms["true"], "unit": "ms"},
         {"name": "identified_worst_param_error", "value": worst_err, "unit": "ratio"}],
        {"returns": {m: [r["return"] for r in rows] for m, rows in res.items()},
         "oracle": oracle, "seeds": args.seeds},
    )  # fmt: skip
    lines = [
        "## iLQR-MPC on cartpole-swingup: true and identified model",
        "",
        f"Machine: {machine()}. Date: {time.strftime('%Y-%m-%d')}. Command: "
        f"`.venv/bin/python benchmarks/ilqr_sysid.py --seeds {' '.join(map(str, args.seeds))}`."
        f" Horizon 40, 5 iLQR iterations per step, quadratic cost on (p, theta - pi, v, omega);"
        f" the identified model is the manipulator-equation cart-pole (RK4, 2 substeps) fitted "
        f"by Levenberg-Marquardt to {args.excitation_steps} random-step transitions of the "
        f"simulator (RK4, 4 substeps), starting 40% off.",
        "",
        "| model | "
        + " | ".join(f"seed {s}" for s in args.seeds)
        + " | mean | % oracle | ms/step |",
        "|---|" + "---|" * (len(args.seeds) + 3),
    ]
    for m, rows in res.items():
        cells = " | ".join(f"{r['return']:.1f}" for r in rows)
        lines.append(f"| {m} | {cells} | {mean[m]:.1f} | **{100 * mean[m] / oracle:.0f}%** | "
                     f"{ms[m]:.2f} |")  # fmt: skip
    lines += [
        "",
        f"Oracle (sampling planner, true dynamics): {oracle:.1f}. Targets 90% (true) "
        f"and 85% (identified). Worst identified-parameter error: {100 * worst_err:.3f}%.",
    ]
    update_section("ilqr_sysid", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
