"""Where one planning call of the ``make run`` default spends its time, piece by piece.

    .venv/bin/python benchmarks/profile_planning.py [--against COMMIT] [--rounds 7] [--ops]
                                                    [--write]

The planner is the one ``benchmarks/planning_vs_mbrl.py`` times against mbrl-lib: iCEM with
``PETSConfig()``'s sizes (population 160 decaying by 1.25, 3 iterations, 16 elites, horizon 25)
through a random-weight Gaussian ensemble of 5 members of 3 x 128 SiLU units, TS-infinity with
5 particles, obs 5, action 1. Every unit is jitted, called twice to warm up, then timed for
``--rounds`` interleaved rounds of 5 calls (medians over rounds; each call ended with
``block_until_ready``), in wall time and in the process's CPU time (user + system, all
threads): on shared cores the wall time follows the load, the CPU time much less.

Units:

* ``plan``: one planning call, the action brought to the host (what an MPC step pays);
* ``plan@COMMIT`` (``--against``): the same with ``rollout.py``, ``models/ensemble.py`` and the
  sampling planners (``planners/icem.py``, ``planners/_common.py``) as they were at COMMIT,
  side by side in this process, with the largest difference of the plans and returns;
* ``objective N``: the objective alone on the N candidates of each iteration (165, 133, 108:
  the kept elites and, in the last, the mean included) and on the one re-evaluated plan;
* ``ensemble step x25``: 25 steps of the members' predictions on 165 rows each, the noise
  added (the objective's model work without its rewards and bookkeeping); ``mlp x25``: the
  networks alone (4 matmuls, 3 SiLU); ``mlp linear x25``: the same without the activations;
* ``colored noise``, ``refit``: iCEM's noise for all iterations, one top-k and refit.

``--ops`` adds XLA's own per-operation times of the objective on 165 candidates
(``jax.profiler``), summed over the calls, the largest first.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import glob
import importlib.util
import os
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

import mbrax.models.ensemble as ensemble_now
import mbrax.rollout as rollout_now
from _report import ROOT, loaded, machine, update_section, write_results
from _timing import interleaved
from mbrax.planners._common import refit_elites
from planning_vs_mbrl import configs, reward

icem_now = importlib.import_module("mbrax.planners.icem")  # the package exports its function

C = configs()["make_run_default"]
SIZES = (165, 133, 108, 1)  # candidates evaluated per iteration and the re-evaluated plan


def modules_at(commit: str):
    """(rollout, ensemble, icem) as they were at ``commit``, loaded beside today's."""
    tmp = tempfile.mkdtemp(prefix="mbrax_at_")
    paths = {
        "rollout": "src/mbrax/rollout.py",
        "ensemble": "src/mbrax/models/ensemble.py",
        "common": "src/mbrax/planners/_common.py",
        "icem": "src/mbrax/planners/icem.py",
    }
    mods = {}
    for name, path in paths.items():
        src = subprocess.check_output(["git", "show", f"{commit}:{path}"], cwd=ROOT, text=True)
        if name == "icem":  # the planner at that commit uses its own helpers
            src = src.replace("from mbrax.planners._common import", "from _at_common import")
        file = os.path.join(tmp, f"_at_{name}.py")
        with open(file, "w") as f:
            f.write(src)
        spec = importlib.util.spec_from_file_location(f"_at_{name}", file)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[f"_at_{name}"] = mod
        spec.loader.exec_module(mod)
        mods[name] = mod
    return mods["rollout"], mods["ensemble"], mods["icem"]


def model_and_params(ens):
    cfg = ens.ModelConfig(kind="gaussian", members=C["members"], hidden=(C["hidden"],) * 3)
    model = ens.make_model(cfg, C["obs_dim"], C["act_dim"])
    params = ensemble_now.make_model(
        ensemble_now.ModelConfig(kind="gaussian", members=C["members"], hidden=cfg.hidden),
        C["obs_dim"],
        C["act_dim"],
    ).init(jax.random.PRNGKey(0))
    # a trained-like spread of the log-variance bounds, so the soft bounds are exercised
    return model, params.replace(max_logvar=params.max_logvar - 1.0,
                                 min_logvar=params.min_logvar + 2.0)  # fmt: skip


