"""Seeds in one program: `mbrax train pets --seeds 0-7` (every seed's episodes one vmapped
jitted call, the fits one batched fit) against the same 8 seeds run one after another, in the
same script run, on a shortened PETS on cartpole-swingup; the figure is the wall-time ratio
(target >= 3x).

Both sides are the command a user types, in processes of their own with the same environment
(no persistent compilation cache: each run compiles its programs, as a fresh run does): 8 times
`python -m mbrax.cli train pets ... --seed k`, then once `... --seeds 0-7`. The shortened PETS
is `benchmarks/sweep_seeds.py`'s, one planned episode fewer so that both sides fit in about 15
minutes on 2 busy cores: 3 episodes (1 random, 2 planned), iCEM population 100, 3 iterations,
horizon 15, 6 particles, 3 members of 2 x 64, 10 fit epochs. The steady state is reported too:
the last episode (its fit and its planned episode, compiled already) of the 8 runs summed,
against the batched run's last episode. Also checked, seed by
seed: the first planned action (the first planning call, after the first fit) of the batched
run against the seed's own run, to 1e-5, and the final returns of both sides (the batched
seeds' returns within the sequential seeds' spread: batched reductions round differently, and
PETS amplifies round-off over the episodes).

    nice -n 5 .venv/bin/python benchmarks/pets_seeds.py --write
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _pets_short import SHORT, TASK, Loads  # noqa: E402
from _pets_short import flags as short_flags  # noqa: E402
from _report import ROOT, loaded, machine, update_section, write_results  # noqa: E402

FIXED = {"episodes": 3, **SHORT}
TOLERANCE = 1e-5  # the first planned action, batched against single
EPS32 = float(np.finfo(np.float32).eps)


def flags() -> list[str]:
    return short_flags(FIXED)


def column(run: Path, name: str = "return") -> list[float]:
    with open(run / "metrics.csv", newline="") as f:
        return [float(r[name]) for r in csv.DictReader(f)]


def first_plan(run: Path, step: int) -> np.ndarray:
    with np.load(run / "buffer.npz") as z:
        return np.asarray(z["data_action"][step])


def run(out: Path, seeds: list[int]) -> dict:
    """Both sides into ``out``; their wall times and the load averages (``out/times.json``)."""
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    base = [sys.executable, "-m", "mbrax.cli", "train", "pets", *flags(), "--quiet"]
    t0 = time.perf_counter()
    with Loads() as seq_loads:
        for s in seeds:
            cmd = [*base, "--seed", str(s), "--out", str(out / "sequential" / f"seed{s}")]
            subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
            print(f"sequential seed {s}: {time.perf_counter() - t0:.0f} s", flush=True)
    sequential = time.perf_counter() - t0
    t0 = time.perf_counter()
    with Loads() as batch_loads:
        cmd = [*base, "--seeds", f"0-{seeds[-1]}", "--out", str(out / "batched")]
        subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
    times = {"sequential": sequential, "batched": time.perf_counter() - t0,
             "loads": seq_loads.samples + batch_loads.samples}  # fmt: skip
    (out / "times.json").write_text(json.dumps(times) + "\n")
    return times


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=8)
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "out" / "pets_seeds")
    p.add_argument("--write", action="store_true", help="write BENCHMARKS.md and results/")
    p.add_argument("--reuse", action="store_true",
                   help="run nothing: report the runs and times.json in --out")  # fmt: skip
    args = p.parse_args()
    seeds = list(range(args.seeds))
    if args.reuse:
        times = json.loads((args.out / "times.json").read_text())
    else:
        times = run(args.out, seeds)
    sequential, batched, loads = times["sequential"], times["batched"], times["loads"]
    ratio = sequential / batched

    step = 200  # the first planned step: after the one random episode of 200 steps
    plan_err = [float(np.max(np.abs(first_plan(args.out / "batched" / f"seed{s}", step)
                                    - first_plan(args.out / "sequential" / f"seed{s}", step))))
                for s in seeds]  # fmt: skip
    seq_final = [column(args.out / "sequential" / f"seed{s}")[-1] for s in seeds]
    bat_final = [column(args.out / "batched" / f"seed{s}")[-1] for s in seeds]
    # the steady state: the last episode (fit and planned episode, nothing left to compile)
    seq_last = sum(column(args.out / "sequential" / f"seed{s}", "episode_s")[-1] for s in seeds)
    bat_last = column(args.out / "batched" / "seed0", "episode_s")[-1]
    # the spread of the sequential seeds, widened by the round-off of a float32 sum of an
    # episode's rewards (200 terms): a seed at an end of the spread may land a hair outside it
    lo, hi = min(seq_final), max(seq_final)
    slack = 200 * EPS32 * max(abs(lo), abs(hi))
    within = all(lo - slack <= r <= hi + slack for r in bat_final)
    same = sum(a == b for a, b in zip(seq_final, bat_final, strict=True))
    maxdiff = max(abs(a - b) for a, b in zip(seq_final, bat_final, strict=True))
    print(f"sequential {sequential:.0f} s, batched {batched:.0f} s: {ratio:.2f}x (last episode "
          f"{seq_last:.1f} s against {bat_last:.1f} s: {seq_last / bat_last:.2f}x); first plan "
          f"max |diff| {max(plan_err):.2g}; final returns sequential {np.round(seq_final, 1)}, "
          f"batched {np.round(bat_final, 1)}; within the spread: {within}")  # fmt: skip
    if not args.write:
        return
    figures = [
        {"name": "wall-time ratio, sequential / batched", "value": round(ratio, 3), "unit": "x",
         "target": {"min": 3.0}},
        {"name": "sequential wall time", "value": round(sequential, 1), "unit": "s"},
        {"name": "batched wall time", "value": round(batched, 1), "unit": "s"},
        {"name": "last episode, 8 runs summed / batched", "value": round(seq_last / bat_last, 3),
         "unit": "x"},
        {"name": "first planned action, max |batched - single| over seeds",
         "value": max(plan_err), "unit": "", "target": {"max": TOLERANCE}},
    ]  # fmt: skip
    write_results("pets_seeds", figures, {
        "seeds": len(seeds), "config": FIXED, "first_plan_err": plan_err,
        "final_return_sequential": seq_final, "final_return_batched": bat_final,
        "batched_within_sequential_spread": within,
        "load_1min": [round(x, 2) for x in loads]})  # fmt: skip
    busy = (f"; other jobs shared the 2 cores (1-minute load {min(loads):.1f} to "
            f"{max(loads):.1f} during the runs)") if loaded(loads) else ""  # fmt: skip
    met = "met" if ratio >= 3.0 else "not met"
    rows = "\n".join(f"| {s} | {plan_err[i]:.1e} | {seq_final[i]:.1f} | {bat_final[i]:.1f} |"
                     for i, s in enumerate(seeds))  # fmt: skip
    md = f"""## PETS over seeds in one program: `mbrax train pets --seeds 0-{seeds[-1]}`

