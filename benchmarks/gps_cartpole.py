"""Guided policy search against plain distillation on cartpole-swingup, on the same number of
labelled states, both through iLQR on the true dynamics.

GPS: ``algos.gps.GPS`` with its defaults (4 conditions, iLQR-MPC for the first trajectories,
then per iteration a 20-iteration full-horizon iLQR per condition near the policy, 3 noisy
rollouts of the policy per condition labelled by the TVLQR local controller, the policy fitted;
eta doubling from 1). Distillation: `mbrax train distill --teacher ilqr` (iLQR-MPC, horizon
40, 5 iterations per step), with as many rollouts per iteration as GPS labels states per
iteration (16 x 200 = 4 conditions x 4 rollouts x 200). Both students: the same MLP (2 x 128,
tanh), 2000 Adam steps per iteration; the deterministic policy over 10 episodes from the same
start states after every iteration.

    .venv/bin/python benchmarks/gps_cartpole.py --iterations 12
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import loaded, machine, update_section, write_results  # noqa: E402

TASK = "cartpole-swingup"
EVAL_EPISODES = 10


def run_gps(iterations: int, seed: int) -> tuple[list[dict], float]:
    import jax

    from mbrax import tasks
    from mbrax.algos.gps import GPS, GPSConfig

    task = tasks.make(TASK)
    gps = GPS(task, GPSConfig(hidden=(128, 128), fit_steps=2000))
    k_init, eval_key = jax.random.split(jax.random.PRNGKey(seed))  # as train distill splits
    t0 = time.perf_counter()
    state = gps.init(k_init)
    jax.block_until_ready(state.us)
    init_s = time.perf_counter() - t0
    rows = []
    for _ in range(iterations):
        state, row = gps.iterate(state)
        rets = gps.evaluate(state.student, eval_key, EVAL_EPISODES)
        row.update({"return": float(rets.mean()), "return_std": float(rets.std())})
        rows.append(row)
        print(f"gps {row['episode']}: labels {row['labels']} return {row['return']:.1f}",
              flush=True)  # fmt: skip
    return rows, init_s


def run_distill(out: Path, iterations: int, seed: int, rollouts: int) -> list[dict]:
    from mbrax.cli import main

    if not (out / "summary.json").exists():
        if out.exists():
            for p in out.iterdir():
                p.unlink()
            out.rmdir()
        code = main(["train", "distill", "--task", TASK, "--teacher", "ilqr", "--seed",
                     str(seed), "--iterations", str(iterations), "--rollouts", str(rollouts),
                     "--hidden", "128", "128", "--fit-steps", "2000", "--teacher-episodes",
                     "0", "--out", str(out), "--quiet"])  # fmt: skip
        if code != 0:
            raise SystemExit(code)
    with open(out / "metrics.csv") as f:
        return [{k: float(v) for k, v in r.items() if v != ""} for r in csv.DictReader(f)]


def cli() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--iterations", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/out/gps_cartpole"))
    a = ap.parse_args()
    command = ".venv/bin/python benchmarks/gps_cartpole.py " + " ".join(sys.argv[1:])
    a.out.mkdir(parents=True, exist_ok=True)
    gps_rows, init_s = run_gps(a.iterations, a.seed)
    per_iter = gps_rows[0]["labels"] // 200  # rollouts of 200 steps labelled per iteration
    dag = run_distill(a.out / f"distill-ilqr-seed{a.seed}", a.iterations, a.seed, per_iter)
    loads = [os.getloadavg()[0]]
    lines = ["| iteration | labels | GPS return | GPS disagreement | DAgger (iLQR teacher) "
             "return |", "|---|---|---|---|---|"]  # fmt: skip
    for g, d in zip(gps_rows, dag, strict=False):
        assert int(g["labels"]) == int(d["labels"]), (g["labels"], d["labels"])
        lines.append(f"| {g['episode']} | {g['labels']} | {g['return']:.1f} | "
                     f"{g['disagreement_after']:.2g} | {d['return']:.1f} |")  # fmt: skip
    gps_plan = init_s + sum(r["c_step_s"] for r in gps_rows)
    dag_plan = sum(r["rollout_s"] for r in dag)
    best_g, best_d = max(r["return"] for r in gps_rows), max(r["return"] for r in dag)
    figures = [
        {"name": "gps_return", "value": gps_rows[-1]["return"], "unit": "return"},
        {"name": "distill_return", "value": dag[-1]["return"], "unit": "return"},
        {"name": "gps_best_return", "value": best_g, "unit": "return"},
        {"name": "distill_best_return", "value": best_d, "unit": "return"},
        {"name": "labels", "value": int(gps_rows[-1]["labels"]), "unit": "states"},
        {"name": "gps_planner_s", "value": gps_plan, "unit": "s"},
        {"name": "distill_planner_s", "value": dag_plan, "unit": "s"},
    ]
    write_results("gps_cartpole", figures, {"gps": gps_rows, "distill": dag, "seed": a.seed})
    busy = "; other jobs shared the 2 cores" if loaded(loads) else ""
    solves = int(gps_rows[-1]["solves"])
    mpc = solves - 4 * len(gps_rows)
    md = f"""## Guided policy search against distillation on cartpole-swingup

Machine: {machine()}{busy}. Date: {time.strftime("%Y-%m-%d")}. Command: `{command}`.

GPS (`algos.gps`, mirror descent with known dynamics: the true ones): 4 conditions, first
trajectories by iLQR-MPC, then per iteration a full-horizon iLQR (20 iterations) per condition
on the task's iLQR cost (its angle modulo 2 pi) plus eta/2 |u - pi(x)|^2 (eta from 1,
doubling), 3 noisy rollouts of the policy per condition labelled by the TVLQR local
controller, and the policy fitted. Distillation: `mbrax train distill --teacher ilqr`
(iLQR-MPC through the true dynamics on the same cost, horizon 40, 5 iterations per step; DART
noise 0.2) with {per_iter} rollouts per iteration, so both fit their students on the same
number of labelled states. Students: 2 x 128 tanh MLPs, 2000 Adam steps per iteration;
returns of the deterministic policy over 10 episodes, the same start states. Seed {a.seed}.

{chr(10).join(lines)}

- After {len(gps_rows)} iterations ({int(gps_rows[-1]["labels"])} labelled states each): GPS
  **{gps_rows[-1]["return"]:.1f}** (best {best_g:.1f}), distillation **{dag[-1]["return"]:.1f}**
  (best {best_d:.1f}).
- Planner calls: distillation {int(dag[-1]["labels"])} iLQR-MPC solves (one per label),
  {dag_plan:.0f} s of rollouts with the teacher; GPS {solves} iLQR solves ({mpc} MPC steps for
  the first trajectories, then 4 full-horizon solves per iteration), {gps_plan:.0f} s.
"""
    update_section("gps_cartpole", md)
    print(json.dumps({f["name"]: f["value"] for f in figures}))


if __name__ == "__main__":
    cli()
