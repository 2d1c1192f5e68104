"""Seeds in parallel through `mbrax sweep`: 8 seeds of a shortened PETS on cartpole-swingup on
the local Ray instance (one trial per core) against the same 8 runs one after another, in the
same script run; the figure is the wall-time ratio (target >= 1.8x on 2 cores).

Both sides run the same processes: `python -m mbrax.cli train pets ... --seed N` with XLA and
BLAS single-threaded (the environment `mbrax sweep` gives its trials, `cli.sweep.trial_env`),
so the ratio measures running two trials at once, not two threads against one. The sweep's
time includes starting Ray and the sweep's own checks; no persistent compilation cache on
either side (each run compiles its programs, as a fresh run does). The shortened PETS: 4
episodes (1 random, 3 planned), iCEM population 100, 3 iterations, horizon 15, 3 members of
2 x 64, 10 fit epochs; the returns are not the point (they are checked equal seed by seed
between the two sides: a trial in a sweep is the same run). Each run's CPU seconds over its
wall seconds (its share of a core) are reported beside the times: on a machine other sessions
keep busy, the kernel's autogroup scheduling gives one session's processes one share between
them, which no parallelism inside the session changes; the script measures, before and after,
what two CPU-bound loops at once get against one (the ratio the machine allows at the time).

    nice -n 5 .venv/bin/python benchmarks/sweep_seeds.py --write
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _pets_short import SHORT, TASK, Loads  # noqa: E402
from _pets_short import flags as short_flags  # noqa: E402
from _report import ROOT, loaded, machine, update_section, write_results  # noqa: E402
from mbrax.cli.sweep import trial_env  # noqa: E402

FIXED = {"episodes": 4, **SHORT}


def flags() -> list[str]:
    return short_flags(FIXED)


def spec_text(seeds: list[int]) -> str:
    lines = ['algo = "pets"', f'task = "{TASK}"', f"seeds = {seeds}", "[fixed]"]
    lines += [f'"{k}" = {json.dumps(v)}' for k, v in FIXED.items()]
    return "\n".join(lines) + "\n"


def returns(run: Path) -> list[float]:
    with open(run / "metrics.csv", newline="") as f:
        return [float(r["return"]) for r in csv.DictReader(f)]


def children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def autogroup() -> bool:
    try:
        return Path("/proc/sys/kernel/sched_autogroup_enabled").read_text().strip() == "1"
    except OSError:
        return False


BUSY = "import time\nt = time.process_time() + {s}\nwhile time.process_time() < t: pass\n"


def parallelism(seconds: float = 4.0) -> float:
    """What running two processes at once gives this session now: two CPU-bound loops together
    against one alone, in CPU seconds a wall second (2 on two free cores; less while other
    sessions keep the cores busy)."""

    def share(n: int) -> float:
        t0, cpu0 = time.perf_counter(), children_cpu()
        procs = [subprocess.Popen([sys.executable, "-c", BUSY.format(s=seconds)])
                 for _ in range(n)]  # fmt: skip
        for p in procs:
            p.wait()
        return (children_cpu() - cpu0) / (time.perf_counter() - t0)

    return share(2) / share(1)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=8)
    p.add_argument("--cpus", type=int, default=2)
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "out" / "sweep_seeds")
    p.add_argument("--write", action="store_true", help="write BENCHMARKS.md and results/")
    args = p.parse_args()
    seeds = list(range(args.seeds))
    if args.out.exists():
        shutil.rmtree(args.out)
    args.out.mkdir(parents=True)
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    env = env | trial_env()
    env.pop("JAX_COMPILATION_CACHE_DIR", None)

    available = [parallelism()]
    # one after another: the trials' own command and environment
    t0, seq_runs = time.perf_counter(), []
    with Loads() as seq_loads:
        for s in seeds:
            cmd = [sys.executable, "-m", "mbrax.cli", "train", "pets", *flags(), "--seed", str(s),
                   "--out", str(args.out / "sequential" / f"seed={s}"), "--quiet"]  # fmt: skip
            t1, cpu1 = time.perf_counter(), children_cpu()
            subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
            seq_runs.append((time.perf_counter() - t1, children_cpu() - cpu1))
            print(f"sequential seed {s}: {time.perf_counter() - t0:.0f} s", flush=True)
    sequential = time.perf_counter() - t0

    spec = args.out / "seeds.toml"
    spec.write_text(spec_text(seeds))
    t0 = time.perf_counter()
    with Loads() as sweep_loads:
        subprocess.run([sys.executable, "-m", "mbrax.cli", "sweep", str(spec), "--out",
                        str(args.out / "sweep"), "--cpus", str(args.cpus)], env=env,
                       check=True)  # fmt: skip
    swept = time.perf_counter() - t0
    available.append(parallelism())
    ratio = sequential / swept
    same = all(returns(args.out / "sequential" / f"seed={s}")
               == returns(args.out / "sweep" / f"seed={s}") for s in seeds)  # fmt: skip
    trials = json.loads((args.out / "sweep" / "sweep.json").read_text())["trials"]
    trial_s, trial_cpu = [t["seconds"] for t in trials], [t["cpu_s"] for t in trials]
    # the CPU a run got: its CPU seconds over its wall seconds (1 = a whole core)
    seq_share = sum(c for _, c in seq_runs) / sum(w for w, _ in seq_runs)
    sweep_share = sum(trial_cpu) / sum(trial_s)
    print(f"sequential {sequential:.0f} s, sweep {swept:.0f} s: {ratio:.2f}x; "
          f"same returns seed by seed: {same}")  # fmt: skip
    if not args.write:
        return
    loads = seq_loads.samples + sweep_loads.samples
    figures = [
        {"name": "wall-time ratio, sequential / sweep", "value": round(ratio, 3), "unit": "x",
         "target": {"min": 1.8}},
        {"name": "sequential wall time", "value": round(sequential, 1), "unit": "s"},
        {"name": "sweep wall time", "value": round(swept, 1), "unit": "s"},
    ]  # fmt: skip
    write_results("sweep_seeds", figures, {
        "seeds": len(seeds), "cpus": args.cpus, "config": FIXED, "same_returns": same,
        "sequential_runs": [{"wall_s": round(w, 1), "cpu_s": round(c, 1)} for w, c in seq_runs],
        "sweep_trials": [{"wall_s": round(w, 1), "cpu_s": round(c, 1)}
                         for w, c in zip(trial_s, trial_cpu, strict=True)],
        "core_share": {"sequential": round(seq_share, 3), "sweep_trial": round(sweep_share, 3)},
        "sched_autogroup": autogroup(), "load_1min": [round(x, 2) for x in loads],
        "parallelism_available": [round(x, 3) for x in available]})  # fmt: skip
    busy = (f"; other jobs shared the machine (1-minute load {min(loads):.1f} to "
            f"{max(loads):.1f} during the runs)") if loaded(loads) else ""  # fmt: skip
    seq_cpu = [c for _, c in seq_runs]
    why = ""
    if autogroup() and loaded(loads):
        why = f"""

