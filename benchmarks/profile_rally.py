"""Where one AutoRally-scale MPPI control step spends its time, piece by piece.

    .venv/bin/python benchmarks/profile_rally.py [--rounds 5] [--ops]

The controller of ``benchmarks/mppi_rally.py`` (2,560 samples, horizon 150, the 2 x 32 tanh
velocity MLP with its normalisation folded in, features by samples), with random weights of
the fitted network's size (the timings do not depend on the values). Units, each jitted, warmed
up and timed in interleaved rounds of 5 calls (medians; wall and the process's CPU time):

* ``step 1 device`` / ``step 2 devices``: one plan-and-step call (the benchmark's controller;
  2 devices: the samples split over the two cores as JAX devices);
* ``objective 2560``: the batch rollout alone (``mppi_rally.batch_returns``);
* ``noise``: the planner's Gaussian noise for one step, ``[2560, 150, 2]``;
* ``planner only``: the MPPI step with an objective that costs nothing (sampling, clipping,
  the control cost, the weights and the weighted mean);
* ``objective 1``: the re-evaluation of the returned plan.

``--ops`` adds XLA's per-operation times of the objective (``jax.profiler``).
"""

from __future__ import annotations

import argparse
import collections
import glob
import tempfile

import jax
import jax.numpy as jnp
import numpy as np

import mppi_rally as mr  # first: it makes the two cores two JAX devices before JAX starts
from _timing import interleaved


def random_net() -> mr.Net:
    k = jax.random.split(jax.random.PRNGKey(0), 3)
    return mr.Net(jax.random.normal(k[0], (5, 32)) * 0.3, jnp.zeros(32),
                  jax.random.normal(k[1], (32, 32)) * 0.2, jnp.zeros(32),
                  jax.random.normal(k[2], (32, 3)) * 0.01, jnp.zeros(3))  # fmt: skip


def units(net):
    s0 = mr._start()
    acts = jnp.clip(0.3 * jax.random.normal(jax.random.PRNGKey(3), (mr.SAMPLES, mr.HORIZON, 2)),
                    -1.0, 1.0)  # fmt: skip
    objective = jax.jit(mr.batch_returns)
    noise = jax.jit(lambda k: jax.random.normal(k, (mr.SAMPLES, mr.HORIZON, 2), jnp.float32))

    def free(key, actions):
        r = actions[:, 0, 0]
        return r, jnp.zeros_like(r)

    planner_only = jax.jit(lambda st, k: mr.PLAIN_PLANNER.plan(st, k, s0.x, free)[0])
    boxes = {True: [(s0, mr.PLANNER.init())], False: [(s0, mr.PLAIN_PLANNER.init())]}

    def step(sharded):
        fn = mr._fast_control_step if sharded else mr._fast_control_step_1dev

        def call():
            boxes[sharded][0], r = fn(boxes[sharded][0], jax.random.key(1), net)
            return r

        return call

    out = {"step 1 device": step(False)}
    if mr.SHARDING is not None:
        out["step 2 devices"] = step(True)
    out |= {
        "objective 2560": lambda: objective(net, s0.x, acts),
        "noise": lambda: noise(jax.random.PRNGKey(0)),
        "planner only": lambda: planner_only(mr.PLAIN_PLANNER.init(), jax.random.PRNGKey(2)),
        "objective 1": lambda: objective(net, s0.x, acts[:1]),
    }
    return out, lambda: objective(net, s0.x, acts)


def bench(fns, rounds, reps=5):
    """``{name: (median wall ms, median CPU ms)}`` per call, the functions taking turns."""
    wall, cpu = interleaved(fns, rounds, reps)
    return {k: (float(np.median(wall[k])), float(np.median(cpu[k]))) for k in fns}


def op_profile(f, calls=3, top=10):
    jax.block_until_ready(f())
    out = tempfile.mkdtemp(prefix="mbrax_trace_")
    jax.profiler.start_trace(out)
    for _ in range(calls):
        jax.block_until_ready(f())
    jax.profiler.stop_trace()
    pd = jax.profiler.ProfileData.from_file(
        sorted(glob.glob(f"{out}/**/*.xplane.pb", recursive=True))[-1]
    )
    agg = collections.defaultdict(float)
    for plane in pd.planes:
        for line in plane.lines:
            if "XLA" not in line.name:
                continue
            for ev in line.events:
                if not ev.name.startswith(("ThunkExecutor", "while", "end:")):
                    agg[ev.name] += ev.duration_ns / 1e6 / calls
    return sorted(agg.items(), key=lambda kv: -kv[1])[:top]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--ops", action="store_true")
    args = ap.parse_args()
    fns, objective = units(random_net())
    for k, (w, c) in bench(fns, args.rounds).items():
        print(f"{k:16s} wall {w:8.2f} ms   cpu {c:8.2f} ms", flush=True)
    if args.ops:
        for name, ms in op_profile(objective):
            print(f"  {name:28s} {ms:8.2f} ms per call")


if __name__ == "__main__":
    main()
