"""Batched planning: B start states in one call against B calls of one, and many PETS episodes
in one program against one after another.

    .venv/bin/python benchmarks/batched_planning.py [--batches 1 8 64] [--repeats 5]
        [--episodes 8]

1. The `make run` default planner (`PETSConfig()` on cartpole-swingup: iCEM, horizon 25,
   population 160, 4 iterations) through its default ensemble (5 members, 3x128, 20
   particles, TS-inf), the untrained initial params (speed does not depend on them), from B
   start observations: the batched call (`planners.batch.batched`, one compiled program) against
   the single-start program called B times. Both are compiled and warmed first, then timed in
   `--repeats` interleaved rounds (medians; `block_until_ready` after each call). Throughput:
   starts planned per second.
2. `--episodes` PETS episodes (the same planner and model, 200 steps each) in one program
   (`algos.pets_act.evaluate_many`) against `--episodes` calls of the compiled episode.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from _report import machine, update_section, write_results
from mbrax import tasks
from mbrax.algos import pets_act
from mbrax.algos.pets import PETS, PETSConfig
from mbrax.planners.batch import batched, init_batch


def timed(fn, *args) -> float:
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8, 64])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--episodes", type=int, default=8)
    args = ap.parse_args()
    task = tasks.make("cartpole-swingup")
    pets = PETS(task, PETSConfig(), seed=0)
    obj = lambda o: pets._objective(pets.params, pets.elites, o)
    one = jax.jit(lambda s, k, o: pets.planner.plan(s, k, o, obj(o))[0])
    many = jax.jit(batched(pets.planner, obj))
    s0 = pets.planner.init()
    plan = {}
    for b in args.batches:
        obs = jax.vmap(lambda k: task.reset(k)[1])(jax.random.split(jax.random.PRNGKey(b), b))
        keys = jax.random.split(jax.random.PRNGKey(1), b)
        states = init_batch(pets.planner, b)
        timed(many, states, keys, obs), timed(one, s0, keys[0], obs[0])  # compile, warm
        t_b, t_seq = [], []
        for _ in range(args.repeats):
            t_b.append(timed(many, states, keys, obs))
            t_seq.append(sum(timed(one, s0, keys[i], obs[i]) for i in range(b)))
        plan[b] = {"batched_s": float(np.median(t_b)), "sequential_s": float(np.median(t_seq))}
        r = plan[b]
        print(f"B={b}: batched {1e3 * r['batched_s']:.1f} ms, {b} single calls "
              f"{1e3 * r['sequential_s']:.1f} ms, {r['sequential_s'] / r['batched_s']:.2f}x",
              flush=True)  # fmt: skip

    n = args.episodes
    keys = jax.random.split(jax.random.PRNGKey(2), n)
    run = pets._jax_episode_fn(False)
    call = lambda k: run(pets.params, pets.elites, k, jnp.int32(0), None).ret
    ep = pets_act.evaluate_many(pets, keys)
    assert ep.ret.shape == (n,) and ep.x.shape[:2] == (n, task.spec.episode_len + 1)
    timed(call, keys[0])
    t_many = timed(lambda: pets_act.evaluate_many(pets, keys).ret)
    t_each = sum(timed(call, k) for k in keys)
    print(f"{n} episodes: one program {t_many:.1f} s, one by one {t_each:.1f} s", flush=True)

    figures = [{"name": f"batched_plan_speedup_B{b}", "unit": "x",
                "value": r["sequential_s"] / r["batched_s"]} for b, r in plan.items()]  # fmt: skip
    figures.append({"name": f"episodes_in_one_program_speedup_{n}", "unit": "x",
                    "value": t_each / t_many})  # fmt: skip
    write_results("batched_planning", figures, {"plan": plan, "episodes": {
        "n": n, "one_program_s": t_many, "one_by_one_s": t_each}, "args": vars(args)})  # fmt: skip
    cmd = (
        f".venv/bin/python benchmarks/batched_planning.py --batches "
        f"{' '.join(map(str, args.batches))} --repeats {args.repeats} --episodes {n}"
    )
    base = plan[min(plan)]["batched_s"] / min(plan)
    lines = [
        "## Batched planning: B start states in one call",
        "",
        f"Machine: {machine()}. Date: {time.strftime('%Y-%m-%d')}. Command: `{cmd}`. The "
        "`make run` default planner (iCEM, horizon 25, population 160, 4 iterations) through "
        "the default 5-member ensemble (20 particles, TS-inf) on cartpole-swingup; medians of "
        f"{args.repeats} interleaved rounds.",
        "",
        "| B | batched call | B single calls | speed-up | starts per second | per start against "
        "B = 1 |",
        "|---|---|---|---|---|---|",
    ]
    for b, r in plan.items():
        lines.append(f"| {b} | {1e3 * r['batched_s']:.1f} ms | {1e3 * r['sequential_s']:.1f} ms "
                     f"| {r['sequential_s'] / r['batched_s']:.2f}x | {b / r['batched_s']:.1f} | "
                     f"{base / (r['batched_s'] / b):.2f}x |")  # fmt: skip
    lines += ["", f"{n} PETS episodes of 200 steps through the same planner and model: "
              f"{t_many:.1f} s in one program (`pets_act.evaluate_many`) against {t_each:.1f} s "
              f"one by one ({t_each / t_many:.2f}x)."]  # fmt: skip
    update_section("batched_planning", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