The kernel schedules by autogroup here (`/proc/sys/kernel/sched_autogroup_enabled` = 1): the
processes of one session share that group's part of the cores, so while other sessions keep
both cores busy, the sweep's {args.cpus} trials together got {args.cpus * sweep_share:.2f} of a
core against the {seq_share:.2f} one run had alone: the ratio measures that, not what {args.cpus}
trials take on {args.cpus} free cores."""
    met = "met" if ratio >= 1.8 else "not met"
    md = f"""## `mbrax sweep`: {len(seeds)} seeds of PETS at once on the local Ray instance

{len(seeds)} seeds of a shortened PETS on {TASK} (4 episodes: 1 random, 3 planned; iCEM
population 100, 3 iterations, horizon 15; 3 members of 2 x 64, 10 fit epochs) run one after
another against the same {len(seeds)} through `mbrax sweep` on a local Ray instance of
{args.cpus} CPUs (a trial per core), both sides the same processes with XLA and BLAS on one
thread each, no persistent compilation cache. Every seed's returns are the same on both sides:
{"yes" if same else "no"}.

| | wall time | a run's wall time | a run's CPU time | share of a core (CPU / wall) |
|---|---|---|---|---|
| one after another | {sequential:.0f} s | {min(w for w, _ in seq_runs):.0f} to \
{max(w for w, _ in seq_runs):.0f} s | {min(seq_cpu):.0f} to {max(seq_cpu):.0f} s | {seq_share:.2f} |
| `mbrax sweep`, {args.cpus} at once (Ray's start included) | {swept:.0f} s | \
{min(trial_s):.0f} to {max(trial_s):.0f} s | {min(trial_cpu):.0f} to {max(trial_cpu):.0f} s | \
{sweep_share:.2f} each |

Wall-time ratio: **{ratio:.2f}x** (target >= 1.8x: {met}). What two processes at once could
get in this session (two CPU-bound loops together against one alone, CPU seconds a wall second,
measured before and after): {available[0]:.2f}x and {available[1]:.2f}x.{why}

Machine: {machine()}{busy}. Date: {time.strftime("%Y-%m-%d")}. Command:
`nice -n 5 .venv/bin/python benchmarks/sweep_seeds.py --write`.
"""
    update_section("sweep_seeds", md)


if __name__ == "__main__":
    main()