def plan_unit(rollout, ens, icem_mod):
    model, params = model_and_params(ens)
    planner = icem_mod.icem(horizon=C["horizon"], low=[-1.0], high=[1.0],
                            population=C["population"], elites=C["elites"],
                            iterations=C["iterations"], momentum=C["alpha"], beta=C["beta"],
                            decay=C["decay"], keep_elites=C["keep_elites"])  # fmt: skip
    obs = jnp.full((C["obs_dim"],), 0.1, jnp.float32)

    @jax.jit
    def act(params, state, key, obs):
        objective = rollout.model_objective(model, params, obs, reward_fn=reward,
                                            method="tsinf", particles=C["particles"])  # fmt: skip
        seq, state, info = planner.plan(state, key, obs, objective)
        return seq, state, info.best_return

    box = {"state": planner.init(), "key": jax.random.PRNGKey(1)}

    def call():
        box["key"], k = jax.random.split(box["key"])
        seq, box["state"], best = act(params, box["state"], k, obs)
        np.asarray(seq[0])  # the action reaches the host, as it must to be applied
        return seq, best

    return call


def objective_unit(n):
    model, params = model_and_params(ensemble_now)
    obs = jnp.full((C["obs_dim"],), 0.1, jnp.float32)
    acts = jax.random.uniform(jax.random.PRNGKey(3), (n, C["horizon"], 1), minval=-1, maxval=1)

    @jax.jit
    def f(params, key, acts):
        return rollout_now.model_objective(model, params, obs, reward_fn=reward, method="tsinf",
                                           particles=C["particles"])(key, acts)  # fmt: skip

    return lambda: f(params, jax.random.PRNGKey(4), acts)


def model_units(rows=165):
    """25 steps of the ensemble on [members, rows]: the whole prediction with its noise, the
    networks alone, and the networks without their activations."""
    model, params = model_and_params(ensemble_now)
    k, h, d = C["members"], C["horizon"], C["obs_dim"]
    o0 = jnp.full((k, rows, d), 0.1, jnp.float32)
    a = jnp.zeros((h, k, rows, 1), jnp.float32)
    z = jax.random.normal(jax.random.PRNGKey(1), (h, k, rows, d), jnp.float32)

    def rows_of(fn):  # fn(member params, o[D], a[A], z[D]) -> o'[D], over members and rows
        return jax.vmap(lambda p, o, a, z: jax.vmap(lambda *x: fn(p, *x))(o, a, z))

    def predict(p, o, a, z):
        out = model.predict(p, o, a)
        return out.mean + jnp.sqrt(out.var) * z

    def net(p, o, a, z):
        return o + p.net(jnp.concatenate([o, a]))[:d]

    def scan(step, params):
        @jax.jit
        def f(params, o0, a, z):
            return jax.lax.scan(lambda o, x: (rows_of(step)(params, o, *x), None), o0, (a, z))[0]

        return lambda: f(params, o0, a, z)

    linear = params.replace(net=dataclasses.replace(params.net, activation=lambda x: x))
    return {"ensemble step x25": scan(predict, params), "mlp x25": scan(net, params),
            "mlp linear x25": scan(net, linear)}  # fmt: skip


def planner_units():
    pop, decay, elites = C["population"], C["decay"], C["elites"]
    drawn = sum(min(pop, max(int(pop / decay**i), 2 * elites)) for i in range(C["iterations"]))
    noise = jax.jit(lambda k: icem_now.colored_noise(k, C["beta"], (drawn, C["horizon"], 1)))
    cands = jax.random.normal(jax.random.PRNGKey(0), (SIZES[0], C["horizon"], 1))
    scores = jax.random.normal(jax.random.PRNGKey(1), (SIZES[0],))
    mean, std = jnp.zeros((C["horizon"], 1)), jnp.ones((C["horizon"], 1))
    refit = jax.jit(lambda c, s, m, sd: refit_elites(c, s, C["elites"], m, sd, 0.1, 1e-3))
    return {"colored noise": lambda: noise(jax.random.PRNGKey(0)),
            "refit": lambda: refit(cands, scores, mean, std)}  # fmt: skip


