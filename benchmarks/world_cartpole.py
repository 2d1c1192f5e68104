"""PlaNet or Dreamer on cartpole-swingup from states or pixels against the oracle, resumable.

    .venv/bin/python benchmarks/world_cartpole.py --algo planet --obs state --steps 50000 \
        [--budget-min 60]
    .venv/bin/python benchmarks/world_cartpole.py --algo dreamer --obs pixels --steps 100000
    .venv/bin/python benchmarks/world_cartpole.py --algo planet --obs state --report

Runs ``mbrax train <algo>`` (the default CPU config unless flags after ``--`` say otherwise)
in ``benchmarks/out/<algo>-<obs>-seed<seed>``; a run that exists is resumed, so successive
calls with a budget carry one run to ``--steps``: at the budget the run is stopped with
SIGTERM, which saves it after the episode in progress. The oracle is PETS's iCEM on the true
dynamics from the true state (``benchmarks/pets_cartpole.py``'s, 3 episodes, kept in
benchmarks/out/). Targets (issue: world models from pixels): from states >= 90% of the oracle
within 50k env steps, from pixels >= 60% within 100k. Reported: the return of the training
episodes (exploration noise on) and of the noise-free evaluation episodes (every
``--eval-every``), their best 5-episode mean, the first env steps where that mean reaches the
target, the wall time on this machine and the model's sizes.
"""

from __future__ import annotations

import argparse
import csv
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from _report import ROOT, machine, update_section, write_results  # noqa: E402

OUT = ROOT / "benchmarks" / "out"
TARGET = {"state": (0.9, 50_000), "pixels": (0.6, 100_000)}


def oracle_return(episodes: int = 3) -> float:
    path = OUT / "oracle_seed0.json"
    if not path.exists():
        from mbrax import tasks
        from mbrax.algos.pets import PETS, PETSConfig

        cfg = PETSConfig(episodes=episodes, seed_episodes=0, model="oracle")
        pets = PETS(tasks.make("cartpole-swingup"), cfg, seed=0)
        path.write_text(json.dumps([pets.run_episode() for _ in range(episodes)], indent=1))
    return float(np.mean([r["return"] for r in json.loads(path.read_text())]))


def train(run_dir: Path, args, extra: list[str]) -> None:
    mbrax = str(Path(sys.executable).parent / "mbrax")
    if (run_dir / "checkpoint.npz").exists():
        cmd = [mbrax, "train", args.algo, "--resume", str(run_dir), "--steps", str(args.steps)]
    else:
        cmd = [mbrax, "train", args.algo, "--task", "cartpole-swingup", "--obs", args.obs,
               "--seed", str(args.seed), "--steps", str(args.steps), "--eval-every",
               str(args.eval_every), "--out", str(run_dir), *extra]  # fmt: skip
    print(" ".join(cmd[1:]), flush=True)
    proc = subprocess.Popen([*cmd, "--quiet"], cwd=ROOT)
    try:
        proc.wait(timeout=None if args.budget_min is None else 60 * args.budget_min)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGTERM)  # the runner saves after the episode in progress
        proc.wait()
        print("budget reached: the run is saved and resumes where it stopped", flush=True)


