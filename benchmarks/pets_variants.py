"""PETS on cartpole-swingup: the code before a change against the code after it, and the
paper's variants against mbrax's, side by side in one run on one machine.

    .venv/bin/python benchmarks/pets_variants.py [--before REV] [--after REV] [--seeds 0 1 2]
        [--variants before default stratified execute-mean] [--jobs 2] [--name NAME] [--write]

Each (variant, seed) is one PETS run of ``--episodes`` episodes in a process of its own (XLA on
one thread), ``--jobs`` at a time. ``before`` runs the default config on the source tree of git
revision ``REV`` (checked out with ``git worktree`` under benchmarks/out/), every other variant
on this tree, or on revision ``--after`` (so that the tree can change while the benchmark runs).
A finished run's episodes are kept in benchmarks/out/NAME/ (default pets_variants) and not
rerun, so a stopped benchmark continues where it was; ``--write`` fills the BENCHMARKS.md section
NAME. The oracle (same planner, true dynamics) runs with the others. Jobs go seed by seed (every
variant of seed 0, then of seed 1, ...), each pinned to a core of its own when there are as many
cores as jobs, so the variants compared run side by side under the same load.

Planning latency is the median over the MPC episodes after the first of the episode's wall time
per step (planning dominates it); compile time is what the first MPC episode took beyond that
(its steps times the difference), i.e. tracing and compiling the planning episode.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from _report import ROOT, git_rev, loaded, machine, update_section, write_results

OUT = ROOT / "benchmarks" / "out" / "pets_variants"
CORES: queue.Queue | None = None  # cores free for a job, when each job gets one
# variant -> (PETSConfig fields, PlannerConfig fields), applied to the default config
VARIANTS = {
    "before": ({}, {}),
    "default": ({}, {}),
    "stratified": ({"assignment": "stratified"}, {}),
    "execute-mean": ({}, {"execute": "mean"}),
    "oracle": ({"model": "oracle", "seed_episodes": 0}, {}),
}
DESCRIPTION = {
    "before": "default config, source before the change",
    "default": "random TS-inf assignment, best candidate executed",
    "stratified": "TS-inf particle p on member p mod K",
    "execute-mean": "the final refitted mean executed, as PETS's CEM",
    "oracle": "true dynamics",
}


def worker(variant: str, seed: int, episodes: int, path: Path) -> None:
    """One PETS run; writes the episode rows to ``path`` after every episode."""
    import dataclasses

    from mbrax import tasks
    from mbrax.algos.pets import PETS, PETSConfig

    fields, planner_fields = VARIANTS[variant]
    cfg = PETSConfig(episodes=episodes)
    cfg = dataclasses.replace(
        cfg, **fields, planner=dataclasses.replace(cfg.planner, **planner_fields)
    )
    pets = PETS(tasks.make("cartpole-swingup"), cfg, seed=seed)
    rows, t0 = [], time.perf_counter()
    for _ in range(episodes):
        row = pets.run_episode()
        row["wall_s"] = time.perf_counter() - t0
        rows.append({k: v for k, v in row.items() if isinstance(v, int | float)})
        path.write_text(json.dumps({"rows": rows, "episodes": episodes}))


def source_of(rev: str) -> Path:
    """A checked-out source tree of ``rev`` (a git worktree under benchmarks/out/)."""
    sha = subprocess.check_output(["git", "rev-parse", "--short", rev], cwd=ROOT, text=True)
    tree = ROOT / "benchmarks" / "out" / f"src-{sha.strip()}"
    if not tree.exists():
        subprocess.check_call(["git", "worktree", "add", "--detach", str(tree), rev], cwd=ROOT,
                              stdout=subprocess.DEVNULL)  # fmt: skip
    return tree / "src"


def done(path: Path, episodes: int) -> list[dict] | None:
    if not path.exists():
        return None
    data = json.loads(path.read_text())
    return data["rows"] if len(data["rows"]) == data["episodes"] == episodes else None


def run_one(variant, seed, episodes, before_src, after_src) -> list[dict]:
    path = OUT / f"{variant}_seed{seed}.json"
    rows = done(path, episodes)
    if rows is not None:
        return rows
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false").strip()
    src = before_src if variant == "before" else after_src
    if src is not None:
        env["PYTHONPATH"] = str(src)
    cmd = [sys.executable, __file__, "--worker", variant, str(seed), str(episodes), str(path)]
    core = CORES.get() if CORES is not None else None
    try:
        pin = ["taskset", "-c", str(core)] if core is not None else []
        subprocess.run(pin + cmd, env=env, check=True, cwd=ROOT / "benchmarks")
    finally:
        if core is not None:
            CORES.put(core)
    rows = done(path, episodes)
    last = rows[-1]
    print(f"{variant:>13} seed {seed}: last return {last['return']:6.1f}, "
          f"{last['wall_s']:.0f} s", flush=True)  # fmt: skip
    return rows


def latency(by_seed: dict, seeds) -> tuple[float, float]:
    """Median over seeds of (the plan ms per step of the MPC episodes after the first, the
    first MPC episode's seconds beyond that: its compile time)."""
    plan, comp = [], []
    for s in seeds:
        mpc = [r for r in by_seed[s] if np.isfinite(r.get("plan_ms", np.nan))]
        steady = float(np.median([r["plan_ms"] for r in mpc[1:]]))
        first_steps = steps_of(by_seed[s], mpc[0])
        plan.append(steady)
        comp.append((mpc[0]["plan_ms"] - steady) * first_steps / 1e3)
    return float(np.median(plan)), float(np.median(comp))


def steps_of(rows: list[dict], row: dict) -> int:
    """The steps of the episode ``row`` (env_steps is cumulative)."""
    i = rows.index(row)
    return int(row["env_steps"] - (rows[i - 1]["env_steps"] if i > 0 else 0))


def summarise(runs: dict, seeds, episodes: int, oracle: float) -> tuple[list[str], list[dict]]:
    late = slice(max(episodes - 3, 0), episodes)
    lines = [
        f"| variant | {' | '.join(f'seed {s}' for s in seeds)} | median | % oracle | "
        "median of episodes 6-8 | median episode at 90% | wall s per run | plan ms per step | "
        "compile s |",
        "|---|" + "---|" * (len(seeds) + 7),
    ]
    figures = []
    for variant, by_seed in runs.items():
        if variant == "oracle":
            continue
        ret = np.array([[r["return"] for r in by_seed[s]] for s in seeds])  # [S, E]
        per_seed = ret[:, late].mean(1)
        med = float(np.median(per_seed))
        curve = np.median(ret, 0)
        reach = next((i + 1 for i, m in enumerate(curve) if m >= 0.9 * oracle), None)
        wall = float(np.median([by_seed[s][-1]["wall_s"] for s in seeds]))
        cells = " | ".join(f"{v:.1f}" for v in per_seed)
        reached = reach or "not reached"
        mid = float(np.median(ret[:, 5:8].mean(1))) if episodes >= 8 else float("nan")
        pct = 100 * med / oracle
        plan_ms, compile_s = latency(by_seed, seeds)
        what = DESCRIPTION[variant]
        if variant == "default" and "before" in runs:
            what = "default config, source after the change"
        lines.append(f"| {variant} ({what}) | {cells} | {med:.1f} | "
                     f"{pct:.0f}% | {mid:.1f} | {reached} | {wall:.0f} | {plan_ms:.1f} | "
                     f"{compile_s:.1f} |")  # fmt: skip
        figures.append({"name": f"{variant}/last3_over_oracle", "value": med / oracle,
                        "unit": "ratio"})  # fmt: skip
        figures.append({"name": f"{variant}/plan_ms", "value": plan_ms, "unit": "ms"})
        figures.append({"name": f"{variant}/compile_s", "value": compile_s, "unit": "s"})
    return lines, figures


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--worker", nargs=4, metavar=("VARIANT", "SEED", "EPISODES", "PATH"))
    ap.add_argument("--before", default="HEAD~1", help="git revision of the 'before' variant")
    ap.add_argument("--after", default=None, help="git revision of the others (default: tree)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--episodes", type=int, default=15)
    ap.add_argument("--oracle-episodes", type=int, default=3)
    ap.add_argument("--variants", nargs="+", default=["before", "default"],
                    choices=[v for v in VARIANTS if v != "oracle"])  # fmt: skip
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument(
        "--name",
        default="pets_variants",
        help="benchmarks/out/NAME keeps the runs; the BENCHMARKS.md section written",
    )
    ap.add_argument("--write", action="store_true", help="write BENCHMARKS.md and results")
    args = ap.parse_args()
    if args.worker:
        variant, seed, episodes, path = args.worker
        worker(variant, int(seed), int(episodes), Path(path))
        return
    global OUT, CORES
    OUT = ROOT / "benchmarks" / "out" / args.name
    OUT.mkdir(parents=True, exist_ok=True)
    cores = sorted(os.sched_getaffinity(0))
    if len(cores) >= args.jobs > 1:
        CORES = queue.Queue()
        for c in cores[: args.jobs]:
            CORES.put(c)
    head = git_rev()
    before_rev = subprocess.check_output(["git", "rev-parse", "--short", args.before], cwd=ROOT,
                                         text=True).strip()  # fmt: skip
    before_src = source_of(before_rev) if "before" in args.variants else None
    after_src = source_of(args.after) if args.after else None
    if args.after:
        head = subprocess.check_output(["git", "rev-parse", "--short", args.after], cwd=ROOT,
                                       text=True).strip()  # fmt: skip
    jobs = [("oracle", s, args.oracle_episodes) for s in args.seeds]
    jobs += [(v, s, args.episodes) for s in args.seeds for v in args.variants]
    t0 = time.time()
    loads = []
    with ThreadPoolExecutor(args.jobs) as pool:
        futures = {(v, s): pool.submit(run_one, v, s, e, before_src, after_src) for v, s, e in jobs}
        while not all(f.done() for f in futures.values()):
            loads.append(os.getloadavg()[0])
            time.sleep(10)
    runs: dict = {}
    for (v, s), f in futures.items():
        runs.setdefault(v, {})[s] = f.result()
    oracle_returns = [r["return"] for s in args.seeds for r in runs["oracle"][s]]
    oracle = float(np.mean(oracle_returns))
    table, figures = summarise(runs, args.seeds, args.episodes, oracle)
    shared = " Other jobs shared the 2 cores." if loaded(loads or [0.0]) else ""
    lines = [
        "## PETS on cartpole-swingup: before and after a change, and the paper's variants",
        "",
        f"Machine: {machine()}. Date: {time.strftime('%Y-%m-%d')}. Command: "
        f"`.venv/bin/python benchmarks/pets_variants.py --before {before_rev} "
        f"{f'--after {head} ' if args.after else ''}--seeds "
        f"{' '.join(map(str, args.seeds))} --variants {' '.join(args.variants)} --jobs "
        f"{args.jobs}{'' if args.name == 'pets_variants' else f' --name {args.name}'}"
        f"{' --write' if args.write else ''}` at {head}: each run in a process of "
        f"its own on one XLA thread{', pinned to a core' if CORES is not None else ''}, "
        f"{args.jobs} at a time ({(time.time() - t0) / 60:.0f} min).{shared}",
        "",
        f"Oracle (same planner, true dynamics, {len(oracle_returns)} episodes): "
        f"**{oracle:.1f}** (std {np.std(oracle_returns):.1f}). Cells: the mean return of "
        f"episodes {max(args.episodes - 2, 1)}-{args.episodes} of {args.episodes}. Wall times "
        "are comparable only between runs that shared the machine alike.",
        "",
        *table,
    ]
    text = "\n".join(lines)
    print(text)
    if args.write:
        figures.insert(0, {"name": "oracle_return", "value": oracle, "unit": "return"})
        returns = {v: {str(s): [r["return"] for r in runs[v][s]] for s in args.seeds}
                   for v in runs}  # fmt: skip
        write_results(args.name, figures, {"returns": returns, "before": before_rev})
        update_section(args.name, text)


if __name__ == "__main__":
    main()