def op_profile(calls=4, top=14):
    """XLA's per-operation times of the objective on 165 candidates, ms per call."""
    f = objective_unit(SIZES[0])
    jax.block_until_ready(f())
    out = tempfile.mkdtemp(prefix="mbrax_trace_")
    jax.profiler.start_trace(out)
    for _ in range(calls):
        jax.block_until_ready(f())
    jax.profiler.stop_trace()
    pd = jax.profiler.ProfileData.from_file(
        sorted(glob.glob(f"{out}/**/*.xplane.pb", recursive=True))[-1]
    )
    agg = collections.defaultdict(lambda: [0.0, 0])
    for plane in pd.planes:
        for line in plane.lines:
            if "XLAEigen" not in line.name:  # the threads that run the compiled program
                continue
            for ev in line.events:
                if ev.name.startswith(("ThunkExecutor", "while")):  # containers, not ops
                    continue
                agg[ev.name][0] += ev.duration_ns / 1e6 / calls
                agg[ev.name][1] += 1
    ranked = sorted(agg.items(), key=lambda kv: -kv[1][0])
    return [(name, ms, n // calls) for name, (ms, n) in ranked[:top]]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--against", default=None, help="a commit to time side by side")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--ops", action="store_true", help="XLA's per-operation profile")
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    load0 = os.getloadavg()
    units = {"plan": plan_unit(rollout_now, ensemble_now, icem_now)}
    diff = None
    if args.against:
        units[f"plan@{args.against}"] = plan_unit(*modules_at(args.against))
        (s_now, b_now), (s_at, b_at) = units["plan"](), units[f"plan@{args.against}"]()
        diff = (float(jnp.max(jnp.abs(s_now - s_at))), float(abs(b_now - b_at) / abs(b_at)))
        print(f"first plans: max |seq difference| {diff[0]:.3g}, best returns' relative "
              f"difference {diff[1]:.3g}")  # fmt: skip
    for n in SIZES:
        units[f"objective {n}"] = objective_unit(n)
    units |= model_units() | planner_units()
    wall, cpu = interleaved(units, args.rounds)
    load1 = os.getloadavg()
    med = {k: (float(np.median(wall[k])), float(np.median(cpu[k]))) for k in units}
    for k, (w, c) in med.items():
        print(f"{k:24s} wall {w:8.2f} ms   cpu {c:8.2f} ms", flush=True)
    ratio = None
    if args.against:
        at = f"plan@{args.against}"
        ratio = [float(np.median(np.array(t[at]) / np.array(t["plan"]))) for t in (wall, cpu)]
        print(f"plan@{args.against} / plan: wall {ratio[0]:.2f}x, cpu {ratio[1]:.2f}x")
    ops = op_profile() if args.ops else None
    if ops:
        for name, ms, n in ops:
            print(f"  {name:32s} {ms:8.2f} ms per call ({n} per call)")
    if not args.write:
        return
    write_results("profile_planning", [
        {"name": f"{k.replace(' ', '_')}_ms", "value": med[k][0], "unit": "ms"} for k in units
    ], {"cpu_ms": {k: med[k][1] for k in units}, "against": args.against,
        "speedup_vs_against": ratio, "difference": diff, "ops": ops,
        "load_avg_before": load0, "load_avg_after": load1})  # fmt: skip
    lines = [
        "## Profile of one `make run` default planning call",
        "",
        f"Machine: {machine()}. Date: {time.strftime('%Y-%m-%d')}. Command: "
        f"`.venv/bin/python benchmarks/profile_planning.py --rounds {args.rounds}"
        + (f" --against {args.against}" if args.against else "")
        + (" --ops" if args.ops else "")
        + " --write`. Load average (1, 5, 15 min) before: "
        + ", ".join(f"{x:.2f}" for x in load0)
        + "; after: "
        + ", ".join(f"{x:.2f}" for x in load1)
        + (
            "; other jobs shared the 2 cores, so wall times are inflated and CPU times are the "
            "steadier figure."
            if loaded([load0[0], load1[0]])
            else "."
        ),  # fmt: skip
        "",
        "iCEM pop 160 (decay 1.25), 3 iterations, 16 elites, H 25, TS-inf with 5 particles, "
        "Gaussian ensemble 5 x 3 x 128 SiLU, obs 5, act 1 (the planner of "
        "`planning_vs_mbrl.py`'s `make_run_default`). Medians over interleaved rounds of 5 "
        "calls; CPU = the process's user + system time per call (all threads).",
        "",
        "| unit | wall ms | CPU ms |",
        "|---|---|---|",
    ]
    lines += [f"| {k} | {w:.2f} | {c:.2f} |" for k, (w, c) in med.items()]
    if ratio:
        lines += [
            "",
            f"`plan@{args.against}` over `plan`, median of per-round ratios: wall "
            f"{ratio[0]:.2f}x, CPU {ratio[1]:.2f}x; first plans differ by at most "
            f"{diff[0]:.3g} in any action, best returns by {diff[1]:.2g} relative.",
        ]
    if ops:
        lines += ["", "XLA's per-operation time in the objective on 165 candidates "
                      "(`jax.profiler`, ms per call, under the profiler's own overhead): "
                  + "; ".join(f"`{n}` {ms:.2f} ({c}x)" for n, ms, c in ops) + "."]  # fmt: skip
    update_section("profile_planning", "\n".join(lines))


if __name__ == "__main__":
    main()