{len(seeds)} seeds of a shortened PETS on {TASK} (3 episodes: 1 random, 2 planned; iCEM
population 100, 3 iterations, horizon 15, 6 particles; 3 members of 2 x 64, 10 fit epochs),
run one after another (`mbrax train pets --seed k`, one process each) against one `mbrax
train pets --seeds 0-{seeds[-1]}` (every seed's episode one vmapped jitted call, the fits one
batched fit). Each side's processes compile their own programs (no persistent compilation
cache), JAX's default threading.

| | wall time |
|---|---|
| one after another | {sequential:.0f} s |
| `--seeds 0-{seeds[-1]}`, one program | {batched:.0f} s |
| ratio | **{ratio:.2f}x** (target >= 3x: {met}) |

The steady state, the last episode alone (its fit and planned episode, nothing left to
compile): the {len(seeds)} runs' summed {seq_last:.1f} s against the batched {bat_last:.1f} s,
{seq_last / bat_last:.2f}x; the rest of the ratio is the compilations and process starts that
one program makes once instead of {len(seeds)} times.

| seed | first planned action, \\|batched - single\\| | final return: single | batched |
|---|---|---|---|
{rows}

The first planning call matches each seed's own run within {TOLERANCE:g}:
{"yes" if max(plan_err) <= TOLERANCE else "no"} (largest {max(plan_err):.1e}). Final returns
equal seed by seed in {same} of {len(seeds)}; every batched seed's within the sequential
seeds' spread ({lo:.2f} to {hi:.2f}, give or take the round-off of a float32 sum of 200
rewards): {"yes" if within else "no"}; the largest difference seed by seed is {maxdiff:.1e}
(the batched reductions round differently, and PETS amplifies round-off over the episodes).

Machine: {machine()}{busy}. Date: {time.strftime("%Y-%m-%d")}. Command:
`nice -n 5 .venv/bin/python benchmarks/pets_seeds.py --write` (about 15 minutes here; `--reuse`
rewrites this section from the runs in `benchmarks/out/pets_seeds`).
"""
    update_section("pets_seeds", md)


if __name__ == "__main__":
    main()