def report(run_dir: Path, args, oracle: float) -> None:
    with open(run_dir / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    cfg = json.loads((run_dir / "config.json").read_text())[args.algo]
    steps = np.array([int(r["env_steps"]) for r in rows])
    ret = np.array([float(r["return"]) for r in rows])
    ev = [(int(r["env_steps"]), float(r["eval_return"])) for r in rows
          if r["eval_return"] not in ("nan", "")]  # fmt: skip
    frac, within = TARGET[args.obs]
    win = min(5, len(ret))
    avg = np.convolve(ret, np.ones(win) / win, mode="valid")  # [E - win + 1], ends at win - 1
    best = int(np.argmax(avg))
    hit = next((int(steps[i + win - 1]) for i, m in enumerate(avg) if m >= frac * oracle), None)
    wall = float(rows[-1]["wall_s"])
    ev_hit = next((st for st, r in ev if r >= frac * oracle), None)
    ev_last = float(np.mean([r for _, r in ev[-3:]])) if ev else float("nan")
    figures = [
        {"name": f"{args.obs}_best5_over_oracle", "value": float(avg[best] / oracle),
         "unit": "ratio", "target": {"min": frac}},
        {"name": f"{args.obs}_env_steps", "value": int(steps[-1]), "unit": "steps"},
        {"name": f"{args.obs}_wall_s", "value": wall, "unit": "s"},
    ]  # fmt: skip
    name = f"{args.algo}_cartpole_{args.obs}"
    write_results(name, figures,
                  {"env_steps": steps.tolist(), "returns": ret.tolist(), "eval": ev,
                   "oracle": oracle, "config": cfg})  # fmt: skip
    sizes = f"GRU {cfg['deter']}, {cfg['latent']} latent {cfg['stoch']}, hidden {cfg['hidden']}" + (
        f", CNN depth {cfg['depth']}" if args.obs == "pixels" else ""
    )
    if args.algo == "planet":
        pl = cfg["planner"]
        sizes += (f"; CEM horizon {pl['horizon']}, {pl['population']} candidates, "
                  f"{pl['elites']} elites, {pl['iterations']} iterations; exploration noise "
                  f"{cfg['action_noise']}")  # fmt: skip
    else:
        sizes += (f"; imagination {cfg['horizon']} steps, gamma {cfg['gamma']}, lambda "
                  f"{cfg['lam']}, critic {cfg['critic']}, return normalisation "
                  f"{cfg['return_norm']}, entropy {cfg['entropy']}")  # fmt: skip
    sizes += (f"; {cfg['train_steps']} updates of {cfg['batch']} x {cfg['length']} after each "
              f"episode; action repeat {cfg['action_repeat']}")  # fmt: skip
    lines = [
        f"## {'PlaNet' if args.algo == 'planet' else 'Dreamer'} on cartpole-swingup from "
        f"{args.obs}",
        "",
        f"Machine: {machine()}. Date: {time.strftime('%Y-%m-%d')}. Command: `.venv/bin/python "
        f"benchmarks/world_cartpole.py --algo {args.algo} --obs {args.obs} --steps "
        f"{args.steps}` (resumed "
        f"until done; seed {args.seed}).",
        "",
        f"Sizes: {sizes}. Oracle: PETS's iCEM on the true dynamics, **{oracle:.1f}**. Target: "
        f"{100 * frac:.0f}% of it ({frac * oracle:.1f}) within {within:,} env steps.",
        "",
        "| env steps | training return (mean of the bin) | evaluation return (no noise) |",
        "|---|---|---|",
    ]
    bins = np.arange(0, steps[-1] + 1, max(2000, steps[-1] // 12 // 1000 * 1000))[1:]
    if len(bins) == 0 or bins[-1] < steps[-1]:
        bins = np.append(bins, steps[-1])
    lo = 0
    for hi in bins:
        sel = (steps > lo) & (steps <= hi)
        evs = [r for s, r in ev if lo < s <= hi]
        ev_cell = f"{np.mean(evs):.1f}" if evs else "-"
        lines.append(f"| {lo:,}-{hi:,} | {ret[sel].mean():.1f} | {ev_cell} |")
        lo = hi
    lines += [
        "",
        f"- Best mean of {win} consecutive training episodes: {avg[best]:.1f} = "
        f"**{100 * avg[best] / oracle:.0f}%** of the oracle, ending at "
        f"{int(steps[best + win - 1]):,} env steps; the target's {100 * frac:.0f}% "
        + (f"first reached at {hit:,} env steps." if hit else "not reached yet."),
        f"- Evaluation episodes (no exploration noise, one every {args.eval_every} episodes): "
        + (
            (
                f"the first at >= {100 * frac:.0f}% of the oracle at {ev_hit:,} env steps"
                if ev_hit
                else f"none at {100 * frac:.0f}% of the oracle yet"
            )
            + f"; the mean "
            f"of the last 3, {ev_last:.1f} = **{100 * ev_last / oracle:.0f}%**."
            if ev
            else "none yet."
        ),
        f"- The run: {int(steps[-1]):,} of {args.steps:,} env steps, {len(rows)} episodes, "
        f"{wall / 60:.0f} min of wall time on this machine.",
    ]
    update_section(name, "\n".join(lines))
    print("\n".join(lines))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--algo", choices=("planet", "dreamer"), default="planet")
    ap.add_argument("--obs", choices=("state", "pixels"), default="state")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--eval-every", type=int, default=5)
    ap.add_argument("--budget-min", type=float, default=None)
    ap.add_argument("--report", action="store_true", help="report the run as it stands")
    args, extra = ap.parse_known_args()
    extra = [x for x in extra if x != "--"]
    args.steps = args.steps or TARGET[args.obs][1]
    OUT.mkdir(parents=True, exist_ok=True)
    run_dir = OUT / f"{args.algo}-{args.obs}-seed{args.seed}"
    oracle = oracle_return()
    if not args.report:
        train(run_dir, args, extra)
    report(run_dir, args, oracle)


if __name__ == "__main__":
    main()
