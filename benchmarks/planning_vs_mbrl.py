"""Per-action planning latency of mbrax against mbrl-lib 0.2.0, measured alternately in one run.

    .venv/bin/python benchmarks/planning_vs_mbrl.py [--rounds 3] [--write]

mbrl-lib runs in its own interpreter (``.venv-peers``, made by ``make bench-peers``) as a
long-lived server (``benchmarks/peers/mbrl_lib_planning.py``) driven over stdin/stdout, so its
setup and warm-up, and mbrax's compile, are outside the timings. Each round times N planning
calls of mbrl-lib, then N of mbrax (the other side idles, blocked on its pipe, meanwhile); the
ratio is the median over rounds of mbrl-lib's mean latency over mbrax's in the same round.

Both sides plan the same problem: a Gaussian MLP ensemble (random weights) of the same size,
TS-infinity propagation with the same particles, the same optimizer settings, reward
``-sum(next_obs^2) - 0.1 sum(action^2)``, actions in [-1, 1], each call replanning from the
previous call's warm start (as in MPC). Configurations:

* PETS-size: 5 members, 4 hidden layers of 200 (SiLU), obs 17, action 6, CEM with population
  500, elite ratio 0.1 (50 elites), 5 iterations, horizon 30, momentum/alpha 0.1, 20 particles.
  Target: mbrax at least 2x faster.
* ``make run`` default: ``PETSConfig()`` sizes on cart-pole (obs 5, action 1): iCEM on both
  sides (mbrl-lib's ``ICEMOptimizer`` with the same population, decay, colored-noise exponent,
  kept elites and alpha), its ensemble and particles. Target: mbrax at least 1.8x faster (issue
  21; at equal work the lead is bounded by the ratio of XLA's to torch's matmul rate).

Threads: torch uses ``torch.set_num_threads(2)``; both processes are pinned to the same 2 cores
(``os.sched_setaffinity``), which on the 2-core benchmark machine are all of them.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import time

import jax
import jax.numpy as jnp
import numpy as np

from _report import ROOT, git_rev, loaded, machine, update_section, write_results
from mbrax.algos.pets import PETSConfig
from mbrax.models.ensemble import ModelConfig, make_model
from mbrax.planners import cem, icem
from mbrax.rollout import model_objective

PEER_PY = ROOT / ".venv-peers" / "bin" / "python"
PEER = ROOT / "benchmarks" / "peers" / "mbrl_lib_planning.py"


def reward(o, a, o2):
    del o
    return -jnp.sum(o2**2) - 0.1 * jnp.sum(a**2)


def configs():
    d = PETSConfig()
    p = d.planner
    return {
        "pets_size": dict(
            obs_dim=17,
            act_dim=6,
            members=5,
            hidden=200,
            layers=4,
            horizon=30,
            population=500,
            iterations=5,
            elites=50,
            alpha=0.1,
            particles=20,
            planner="cem",
            n_calls=2,
        ),  # fmt: skip
        "make_run_default": dict(
            obs_dim=5,
            act_dim=1,
            members=d.ensemble.members,
            hidden=d.ensemble.hidden[0],
            layers=len(d.ensemble.hidden),
            horizon=p.horizon,
            population=p.population,
            iterations=p.iterations,
            elites=p.elites,
            alpha=p.momentum,
            particles=d.n_particles,
            planner=p.name,
            beta=p.beta,
            decay=p.decay,
            keep_elites=p.keep_elites,
            n_calls=10,
        ),  # fmt: skip
    }


def mbrax_act(c):
    """The mbrax side of configuration ``c``, not yet jitted: ``(act, params, state, obs)``
    with ``act(params, state, key, obs) -> (action[A], state)`` one planning call from the
    planner's warm start ``state`` (also measured on a GPU by ``gpu_speed.py``)."""
    cfg = ModelConfig(kind="gaussian", members=c["members"], hidden=(c["hidden"],) * c["layers"])
    model = make_model(cfg, c["obs_dim"], c["act_dim"])
    params = model.init(jax.random.PRNGKey(0))
    lo, hi = [-1.0] * c["act_dim"], [1.0] * c["act_dim"]
    kw = dict(horizon=c["horizon"], low=lo, high=hi, population=c["population"],
              elites=c["elites"], iterations=c["iterations"], momentum=c["alpha"])  # fmt: skip
    if c["planner"] == "icem":
        planner = icem(**kw, beta=c["beta"], decay=c["decay"], keep_elites=c["keep_elites"])
    else:
        planner = cem(**kw)

    def act(params, state, key, obs):
        objective = model_objective(model, params, obs, reward_fn=reward, method="tsinf",
                                    particles=c["particles"])  # fmt: skip
        seq, state, _ = planner.plan(state, key, obs, objective)
        return seq[0], state

    return act, params, planner.init(), jnp.zeros(c["obs_dim"], jnp.float32)


