"""PETS on every registry task: the built-in pure-JAX tasks and the Gymnasium ids with a
registered JAX reward (``mbrax tasks``), and InvertedPendulum-v5 on several seeds up to an
env-step budget (target: a return of at least 950 within 3,000 env steps on every seed).

    .venv/bin/python benchmarks/pets_registry.py [--tasks ID ...] [--seeds 0]
        [--episodes 10] [--minutes 30] [--pendulum-seeds 0 1 2] [--pendulum-steps 3000]

Every task runs the default PETS config for ``--episodes`` episodes or ``--minutes`` minutes,
whichever comes first; InvertedPendulum-v5 runs with the alive-bonus preset
(``pets_config.ALIVE_BONUS``: seed steps and the data-support termination) on each of
``--pendulum-seeds`` until ``--pendulum-steps`` env steps (or a 1,000 return: the maximum).
Results are written after every episode to benchmarks/results/pets_registry.json; a run that
finished is skipped when the script is started again (``--again`` reruns it), an unfinished
one starts over. The learning curves go to benchmarks/out/pets_registry.png and the returns
per episode, with the env steps, to BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import fcntl
import json
import sys
import time

from _report import RESULTS, ROOT, machine, update_section
from mbrax import tasks
from mbrax.algos.pets import PETS
from mbrax.algos.pets_config import ALIVE_BONUS, PETSConfig
from mbrax.data.buffer import buffer_init
from mbrax.tasks.gym_rewards import GYM_REWARDS

PENDULUM = "InvertedPendulum-v5"
PATH = RESULTS / "pets_registry.json"


def registry_tasks() -> list[str]:
    return sorted(tasks.BUILTIN_TASKS) + sorted(GYM_REWARDS)


def make_task(name: str):
    return tasks.make(name) if name in tasks.BUILTIN_TASKS else tasks.make_gym_task(name)


def load() -> dict:
    if PATH.exists():
        return json.loads(PATH.read_text())
    return {"benchmark": "pets_registry", "runs": {}}


def save(results: dict, key: str) -> None:
    """Write the run ``key`` of ``results`` into the results file, under a lock, keeping the
    runs other processes of this script wrote (several may run at once, on other tasks)."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    lock_path = ROOT / "benchmarks" / "out" / "pets_registry.lock"
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    with open(lock_path, "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        fresh = load()
        fresh["runs"][key] = results["runs"][key]
        fresh["machine"], fresh["date"] = machine(), time.strftime("%Y-%m-%d")
        tmp = PATH.with_suffix(".tmp")
        tmp.write_text(json.dumps(fresh, indent=1) + "\n")
        tmp.replace(PATH)
    results.update(fresh)


def run(results: dict, name: str, seed: int, cfg: PETSConfig, *, minutes: float,
        max_steps: int | None, preset: str) -> None:  # fmt: skip
    """Run PETS with ``cfg`` until its episodes, ``minutes`` or ``max_steps`` env steps."""
    key = f"{name} seed {seed}"
    entry = {"task": name, "seed": seed, "preset": preset, "done": False, "rows": [],
             "config": json.loads(json.dumps(dataclasses.asdict(cfg), default=str)),
             "command": " ".join([".venv/bin/python benchmarks/pets_registry.py",
                                  *sys.argv[1:]])}  # fmt: skip
    results["runs"][key] = entry
    try:
        task = make_task(name)
        pets = PETS(task, cfg, seed=seed)
        if max_steps is not None:  # room for the step budget, not episodes * episode_len
            spec = task.spec
            room = max_steps + spec.episode_len + cfg.seed_steps
            pets.buffer = buffer_init(room, spec.obs_dim, spec.act_dim)
    except (ValueError, ImportError, OSError) as err:  # a task PETS cannot run, a missing env
        entry.update(done=True, skipped=str(err))
        save(results, key)
        print(f"{key}: skipped ({err})", flush=True)
        return
    t0 = time.perf_counter()
    while pets.episode < cfg.episodes:
        row = pets.run_episode()
        keep = ("episode", "env_steps", "return", "model_holdout_loss", "plan_ms", "fit_s")
        entry["rows"].append({k: row[k] for k in keep} | {"wall_s": time.perf_counter() - t0})
        save(results, key)
        print(f"{key}: episode {row['episode']:3d}, {row['env_steps']:5d} steps, return "
              f"{row['return']:8.1f} ({time.perf_counter() - t0:.0f} s)", flush=True)  # fmt: skip
        if time.perf_counter() - t0 > 60 * minutes:
            entry["stopped"] = f"{minutes:g} minutes"
            break
        if max_steps is not None and row["env_steps"] >= max_steps:
            break
        if max_steps is not None and row["return"] >= 1000:  # the maximum: solved
            break
    entry["done"] = True
    save(results, key)


def plot(results: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [r for r in results["runs"].values() if r["rows"]]
    names = sorted({r["task"] for r in runs})
    if not names:
        return
    cols = min(3, len(names))
    rows = (len(names) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.5 * cols, 3.2 * rows), squeeze=False)
    for ax, name in zip(axes.flat, names, strict=False):
        for r in (r for r in runs if r["task"] == name):
            steps = [row["env_steps"] for row in r["rows"]]
            ax.plot(steps, [row["return"] for row in r["rows"]], marker=".",
                    label=f"seed {r['seed']}")  # fmt: skip
        if name == PENDULUM:
            ax.axhline(950, color="k", lw=0.8, ls="--")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("env steps")
        ax.set_ylabel("return")
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(names) :]:
        ax.axis("off")
    fig.tight_layout()
    out = ROOT / "benchmarks" / "out"
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / "pets_registry.png", dpi=110)
    plt.close(fig)


