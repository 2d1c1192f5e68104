"""The JAX rewards of the DeepMind Control tasks against the suite's own, on random transitions.

For every task of ``mbrax.tasks.DMC_TASKS``: 1,000 transitions (per seed) under uniform random
actions, in two kinds:

- *episodes*: from the suite's own initial states, as an agent's first random episode sees them
  (the sparse rewards are then almost never paid);
- *scrambled*: the state redrawn every 20 steps (rotational and limited joints uniform,
  velocities N(0, s^2), s = 5, 20 for finger-spin), so every branch of every reward is met.

It reports the mean and largest absolute error of ``reward(obs, action, next_obs)`` against the
suite's, the share of transitions with a reward paid, and the registry's tolerance (for an
exact entry, on the largest error; else on the mean), with action repeat 1 (the check) and 4
(the interpolated reward of ``dmc_rewards.repeated``, for information). Writes
benchmarks/results/dmc_rewards.json and, with --write, its section of BENCHMARKS.md.

    python benchmarks/dmc_rewards.py [--n 1000] [--seeds 3] [--write]
"""

from __future__ import annotations

import argparse
import sys
import time
from datetime import date
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import machine, update_section, write_results  # noqa: E402
from mbrax.tasks.dmc import DMC_TASKS, make_dmc_task, random_transitions  # noqa: E402
from mbrax.tasks.dmc_rewards import DMC_REWARDS  # noqa: E402


def episode_transitions(task, n: int, seed: int):
    rng = np.random.default_rng(seed)
    rows, obs = [], task.reset(seed)
    for i in range(n):
        a = rng.uniform(task.spec.act_low, task.spec.act_high).astype(np.float32)
        nxt, r, _, trunc = task.step(a)
        rows.append((obs, a, r, nxt))
        obs = task.reset(seed + 1000 * (i + 1)) if trunc else nxt
    return tuple(np.asarray([r[j] for r in rows], np.float32) for j in range(4))


def check(task_id: str, repeat: int, kind: str, n: int, seeds: int) -> dict:
    task = make_dmc_task(task_id, action_repeat=repeat)
    reward = jax.jit(jax.vmap(task.reward))
    errs, paid, means = [], [], []
    for seed in range(seeds):
        if kind == "episodes":
            o, a, r, o2 = episode_transitions(task, n, seed)
        else:
            scale = 20.0 if task_id == "dmc:finger-spin" else 5.0
            o, a, r, o2 = random_transitions(task, n, seed, vel_scale=scale)
        err = np.abs(np.asarray(reward(o, a, o2)) - r)
        errs.append(err)
        paid.append(float(np.mean(r > 0)))
        means.append(float(err.mean()))
    task.close()
    err = np.concatenate(errs)
    entry = DMC_REWARDS[task_id]
    stat = float(err.max()) if entry.exact else float(err.mean())
    return {"task": task_id, "repeat": repeat, "kind": kind, "mean_abs": float(err.mean()),
            "seed_means": means, "max_abs": float(err.max()), "paid": float(np.mean(paid)),
            "exact": entry.exact, "tolerance": entry.tolerance,
            "within": bool(stat <= entry.tolerance) if repeat == 1 else None}  # fmt: skip


def markdown(rows: list[dict], n: int, seeds: int, wall: float, command: str) -> str:
    lines = [
        "## DeepMind Control rewards in JAX against the suite's (benchmarks/dmc_rewards.py)",
        "",
        f"{date.today().isoformat()}; {machine()}; command: `{command}`; {wall:.0f} s.",
        f"{seeds} seeds x {n} transitions per task and kind under uniform random actions: "
        "*episodes* from the suite's initial states, *scrambled* with the state redrawn every "
        "20 steps (joints uniform, velocities N(0, 5^2), N(0, 20^2) on finger-spin) so the "
        "sparse rewards are paid. The check is action repeat 1: an exact entry's tolerance "
        "bounds the largest error, an approximate one's the mean. Cheetah-run and walker-walk "
        "pay for the torso subtree's centre-of-mass x velocity, which the flat observation "
        "lacks (the root's x joint velocity stands for it: the limbs' motion moves the centre "
        "of mass apart from the root). Action repeat 4 interpolates the 3 unseen intermediate "
        "rewards between the two observed states (for information; no tolerance).",
        "",
        "| task | repeat | transitions | mean abs error (per seed) | max abs error | "
        "reward paid | tolerance | within |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        per = ", ".join(f"{m:.2g}" for m in r["seed_means"])
        tol = (f"{r['tolerance']:g} ({'max' if r['exact'] else 'mean'})"
               if r["repeat"] == 1 else "-")  # fmt: skip
        within = "-" if r["within"] is None else ("yes" if r["within"] else "**no**")
        lines.append(f"| {r['task']} | {r['repeat']} | {r['kind']} | {r['mean_abs']:.2g} "
                     f"({per}) | {r['max_abs']:.2g} | {100 * r['paid']:.0f}% | {tol} | "
                     f"{within} |")  # fmt: skip
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=1000, help="transitions per seed, task and kind")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--write", action="store_true", help="write the section of BENCHMARKS.md")
    args = p.parse_args()
    t0 = time.perf_counter()
    rows = []
    for repeat in (1, 4):
        for task_id in DMC_TASKS:
            for kind in ("episodes", "scrambled"):
                row = check(task_id, repeat, kind, args.n, args.seeds)
                print(f"{task_id:22s} repeat {repeat} {kind:9s} mean {row['mean_abs']:.3g} "
                      f"max {row['max_abs']:.3g} paid {100 * row['paid']:.0f}% "
                      f"within {row['within']}", flush=True)  # fmt: skip
                rows.append(row)
    wall = time.perf_counter() - t0
    figures = [{"name": f"{r['task']} repeat {r['repeat']} {r['kind']} "
                        f"{'max' if r['exact'] else 'mean'} abs error",
                "value": r["max_abs"] if r["exact"] else r["mean_abs"], "unit": "reward",
                **({"target": {"max": r["tolerance"]}} if r["repeat"] == 1 else {})}
               for r in rows]  # fmt: skip
    write_results("dmc_rewards", figures, {"rows": rows, "n": args.n, "seeds": args.seeds})
    command = f"python benchmarks/dmc_rewards.py --n {args.n} --seeds {args.seeds} --write"
    if args.write:
        update_section("dmc_rewards", markdown(rows, args.n, args.seeds, wall, command))
    failed = [r["task"] for r in rows if r["within"] is False]
    print(f"done in {wall:.0f} s; outside the tolerance: {', '.join(failed) or 'none'}")


if __name__ == "__main__":
    main()