def mbrax_planner(c):
    act, params, state, obs = mbrax_act(c)
    act = jax.jit(act)
    box = {"state": state, "key": jax.random.PRNGKey(1)}

    def call():
        box["key"], k = jax.random.split(box["key"])
        a, box["state"] = act(params, box["state"], k, obs)
        np.asarray(a)  # the action reaches the host, as it must to be applied

    return call


class Peer:
    def __init__(self):
        self.proc = subprocess.Popen([str(PEER_PY), str(PEER)], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, cwd=ROOT)  # fmt: skip

    def ask(self, req: dict) -> dict:
        self.proc.stdin.write(json.dumps(req) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError("the mbrl-lib peer exited; run it by hand to see why")
        return json.loads(line)

    def close(self):
        self.ask_quit()

    def ask_quit(self):
        self.proc.stdin.write(json.dumps({"cmd": "quit"}) + "\n")
        self.proc.stdin.flush()
        self.proc.wait(timeout=60)


CORES = set(sorted(os.sched_getaffinity(0))[:2])


def measure(name, c, rounds, threads):
    peer = Peer()
    keys = ("obs_dim", "act_dim", "members", "hidden", "layers", "horizon", "population",
            "iterations", "alpha", "particles")  # fmt: skip
    req = {"cmd": "setup", "threads": threads, "cores": sorted(CORES), **{k: c[k] for k in keys},
           "elite_ratio": c["elites"] / c["population"]}  # fmt: skip
    if c["planner"] == "icem":
        req["icem"] = {"population_decay_factor": c["decay"],
                       "colored_noise_exponent": c["beta"],
                       "keep_elite_frac": c["keep_elites"]}  # fmt: skip
    t0 = time.perf_counter()
    info = peer.ask(req)
    peer_setup = time.perf_counter() - t0
    call = mbrax_planner(c)
    t0 = time.perf_counter()
    call()
    call()  # compile, then one warm call
    mbrax_first = time.perf_counter() - t0
    n = c["n_calls"]
    peer_ms, ours_ms = [], []
    for r in range(rounds):
        secs = peer.ask({"cmd": "time", "n": n})["seconds"]
        peer_ms.append(1e3 * float(np.mean(secs)))
        ts = []
        for _ in range(n):
            t0 = time.perf_counter()
            call()
            ts.append(time.perf_counter() - t0)
        ours_ms.append(1e3 * float(np.mean(ts)))
        print(f"  {name} round {r + 1}: mbrl-lib {peer_ms[-1]:.1f} ms, mbrax {ours_ms[-1]:.1f} "
              f"ms per action", flush=True)  # fmt: skip
    peer.close()
    ratios = np.array(peer_ms) / np.array(ours_ms)
    evals = c["population"] * c["particles"] * c["horizon"] * c["iterations"]
    return {"peer_ms": peer_ms, "mbrax_ms": ours_ms, "ratio": float(np.median(ratios)),
            "peer_ms_median": float(np.median(peer_ms)),
            "mbrax_ms_median": float(np.median(ours_ms)), "torch": info.get("torch"),
            "torch_threads": info.get("threads"), "peer_setup_s": peer_setup,
            "mbrax_first_calls_s": mbrax_first, "cem_evals_per_call": evals}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--only", choices=["pets_size", "make_run_default"], default=None)
    ap.add_argument("--peer-threads", type=int, default=2, help="torch threads of mbrl-lib")
    ap.add_argument("--write", action="store_true")
    ap.add_argument("--report-only", action="store_true",
                    help="rewrite the BENCHMARKS.md section from the saved results")  # fmt: skip
    args = ap.parse_args()
    # the 2-thread comparison is the main one; another thread count is recorded beside it
    tag = "planning_vs_mbrl" + ("" if args.peer_threads == 2 else f"_t{args.peer_threads}")
    if args.report_only:
        saved = json.loads((ROOT / "benchmarks" / "results" / f"{tag}.json").read_text())
        rounds = saved.get("rounds", len(next(iter(saved["runs"].values()))["peer_ms"]))
        update_section(tag, section(saved["runs"], args.peer_threads, rounds, saved["machine"],
                                    saved["date"], saved["load_avg_before"],
                                    saved["load_avg_after"], saved["commit"]))  # fmt: skip
        return
    if not PEER_PY.exists():
        raise SystemExit(f"{PEER_PY} not found: run `make bench-peers` first")
    os.sched_setaffinity(0, CORES)
    load0 = os.getloadavg()
    res = {}
    for name, c in configs().items():
        if args.only and name != args.only:
            continue
        res[name] = measure(name, c, args.rounds, args.peer_threads)
        print(f"{name}: mbrl-lib {res[name]['peer_ms_median']:.1f} ms, mbrax "
              f"{res[name]['mbrax_ms_median']:.1f} ms per action, ratio "
              f"{res[name]['ratio']:.1f}x", flush=True)  # fmt: skip
    load1 = os.getloadavg()
    if not args.write:
        return
    figures = []
    for name, r in res.items():
        figures += [
            {"name": f"{name}_mbrl_lib_ms_per_action", "value": r["peer_ms_median"], "unit": "ms"},
            {"name": f"{name}_mbrax_ms_per_action", "value": r["mbrax_ms_median"], "unit": "ms"},
            {"name": f"{name}_speedup_vs_mbrl_lib", "value": r["ratio"], "unit": "x",
             "target": {"min": TARGETS[name]}},
        ]  # fmt: skip
    write_results(tag, figures, {"runs": res, "rounds": args.rounds, "load_avg_before": load0,
                                 "load_avg_after": load1})  # fmt: skip
    update_section(tag, section(res, args.peer_threads, args.rounds, machine(),
                                time.strftime("%Y-%m-%d"), load0, load1, git_rev()))  # fmt: skip


TARGETS = {"pets_size": 2.0, "make_run_default": 1.8}


def section(res, threads, rounds, machine_line, day, load0, load1, commit) -> str:
    """The BENCHMARKS.md section of one run's results ``res`` (``measure``'s, by config)."""
    busy = loaded([load0[0], load1[0]])
    lines = [
        "## Planning latency against mbrl-lib 0.2.0"
        + ("" if threads == 2 else f" (mbrl-lib on {threads} thread(s))"),
        "",
        f"Machine: {machine_line}. Date: {day}, commit {commit}. Command: "
        f"`.venv/bin/python benchmarks/planning_vs_mbrl.py --rounds {rounds} "
        f"{'' if threads == 2 else f'--peer-threads {threads} '}--write` "
        "(needs `.venv-peers` from `make bench-peers`). mbrl-lib "
        f"0.2.0 on torch {next(iter(res.values()))['torch']} with "
        f"`torch.set_num_threads({threads})`; "
        "both processes pinned to the same 2 cores. Load average (1, 5, 15 min) before: "
        f"{', '.join(f'{x:.2f}' for x in load0)}; after: "
        f"{', '.join(f'{x:.2f}' for x in load1)}"
        + ("; other jobs shared the 2 cores." if busy else "."),
        "",
        "Same random-weight Gaussian ensemble, TS-infinity, particles, optimizer settings and "
        "reward on both sides; each round times N calls of mbrl-lib's "
        "`TrajectoryOptimizerAgent.act` (from `create_trajectory_optim_agent_for_model`, "
        "a `ModelEnv`, `fixed_model` propagation), then N calls of mbrax's jitted plan; the "
        "ratio is the median over rounds of the per-round ratio. Compile and warm-up excluded.",
        "",
        "| configuration | mbrl-lib ms/action | mbrax ms/action | speedup | target |",
        "|---|---|---|---|---|",
    ]
    desc = {
        "pets_size": "PETS-size: CEM pop 500, 5 iters, H 30, 20 particles, 5x4x200, obs 17, act 6",
        "make_run_default": "`make run` default: iCEM pop 160, 3 iters, H 25, 5 particles, "
        "5x3x128, obs 5, act 1",
    }
    for name, r in res.items():
        t = TARGETS[name]
        lines.append(f"| {desc[name]} | {r['peer_ms_median']:.1f} | {r['mbrax_ms_median']:.1f} "
                     f"| {r['ratio']:.1f}x | >= {t:g}x "
                     f"({'met' if r['ratio'] >= t else 'not met'}) |")  # fmt: skip
    lines.append("")
    lines.append("Per-round ms/action (mbrl-lib / mbrax): " + "; ".join(
        f"{n}: " + ", ".join(f"{a:.0f}/{b:.1f}" for a, b in zip(r["peer_ms"], r["mbrax_ms"],
                                                               strict=True))
        for n, r in res.items()) + ".")  # fmt: skip
    if busy and threads > 1:
        lines += ["", LOADED_NOTE.strip()]
    lines += ["", (NOTES if threads == 2 else OTHER_THREADS_NOTE).strip()]
    return "\n".join(lines)


LOADED_NOTE = """
On shared cores torch's OpenMP threads wait for each other: with other jobs running, mbrl-lib's
2-thread latency grows far beyond its idle figure (87.9 ms per action for the `make run`
default on an idle 2-core Xeon, 2026-12-16), so a ratio measured then says more about the load
than about either library. Read the 1-thread run beside it (`--peer-threads 1`, the next
section), which degrades with the load about as mbrax does.
"""

OTHER_THREADS_NOTE = """
mbrax as in the 2-thread section (XLA's default threads); only mbrl-lib's torch threads differ.
What moved mbrax's side is said there and in `benchmarks/profile_planning.py`'s section.
"""


NOTES = """
What moved mbrax's side of the `make run` default (`benchmarks/profile_planning.py`, which times
one planning call piece by piece and side by side against an older commit): the objective was
about 30% bookkeeping around the networks. In `rollout.propagate` the rows of TS-infinity stay
in member-group order for the whole horizon (the assignment is fixed, so only the returns go
back to slot order at the end; before, every step gathered the states, actions and noise into
group order and scattered the predictions back) and every step's keys and noise are drawn
before the loop (XLA had fused the normal's inverse error function into the noise's gather,
once per row); the Gaussian head's variance is PETS's soft-bounded log-variance in closed
form, `e^min + e^max sigmoid(raw - max)`, instead of two softplus (each an exp and a log1p,
which XLA's CPU code ran at about 40 ns per element, about what a hidden layer of the small
model cost); on a CPU a step runs the members' networks one after the other in a `lax.map`
instead of one matmul batched over the members (9-12% faster: each member's activations stay
in cache). The plans are unchanged (the
same actions; returns within float32 rounding). What is left is the networks themselves: the
objective on 165 candidates costs what 25 steps of the five MLPs alone cost, about 80% of it
in the matmuls and 17% in the SiLU activations.
"""


if __name__ == "__main__":
    main()
