"""MPQ(lambda) on cartpole-swingup at short horizons against PETS at horizon 25.

    .venv/bin/python benchmarks/mpq_cartpole.py [--horizons 8 4 12] [--steps 10000] [--seed 0]

Each horizon is one `mbrax train mpq --horizon H` run (the MPQConfig defaults otherwise) in
benchmarks/out/mpq_cartpole/h<H>-seed<S>, run in chunks of ``--chunk`` env steps with
``--resume``: rerunning the command continues every unfinished run where it stopped. A run stops
once the mean return of its last 3 episodes reaches ``--share`` (95%) of PETS's return at
horizon 25, or at ``--steps``. PETS's return is the figure BENCHMARKS.md records for its
default config (section pets_variants, the `default` row: the median over seeds 0-2 of the mean
of episodes 13-15, 182.5), the same config as `mbrax train pets` today, so PETS is not trained
again; its compute per step is measured here, beside MPQ's: both planners timed over one
episode each (after compiling), in turns, through the same fitted ensemble (the final one of
each MPQ run), PETS's iCEM (160 samples x 3 iterations, horizon 25, 5 particles) against MPQ's
MPPI at the run's horizon. MPQ's Q learning and both fits are per env step on top of that.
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

from _report import ROOT, loaded, machine, update_section, write_results  # noqa: E402

OUT = ROOT / "benchmarks" / "out" / "mpq_cartpole"
PETS_RETURN = 182.5  # BENCHMARKS.md, pets_variants, `default`: median of episodes 13-15
PETS_SOURCE = "BENCHMARKS.md section pets_variants, row `default` (2026-12-18)"
WINDOW = 3  # episodes whose mean return must reach the target


def rows(run: Path) -> list[dict]:
    path = run / "metrics.csv"
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return [{k: float(v) if v not in ("", None) else float("nan") for k, v in r.items()}
                for r in csv.DictReader(f)]  # fmt: skip


def reached(rs: list[dict], target: float) -> int | None:
    """The env steps at the end of the first window of episodes whose mean return is at least
    ``target``, or None."""
    for i in range(WINDOW, len(rs) + 1):
        if sum(r["return"] for r in rs[i - WINDOW : i]) / WINDOW >= target:
            return int(rs[i - 1]["env_steps"])
    return None


def best_window(rs: list[dict]) -> float:
    """The best mean return of ``WINDOW`` consecutive episodes (NaN with fewer)."""
    means = [sum(r["return"] for r in rs[i - WINDOW : i]) / WINDOW
             for i in range(WINDOW, len(rs) + 1)]  # fmt: skip
    return max(means) if means else float("nan")


def train(horizon: int, seed: int, steps: int, chunk: int, target: float) -> None:
    from mbrax.cli import main

    run = OUT / f"h{horizon}-seed{seed}"
    while True:
        rs = rows(run)
        have = int(rs[-1]["env_steps"]) if rs else 0
        if have >= steps or reached(rs, target) is not None:
            return
        nxt = min(steps, (have // chunk + 1) * chunk)
        if (run / "config.json").exists():
            argv = ["train", "mpq", "--resume", str(run), "--steps", str(nxt), "--quiet"]
        else:
            argv = ["train", "mpq", "--horizon", str(horizon), "--seed", str(seed), "--steps",
                    str(nxt), "--out", str(run), "--quiet"]  # fmt: skip
        t = time.perf_counter()
        if main(argv) != 0:
            raise SystemExit(f"mpq_cartpole: {' '.join(argv)} failed")
        rs = rows(run)
        last = ", ".join(f"{r['return']:.0f}" for r in rs[-5:])
        print(f"  h{horizon}: {int(rs[-1]['env_steps'])} env steps, last returns {last} "
              f"({time.perf_counter() - t:.0f} s)", flush=True)  # fmt: skip


def time_compute(run: Path, seed: int) -> dict:
    """ms per step of PETS's planner (horizon 25) and of the run's MPQ planner, one episode
    each after compiling, in turns, through the run's final ensemble; then ms per env step of
    MPQ's Q learning (one episode's rounds, after compiling, over the episode's steps)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mbrax import tasks
    from mbrax.algos.mpq import MPQ
    from mbrax.algos.pets import PETS, PETSConfig
    from mbrax.cli.mpq import _identity, _stored_args
    from mbrax.runs.checkpoint import config_hash
    from mbrax.runs.runner import restore_state

    task = tasks.make("cartpole-swingup")
    mpq = MPQ(task, _stored_args(run).mpq, seed=seed)
    stored = json.loads((run / "config.json").read_text())
    state, _ = restore_state(run, config_hash(_identity(stored)), mpq.state, warn=lambda m: None)
    mpq.state = state
    pets = PETS(task, PETSConfig(), seed=seed)
    pets.set_model(state.params, np.asarray(state.elites))
    lam = mpq.lam_at(int(state.episode))
    mpq_run = mpq.episode_fn(False)
    pets_run = pets._jax_episode_fn(False)

    def one_mpq(k):
        ep = mpq_run(
            state.params, state.elites, state.critic, jnp.float32(lam), k, 0, state.policy
        )  # a run with a policy share plans with its candidates
        return jax.block_until_ready(ep.transitions.reward)

    def one_pets(k):
        ep = pets_run(pets.params, pets.elites, k, jnp.int32(0), None)
        return jax.block_until_ready(ep.transitions.reward)

    keys = jax.random.split(jax.random.PRNGKey(seed + 100), 5)
    one_mpq(keys[0]), one_pets(keys[0])  # compile
    t_mpq, t_pets = [], []
    for k in keys[1:3]:
        for fn, acc in ((one_mpq, t_mpq), (one_pets, t_pets)):
            t = time.perf_counter()
            fn(k)
            acc.append(time.perf_counter() - t)
    n = task.spec.episode_len
    mpq.update_q(lam)  # compile
    t = time.perf_counter()
    mpq.update_q(lam)  # the Q learning after one episode: its rounds of targets and steps
    q_ms = 1e3 * (time.perf_counter() - t) / n
    return {"mpq_plan_ms": 1e3 * min(t_mpq) / n, "pets_plan_ms": 1e3 * min(t_pets) / n,
            "mpq_q_ms": q_ms}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizons", type=int, nargs="+", default=[8, 4, 12])
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--chunk", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--share", type=float, default=0.95)
    ap.add_argument("--report-only", action="store_true",
                    help="train nothing more: report the runs as they stand")  # fmt: skip
    args = ap.parse_args()
    if min(args.horizons) < 1 or args.steps % 200 or args.chunk % 200 or args.chunk <= 0:
        print("mpq_cartpole: horizons must be >= 1, --steps and --chunk multiples of 200",
              file=sys.stderr)  # fmt: skip
        sys.exit(2)
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(OUT.parent / "jax_cache"))
    OUT.mkdir(parents=True, exist_ok=True)
    target = args.share * PETS_RETURN
    loads, results = [os.getloadavg()[0]], {}
    for h in args.horizons:
        run = OUT / f"h{h}-seed{args.seed}"
        if not args.report_only:
            train(h, args.seed, args.steps, args.chunk, target)
        elif not rows(run):
            continue
        loads.append(os.getloadavg()[0])
        timing_path = run / "timing.json"
        if not timing_path.exists():
            timing_path.write_text(json.dumps(time_compute(run, args.seed)) + "\n")
        rs = rows(run)
        n = int(rs[-1]["env_steps"])
        mpc = [r for r in rs if r["lam"] == r["lam"]]  # the MPC episodes (lambda is set)
        results[h] = {
            "reached_at": reached(rs, target),
            "env_steps": n,
            "best_window": best_window(rs),
            "last_lam": mpc[-1]["lam"] if mpc else float("nan"),
            "returns": [r["return"] for r in rs],
            "plan_ms_run": sum(r["plan_ms"] for r in mpc) / max(len(mpc), 1),
            "q_ms_per_step": 1e3 * sum(r["q_s"] for r in rs) / n,
            "fit_ms_per_step": 1e3 * sum(r["fit_s"] for r in rs) / n,
            "wall_s": rs[-1]["wall_s"],
            **json.loads(timing_path.read_text()),
        }
        print(f"h{h}: {results[h]['reached_at']} ({results[h]['env_steps']} steps, best window "
              f"{results[h]['best_window']:.1f})", flush=True)  # fmt: skip
    report(args, results, target, loads)