def report(results: dict) -> None:
    commands = sorted({r.get("command", "") for r in results["runs"].values()} - {""})
    command = "`, `".join(commands) or ".venv/bin/python benchmarks/pets_registry.py"
    lines = [
        "## PETS on the registry tasks",
        "",
        f"Machine: {results.get('machine', machine())}. Date: {results.get('date', '')}. "
        f"Commands: `{command}`. Default PETS config on every task, for 10 episodes or 30 "
        f"minutes; {PENDULUM} with the alive-bonus preset (`ALIVE_BONUS`: "
        f"{', '.join(f'{k}={v}' for k, v in ALIVE_BONUS.items())}) until 3,000 env steps "
        "(target: a return of at least 950 within 3,000 env steps on every seed). Every cell "
        "is `return (env steps so far)`; curves in `benchmarks/out/pets_registry.png`."
        + "".join(
            sorted(
                {
                    f" Code of `{r['task']}` seed {r['seed']}: commit {r['commit']}."
                    for r in results["runs"].values()
                    if r.get("commit")
                }
            )
        ),
        "",
        "| task | seed | preset | returns per episode (env steps) | best | env steps to 950 |",
        "|---|---|---|---|---|---|",
    ]
    for r in sorted(results["runs"].values(), key=lambda r: (r["task"], r["seed"])):
        if r.get("skipped"):
            lines.append(f"| {r['task']} | {r['seed']} | {r['preset']} | skipped: "
                         f"{r['skipped']} | | |")  # fmt: skip
            continue
        cells = " ".join(f"{row['return']:.0f} ({row['env_steps']})" for row in r["rows"])
        best = max((row["return"] for row in r["rows"]), default=float("nan"))
        hit = next((row["env_steps"] for row in r["rows"] if row["return"] >= 950), None)
        state = "" if r["done"] else " (unfinished)"
        lines.append(f"| {r['task']} | {r['seed']} | {r['preset']} | {cells}{state} | "
                     f"{best:.0f} | {hit if hit is not None else '-'} |")  # fmt: skip
    pend = [r for r in results["runs"].values() if r["task"] == PENDULUM and r["rows"]]
    if pend:
        met = [any(row["return"] >= 950 and row["env_steps"] <= 3000 for row in r["rows"])
               for r in pend]  # fmt: skip
        lines += ["", f"{PENDULUM}: a return of at least 950 within 3,000 env steps on "
                  f"{sum(met)} of {len(met)} seeds."]  # fmt: skip
    update_section("pets_registry", "\n".join(lines))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tasks", nargs="+", default=None, help="default: every registry task")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--pendulum-seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--pendulum-steps", type=int, default=3000)
    ap.add_argument("--again", action="store_true", help="rerun the runs that finished")
    ap.add_argument("--report-only", action="store_true")
    args = ap.parse_args()
    results = load()
    names = registry_tasks() if args.tasks is None else args.tasks
    for name in names if not args.report_only else []:
        pendulum = name == PENDULUM
        for seed in args.pendulum_seeds if pendulum else args.seeds:
            old = results["runs"].get(f"{name} seed {seed}")
            if old is not None and old["done"] and not args.again:
                continue
            if pendulum:  # episodes enough for the step budget (short ones early)
                cfg = PETSConfig(episodes=args.pendulum_steps, **ALIVE_BONUS)
                run(results, name, seed, cfg, minutes=args.minutes,
                    max_steps=args.pendulum_steps, preset="alive-bonus")  # fmt: skip
            else:
                run(results, name, seed, PETSConfig(episodes=args.episodes),
                    minutes=args.minutes, max_steps=None, preset="default")  # fmt: skip
    results = load()  # with the runs of other processes
    plot(results)
    report(results)


if __name__ == "__main__":
    main()
