"""First-call compile time and peak memory of each default planner.

    .venv/bin/python benchmarks/compile_memory.py [--write]
    .venv/bin/python benchmarks/compile_memory.py --before REV [--repeats 5] [--write]

Each configuration runs in a fresh subprocess (so no cache from another configuration helps):
build the planner of the ``make run`` default config (``PETSConfig()`` on cartpole-swingup, its
ensemble, particles and propagation, through ``model_objective``) with only the planner name
changed, then time ``jax.jit(plan).lower(...)`` (trace), ``.compile()`` (XLA) and the first and
a later call; read XLA's ``memory_analysis()`` of the compiled executable (arguments, outputs,
temporaries) and the process's RSS high-water mark (``resource.getrusage``) after the calls,
against the high-water mark before building anything. PETS-size CEM (5x4x200 ensemble, obs 17,
action 6, population 500, horizon 30, 5 iterations, 20 particles) is added for memory.

Target: first call (trace + compile + run) at most 3 s for each default planner.

With ``--before REV`` the same children run on the source tree of git revision REV (a worktree
under benchmarks/out/) and on this tree, taking turns (old then new, then new then old, ...), and
the table gives each figure's median for both and their ratio: a change's effect on trace,
compile and planning-call time, measured side by side. A later call is the median of 20 calls.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

import numpy as np

CONFIGS = ("random", "cem", "icem", "mppi", "pets_size_cem")


def child(name: str) -> dict:
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    import jax
    import jax.numpy as jnp

    from mbrax import tasks
    from mbrax.algos.pets import PETSConfig, build_planner
    from mbrax.models.ensemble import ModelConfig, make_model
    from mbrax.planners import cem
    from mbrax.rollout import model_objective

    rss_import = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if name == "pets_size_cem":
        mcfg = ModelConfig(members=5, hidden=(200,) * 4)
        obs_dim, act_dim, particles = 17, 6, 20
        planner = cem(horizon=30, low=[-1.0] * 6, high=[1.0] * 6, population=500, elites=50,
                      iterations=5)  # fmt: skip

        def reward_fn(o, a, o2):
            return -jnp.sum(o2**2) - 0.1 * jnp.sum(a**2)

        terminated_fn, method = None, "tsinf"
    else:
        pcfg = PETSConfig()
        task = tasks.make("cartpole-swingup")
        particles = getattr(pcfg, "n_particles", pcfg.particles)  # (older trees: an int)
        mcfg, method = pcfg.ensemble, pcfg.propagation
        obs_dim, act_dim = task.spec.obs_dim, task.spec.act_dim
        planner = build_planner(pcfg.planner.__class__(**{**pcfg.planner.__dict__,
                                                          "name": name}), task.spec)  # fmt: skip
        reward_fn, terminated_fn = task.reward, task.terminated
    model = make_model(mcfg, obs_dim, act_dim)

    def plan(params, state, key, obs):
        objective = model_objective(model, params, obs, reward_fn=reward_fn,
                                    terminated_fn=terminated_fn, method=method,
                                    particles=particles)  # fmt: skip
        seq, state, info = planner.plan(state, key, obs, objective)
        return seq[0], state, info.best_return

    params = model.init(jax.random.PRNGKey(0))
    args = (params, planner.init(), jax.random.PRNGKey(1), jnp.zeros(obs_dim, jnp.float32))
    jax.block_until_ready(args)
    t0 = time.perf_counter()
    lowered = jax.jit(plan).lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    t3 = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    t4 = time.perf_counter()
    later = []
    for _ in range(20):
        t = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        later.append(time.perf_counter() - t)
    mem = compiled.memory_analysis()
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"name": name, "trace_s": t1 - t0, "compile_s": t2 - t1, "first_run_s": t3 - t2,
            "first_call_s": t3 - t0, "later_call_s": t4 - t3,
            "median_call_s": float(np.median(later)),
            "argument_mb": mem.argument_size_in_bytes / 2**20,
            "output_mb": mem.output_size_in_bytes / 2**20,
            "temp_mb": mem.temp_size_in_bytes / 2**20,
            "rss_peak_mb": rss, "rss_after_import_mb": rss_import,
            "rss_start_mb": rss0}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--write", action="store_true")
    ap.add_argument("--repeats", type=int, default=3, help="fresh processes per configuration")
    ap.add_argument("--child", choices=CONFIGS, help=argparse.SUPPRESS)
    ap.add_argument("--before", help="also run on the source of this git revision, in turns")
    ap.add_argument("--configs", nargs="+", choices=CONFIGS, default=list(CONFIGS),
                    help="with --before: the configurations to run")  # fmt: skip
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args.child)), flush=True)
        return
    if args.before:
        before_after(args)
        return
    from _report import machine, update_section, write_results

    load0 = os.getloadavg()
    runs = {name: [] for name in CONFIGS}
    for _ in range(args.repeats):  # the configurations take turns, each a fresh process
        for name in CONFIGS:
            out = subprocess.run([sys.executable, __file__, "--child", name],
                                 capture_output=True, text=True, check=True)  # fmt: skip
            runs[name].append(json.loads(out.stdout.strip().splitlines()[-1]))
    rows = []
    for name in CONFIGS:
        r = {k: float(np.median([x[k] for x in runs[name]])) for k in runs[name][0]
             if k != "name"}  # fmt: skip
        r["name"] = name
        r["first_call_range_s"] = [min(x["first_call_s"] for x in runs[name]),
                                   max(x["first_call_s"] for x in runs[name])]  # fmt: skip
        rows.append(r)
        print(f"{name}: trace {r['trace_s']:.2f} s, compile {r['compile_s']:.2f} s, first call "
              f"{r['first_call_s']:.2f} s, later call {r['later_call_s'] * 1e3:.1f} ms, temp "
              f"{r['temp_mb']:.1f} MB, RSS peak {r['rss_peak_mb']:.0f} MB "
              f"(after import {r['rss_after_import_mb']:.0f} MB)", flush=True)  # fmt: skip
    load1 = os.getloadavg()
    if not args.write:
        return
    figures = []
    for r in rows:
        n = r["name"]
        if n != "pets_size_cem":
            figures.append({"name": f"{n}_first_call_s", "value": r["first_call_s"], "unit": "s",
                            "target": {"max": 3.0}})  # fmt: skip
            figures.append({"name": f"{n}_compile_s", "value": r["compile_s"], "unit": "s"})
        figures.append({"name": f"{n}_xla_temp_mb", "value": r["temp_mb"], "unit": "MB"})
        figures.append({"name": f"{n}_rss_peak_mb", "value": r["rss_peak_mb"], "unit": "MB"})
    write_results("compile_memory", figures, {"runs": runs, "medians": rows,
                                              "load_avg_before": load0,
                                              "load_avg_after": load1})  # fmt: skip
    lines = [
        "## Compile time and memory of the default planners",
        "",
        f"Machine: {machine()}. Date: {time.strftime('%Y-%m-%d')}. Command: "
        f"`.venv/bin/python benchmarks/compile_memory.py --repeats {args.repeats} --write`. "
        "Load average (1, 5, 15 min) "
        f"before: {', '.join(f'{x:.2f}' for x in load0)}; after: "
        f"{', '.join(f'{x:.2f}' for x in load1)} (compile times are wall clock and grow with "
        "the load).",
        "",
        f"Each row is the median of {args.repeats} fresh processes (the configurations taking "
        "turns; the range of the first call in brackets): the `make run` default config "
        "(`PETSConfig()` on cartpole-swingup, through `model_objective`) with the planner "
        "swapped, and PETS-size "
        "CEM for memory. First call = trace + XLA compile + first run (target <= 3 s). XLA "
        "temp = the executable's scratch memory (`memory_analysis()`); RSS peak = the "
        "process's high-water mark after two calls (`getrusage`), RSS after import = after "
        "importing jax and mbrax, before building anything.",
        "",
        "| planner | trace s | compile s | first call s | later call ms | XLA temp MB | "
        "RSS after import MB | RSS peak MB |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ok = "" if r["name"] == "pets_size_cem" else (
            " (met)" if r["first_call_s"] <= 3.0 else " (not met)")  # fmt: skip
        lines.append(f"| {r['name']} | {r['trace_s']:.2f} | {r['compile_s']:.2f} | "
                     f"{r['first_call_s']:.2f}{ok} [{r['first_call_range_s'][0]:.2f}-"
                     f"{r['first_call_range_s'][1]:.2f}] | {r['later_call_s'] * 1e3:.1f} | "
                     f"{r['temp_mb']:.1f} | {r['rss_after_import_mb']:.0f} | "
                     f"{r['rss_peak_mb']:.0f} |")  # fmt: skip
    lines += ["", "No recompilation after the first episode is asserted by "
              "`tests/planners/test_compile.py` (a `jax.monitoring` listener counts XLA "
              "compilations: zero in a second planning episode for each default planner, and in "
              "a second PETS episode with a refit model)."]  # fmt: skip
    update_section("compile_memory", "\n".join(lines))


def run_child(name: str, src: str | None) -> dict:
    env = dict(os.environ)
    if src is not None:
        env["PYTHONPATH"] = src
    out = subprocess.run([sys.executable, __file__, "--child", name], capture_output=True,
                         text=True, check=True, env=env)  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])


FIGURES = (("trace_s", "trace s", 1.0), ("compile_s", "compile s", 1.0),
           ("first_call_s", "first call s", 1.0), ("median_call_s", "call ms", 1e3))  # fmt: skip


def before_after(args) -> None:
    """Every configuration on REV's tree and on this one, in turns; medians and ratios."""
    import subprocess as sp

    from _report import git_rev, machine, update_section, write_results
    from pets_variants import source_of

    rev = sp.check_output(["git", "rev-parse", "--short", args.before], text=True).strip()
    old_src = str(source_of(rev))
    load0, t0 = os.getloadavg(), time.time()
    configs = args.configs
    runs = {(n, side): [] for n in configs for side in ("old", "new")}
    for i in range(args.repeats):
        for name in configs:
            order = ("old", "new") if i % 2 == 0 else ("new", "old")
            for side in order:
                runs[name, side].append(run_child(name, old_src if side == "old" else None))
        print(f"round {i + 1}/{args.repeats} done", flush=True)
    load1 = os.getloadavg()
    med = {k: {f: float(np.median([x[f] for x in v])) for f, _, _ in FIGURES}
           for k, v in runs.items()}  # fmt: skip
    head = " | ".join(f"{label} old | new | ratio" for _, label, _ in FIGURES)
    lines = [
        "## Compile time and planning latency, before and after a change",
        "",
        f"Machine: {machine()}. Date: {time.strftime('%Y-%m-%d')}. Command: "
        f"`.venv/bin/python benchmarks/compile_memory.py --before {rev} --repeats "
        f"{args.repeats} --configs {' '.join(configs)}{' --write' if args.write else ''}` at "
        f"{git_rev()} "
        f"({(time.time() - t0) / 60:.0f} min). Load average (1, 5, 15 min) before: "
        f"{', '.join(f'{x:.2f}' for x in load0)}; after: "
        f"{', '.join(f'{x:.2f}' for x in load1)}.",
        "",
        f"Medians of {args.repeats} fresh processes per configuration and tree, the trees "
        "taking turns: the `make run` default config's planner (`PETSConfig()` on "
        "cartpole-swingup through `model_objective`, planner swapped) and PETS-size CEM. Call "
        "ms = the median of 20 calls after the first (one planning call, the control latency). "
        "Ratio = new / old.",
        "",
        f"| planner | {head} |",
        "|---|" + "---|" * (3 * len(FIGURES)),
    ]
    figures = []
    for name in configs:
        cells = []
        for f, _, scale in FIGURES:
            o, n = med[name, "old"][f], med[name, "new"][f]
            cells.append(f"{o * scale:.2f} | {n * scale:.2f} | {n / o:.2f}")
            figures.append({"name": f"{name}/{f}_ratio", "value": n / o, "unit": "ratio"})
        lines.append(f"| {name} | {' | '.join(cells)} |")
    text = "\n".join(lines)
    print(text)
    if args.write:
        raw = {f"{n}/{side}": v for (n, side), v in runs.items()}
        write_results("compile_before_after", figures, {"runs": raw, "before": rev})
        update_section("compile_before_after", text)


if __name__ == "__main__":
    main()
