"""The memory and speed of ``rollout.propagate``'s aleatoric noise: drawn up front or step by step.

    .venv/bin/python benchmarks/rollout_noise_memory.py [--rounds 15] [--write]

``propagate`` draws the horizon's noise before its loop while that noise (``H * N * P * D``
floats for TS-inf) is at most ``rollout.NOISE_UP_FRONT_MAX_BYTES``, else each step's inside the
loop from the same keys (bit-identical results). Every configuration is compiled three ways,
through ``model_objective``'s ``noise_max_bytes``: ``inf`` (always up front: the code before the
threshold, the reference), the default (the threshold), and ``0`` (always in the loop), and XLA's
scratch memory of the executable is read (``memory_analysis().temp_size_in_bytes``). Each
up-front and in-loop pair is also run once and its outputs compared for bit equality.

Configurations (random-weight models: neither memory nor speed depends on the weights):

* ``make run default``: ``PETSConfig()`` on cartpole-swingup (iCEM, horizon 25, population 160,
  3 iterations; 5 Gaussian members of 3 x 128, TS-inf with 5 particles; obs 5), as
  ``compile_memory.py`` builds it;
* ``PETS size``: ``compile_memory.py``'s PETS-size CEM (population 500, horizon 30, 5
  iterations, 20 particles, 5 Gaussian members of 4 x 200, obs 17, action 6);
* ``... B = 64``: the same planner vmapped over 64 start states by ``planners.batch.batched``
  (``benchmarks/batched_planning.py``), compiled only for the PETS size.

Timing: one planning call of the ``make run`` default, the three variants taking turns in the
same process (``_timing.interleaved``: ``--rounds`` rounds of 5 calls each, medians of the
rounds, wall and CPU time); and, with ``--pets-rounds`` > 0, the PETS size up front against in
the loop.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import time
from datetime import date

import jax
import jax.numpy as jnp
import numpy as np

from _report import git_rev, loaded, machine, update_section, write_results
from _timing import interleaved
from mbrax import rollout, tasks
from mbrax.algos.pets import PETSConfig
from mbrax.models.ensemble import ModelConfig, make_model
from mbrax.planners import cem
from mbrax.planners.batch import batched, init_batch
from mbrax.planners.config import build_planner
from mbrax.rollout import model_objective

VARIANTS = {"up front (inf)": float("inf"), "threshold (default)": None, "in loop (0)": 0.0}


def setup(name: str):
    """(model, planner, method, particles, reward_fn, terminated_fn, obs_dim)."""
    if name == "pets":
        model = make_model(ModelConfig(members=5, hidden=(200,) * 4), 17, 6)
        planner = cem(horizon=30, low=[-1.0] * 6, high=[1.0] * 6, population=500, elites=50,
                      iterations=5)  # fmt: skip
        reward_fn = lambda o, a, o2: -jnp.sum(o2**2) - 0.1 * jnp.sum(a**2)
        return model, planner, "tsinf", 20, reward_fn, None, 17
    pcfg, task = PETSConfig(), tasks.make("cartpole-swingup")
    model = make_model(pcfg.ensemble, task.spec.obs_dim, task.spec.act_dim)
    planner = build_planner(pcfg.planner, task.spec)
    return (model, planner, pcfg.propagation, pcfg.n_particles, task.reward, task.terminated,
            task.spec.obs_dim)  # fmt: skip


def programs(name: str, batch: int | None):
    """{variant: (compiled plan, args)} for the configuration, batched over ``batch`` starts."""
    model, planner, method, particles, reward_fn, terminated_fn, obs_dim = setup(name)
    params = model.init(jax.random.PRNGKey(0))
    out = {}
    for label, limit in VARIANTS.items():

        def objective_of(obs, limit=limit):
            return model_objective(model, params, obs, reward_fn=reward_fn,
                                   terminated_fn=terminated_fn, method=method,
                                   particles=particles, noise_max_bytes=limit)  # fmt: skip

        if batch is None:

            def plan(state, key, obs, objective_of=objective_of):  # fmt: skip
                seq, state, info = planner.plan(state, key, obs, objective_of(obs))
                return seq, info.best_return

            obs = 0.1 * jax.random.normal(jax.random.PRNGKey(3), (obs_dim,))
            args = (planner.init(), jax.random.PRNGKey(1), obs)
        else:
            many = batched(planner, objective_of)

            def plan(states, keys, obs, many=many):  # fmt: skip
                seqs, _, infos = many(states, keys, obs)
                return seqs, infos.best_return

            obs = 0.1 * jax.random.normal(jax.random.PRNGKey(3), (batch, obs_dim))
            args = (init_batch(planner, batch), jax.random.split(jax.random.PRNGKey(1), batch),
                    obs)  # fmt: skip
        t0 = time.perf_counter()
        compiled = jax.jit(plan).lower(*args).compile()
        out[label] = (compiled, args, time.perf_counter() - t0)
    return out, (method, particles, obs_dim, planner)


def noise_mb(name: str, batch: int | None) -> float:
    """The horizon's TS-inf noise as the loop reads it, [H, N * P, D] float32, in MB."""
    h, n, p, d = (30, 500, 20, 17) if name == "pets" else (25, 160, 5, 5)
    return h * n * p * d * 4 * (batch or 1) / 2**20


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=15, help="timing rounds of the default")
    ap.add_argument("--pets-rounds", type=int, default=3, help="timing rounds, PETS size")
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    load0 = os.getloadavg()
    configs = [("make run default", "default", None, True),
               ("PETS size", "pets", None, args.pets_rounds > 0),
               ("make run default, B = 64", "default", 64, True),
               ("PETS size, B = 64", "pets", 64, False)]  # fmt: skip
    rows, timing = [], {}
    for label, name, batch, run in configs:
        progs, _ = programs(name, batch)
        temp = {v: c.memory_analysis().temp_size_in_bytes / 2**20 for v, (c, _, _) in progs.items()}
        same = None
        if run:  # up front against in the loop: the same seqs and returns, bit for bit
            outs = {v: jax.block_until_ready(c(*a)) for v, (c, a, _) in progs.items()}
            ref = outs["up front (inf)"]
            same = all(bool(np.array_equal(np.asarray(x), np.asarray(y)))
                       for o in outs.values() for x, y in zip(o, ref, strict=True))  # fmt: skip
        text = {v: c.as_text() for v, (c, _, _) in progs.items()}  # the optimised HLO
        default = text["threshold (default)"]
        path = {text["in loop (0)"]: "in loop", text["up front (inf)"]: "up front"}.get(
            default, "neither"
        )
        rows.append({"config": label, "noise_mb": noise_mb(name, batch), "temp_mb": temp,
                     "default_program": path,
                     "compile_s": {v: p[2] for v, p in progs.items()},
                     "bit_identical": same})  # fmt: skip
        print(label, {k: round(v, 1) for k, v in temp.items()}, "identical:", same,
              "default program:", path, flush=True)  # fmt: skip
        if label == "make run default" or (label == "PETS size" and args.pets_rounds > 0):
            fns = {v: (lambda c=c, a=a: c(*a)) for v, (c, a, _) in progs.items()}
            if label == "PETS size":
                fns.pop("threshold (default)")  # the same program as up front at this size
            rounds = args.rounds if label == "make run default" else args.pets_rounds
            wall, cpu = interleaved(fns, rounds, reps=5 if label == "make run default" else 1)
            timing[label] = {v: {"wall_ms": float(np.median(wall[v])),
                                 "cpu_ms": float(np.median(cpu[v])),
                                 "wall_ms_rounds": wall[v]} for v in fns}  # fmt: skip
            for v, t in timing[label].items():
                print(f"  {v}: {t['wall_ms']:.2f} ms wall, {t['cpu_ms']:.2f} ms CPU", flush=True)
        del progs
    load1 = os.getloadavg()
    cpu_model = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
    cpu_model = next((ln.split(":", 1)[1].strip() for ln in cpu_model.splitlines()
                      if ln.startswith("Model name")), "unknown")  # fmt: skip
    cmd = (f".venv/bin/python benchmarks/rollout_noise_memory.py --rounds {args.rounds} "
           f"--pets-rounds {args.pets_rounds}{' --write' if args.write else ''}")  # fmt: skip
    shared = loaded(load0) or loaded(load1)
    lines = [
        "## The memory of the aleatoric noise in `rollout.propagate`",
        "",
        f"Machine: {machine()} (lscpu model: {cpu_model}). The cores were shared with other "
        f"jobs{' (load average above 2.5)' if shared else ''}: load average (1, 5, 15 min) "
        f"before {', '.join(f'{x:.2f}' for x in load0)}, after "
        f"{', '.join(f'{x:.2f}' for x in load1)}. Date: {date.today().isoformat()}. Commit: "
        f"{git_rev()}. Command: `{cmd}`.",
        "",
        "`propagate` draws the horizon's noise before its loop while it is at most "
        f"`NOISE_UP_FRONT_MAX_BYTES` ({rollout.NOISE_UP_FRONT_MAX_BYTES / 2**20:.0f} MiB; "
        "under `planners.batch.batched` the whole batch's noise counts), else each step's in the "
        "loop from the same keys. Each configuration compiled three ways through "
        "`noise_max_bytes`: `inf` (always up front: the code before the threshold), the "
        "default, `0` (always in the loop). XLA temp = the executable's scratch memory "
        "(`memory_analysis().temp_size_in_bytes`), MB = 2^20 bytes. Noise = the TS-inf noise "
        "of the horizon as the loop reads it (H x N x P x D float32, times B). Identical = "
        "the plans and best returns of all three variants equal bit for bit (one call; PETS "
        "size at B = 64 compiled only). Default = the program the default threshold compiles to "
        "is the up-front or the in-loop one (their optimised HLO texts equal).",
        "",
        "| configuration | noise MB | XLA temp MB up front (inf) | default threshold | in loop "
        "(0) | default = | identical |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        t = r["temp_mb"]
        same = {None: "not run", True: "yes", False: "NO"}[r["bit_identical"]]
        cells = " | ".join(f"{t[v]:.1f}" for v in VARIANTS)
        lines.append(f"| {r['config']} | {r['noise_mb']:.1f} | {cells} | {r['default_program']} "
                     f"| {same} |")  # fmt: skip
    for label, tm in timing.items():
        n_rounds = args.rounds if label == "make run default" else args.pets_rounds
        reps = 5 if label == "make run default" else 1
        lines += ["", f"One planning call, {label}: medians of {n_rounds} interleaved rounds of "
                  f"{reps} call(s) per variant (`_timing.interleaved`), in the same process. On "
                  "shared cores the wall time follows the load: differences of a few per cent "
                  "are noise.", "", "| variant | wall ms | CPU ms | wall / up front |",
                  "|---|---|---|---|"]  # fmt: skip
        base = tm["up front (inf)"]["wall_ms"]
        for v, t in tm.items():
            lines.append(f"| {v} | {t['wall_ms']:.2f} | {t['cpu_ms']:.2f} | "
                         f"{t['wall_ms'] / base:.3f} |")  # fmt: skip
    text = "\n".join(lines)
    print(text)
    if args.write:
        figures = []
        for r in rows:
            slug = r["config"].replace(" ", "_").replace(",", "").replace("=", "").lower()
            for v, mb in r["temp_mb"].items():
                vs = v.split(" (")[0].replace(" ", "_")
                figures.append({"name": f"{slug}/xla_temp_mb_{vs}", "value": mb, "unit": "MB"})
        for label, tm in timing.items():
            slug = label.replace(" ", "_").lower()
            for v, t in tm.items():
                vs = v.split(" (")[0].replace(" ", "_")
                figures.append({"name": f"{slug}/plan_wall_ms_{vs}", "value": t["wall_ms"],
                                "unit": "ms"})  # fmt: skip
        write_results("rollout_noise_memory", figures, {"rows": rows, "timing": timing,
                                                        "load_avg_before": load0,
                                                        "load_avg_after": load1})  # fmt: skip
        update_section("rollout_noise_memory", text)


if __name__ == "__main__":
    main()