def report(args, results: dict, target: float, loads) -> None:
    ok = [h for h, r in results.items() if r["reached_at"] is not None]
    shortest = min(ok) if ok else None
    figures = [{"name": "shortest_horizon_reaching_pets", "value": shortest or float("nan"),
                "unit": "steps", "target": {"max": 8}}]  # fmt: skip
    for h, r in sorted(results.items()):
        figures += [
            {"name": f"h{h}_best_window_return", "value": r["best_window"], "unit": "return"},
            {"name": f"h{h}_env_steps_to_target", "value": r["reached_at"] or float("nan"),
             "unit": "env steps"},
            {"name": f"h{h}_plan_ms", "value": r["mpq_plan_ms"], "unit": "ms"},
            {"name": f"h{h}_pets_plan_ms", "value": r["pets_plan_ms"], "unit": "ms"},
            {"name": f"h{h}_q_ms_per_env_step", "value": r["q_ms_per_step"], "unit": "ms"},
        ]  # fmt: skip
    write_results("mpq_cartpole", figures, {"pets_return": PETS_RETURN, "target": target,
                                            "seed": args.seed, "runs": results})  # fmt: skip
    busy = " (other jobs shared the cores: times are inflated)" if loaded(loads) else ""
    hs = " ".join(map(str, args.horizons))
    cmd = f"`.venv/bin/python benchmarks/mpq_cartpole.py --horizons {hs} --steps {args.steps}`"
    lines = [
        "## MPQ(lambda) on cartpole-swingup: short horizons against PETS at horizon 25",
        "",
        f"Machine: {machine()}; {time.strftime('%Y-%m-%d')}; {cmd}{busy}.",
        "",
        f"`mbrax train mpq --horizon H` with the MPQConfig defaults (the PETS ensemble 5 x 128 x "
        f"3; MPPI, 200 samples x 2 iterations; twin 128 x 128 critics); a run stops once the "
        f"mean of {WINDOW} consecutive episodes reaches {args.share:.0%} of PETS's return at "
        f"horizon 25, {PETS_RETURN} ({PETS_SOURCE}: the same config as `mbrax train pets`), "
        f"i.e. {target:.1f}, or at {args.steps} env steps (200 per episode). Planning ms per "
        "step: one episode of each planner after compiling, in turns, through the run's final "
        "ensemble (PETS: iCEM 160 x 3 at horizon 25, 5 particles), and MPQ's Q learning after "
        "one episode (8 rounds of 2048 soft targets computed by the planner and 100 Adam steps) "
        "over its 200 steps, all measured together at the end; the run's own Q learning and "
        "fits per env step (under the load of the moment) beside them.",
        "",
        "| horizon | env steps to the target | best mean of 3 episodes | env steps run | "
        "MPQ plan ms/step | PETS (H 25) plan ms/step | MPQ Q learning ms/env step | "
        "MPQ plan + Q ms/env step | run: Q learning, fit ms/env step | run wall s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for h, r in sorted(results.items()):
        if r["reached_at"] is not None:
            got = str(r["reached_at"])
        else:
            got = "not reached" if r["env_steps"] >= args.steps else "(stopped early)"
        both = r["mpq_plan_ms"] + r["mpq_q_ms"]
        lines.append(f"| {h} | {got} | {r['best_window']:.1f} | {r['env_steps']} | "
                     f"{r['mpq_plan_ms']:.1f} | {r['pets_plan_ms']:.1f} | {r['mpq_q_ms']:.1f} | "
                     f"{both:.1f} | {r['q_ms_per_step']:.0f}, {r['fit_ms_per_step']:.0f} | "
                     f"{r['wall_s']:.0f} |")  # fmt: skip
    lines += ["", f"- Shortest horizon reaching PETS's return: **{shortest or 'none'}** "
              "(target: 8 or less)."]  # fmt: skip
    for h, r in sorted(results.items()):
        rets = ", ".join(f"{v:.0f}" for v in r["returns"])
        lines.append(f"- Horizon {h}, returns by episode: {rets}.")
    update_section("mpq_cartpole", "\n".join(lines))


if __name__ == "__main__":
    main()
