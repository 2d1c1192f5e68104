"""Roofline: the planner's achieved matmul rate against the machine's float32 GEMM rate.

    .venv/bin/python benchmarks/roofline.py [--repeats 5] [--write]

In one run: the float32 GEMM rate of a 2048x2048 square matmul and of the model's own
hidden-layer shape (all rows of one planning step, batched over members as the ensemble does:
[E, rows / E, 200] @ [E, 200, 200]), then CEM planning through a Gaussian ensemble with model
FLOPs counted analytically (2 * fan_in * fan_out per layer per model evaluation; activations,
sampling and ranking are not counted), at two sizes:

* PETS-size: 5 Gaussian MLPs with 4 hidden layers of 200 (SiLU), obs 17, action 6, CEM with
  population 500, 50 elites, horizon 30, 5 iterations, 20 particles, TS-infinity;
* the ``make run`` default: ``PETSConfig()`` on cartpole-swingup (iCEM, its ensemble and
  particles).

Every unit (the GEMMs, each a compiled chain of 20 dependent matmuls, and the two planning
calls) is compiled and called once to warm up, then timed once per round for ``--repeats``
interleaved rounds, each call ended with ``block_until_ready``; figures are medians over
rounds, and fractions are the median of the per-round ratios (the planner against the GEMMs
timed next to it, so load from other jobs on a shared machine affects both). Target: PETS-size
planning at >= 85% of the same-shape GEMM rate.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from _report import machine, update_section, write_results
from mbrax import tasks
from mbrax.algos.pets import PETSConfig, build_planner
from mbrax.models.ensemble import ModelConfig, make_model
from mbrax.planners import cem
from mbrax.rollout import model_objective
from mbrax.types import TaskSpec


def once(fn, args) -> float:
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t0


def gemm(shape_a, shape_b, calls: int = 20):
    """A timed unit: a chain of ``calls`` dependent float32 (batched) matmuls ``x <- x @ b`` in
    one compiled loop (so nothing is hoisted and no dispatch is timed); (fn, args, flops)."""
    ka, kb = jax.random.split(jax.random.PRNGKey(0))
    a = jax.random.normal(ka, shape_a, jnp.float32)
    b = jax.random.normal(kb, shape_b, jnp.float32) / np.sqrt(shape_b[-2])  # keeps |x| ~ 1
    if len(shape_a) == 2:
        mm = lambda x, b: x @ b
        flops = 2 * shape_a[0] * shape_a[1] * shape_b[1]
    else:
        mm = lambda x, b: jnp.einsum("emk,ekn->emn", x, b)
        flops = 2 * shape_a[0] * shape_a[1] * shape_a[2] * shape_b[2]
    f = jax.jit(lambda a, b: jax.lax.fori_loop(0, calls, lambda i, x: mm(x, b), a))
    return f, (a, b), flops * calls


def model_flops(cfg: ModelConfig, obs_dim: int, act_dim: int) -> int:
    """Matmul FLOPs of one model evaluation (one member, one example)."""
    g = obs_dim + int(cfg.learn_reward)
    n_out = g * (2 if cfg.kind == "gaussian" else 1) + int(cfg.learn_termination)
    sizes = (obs_dim + act_dim, *cfg.hidden, n_out)
    return sum(2 * a * b for a, b in zip(sizes[:-1], sizes[1:], strict=True))


def quadratic_reward(o, a, o2):
    del o
    return -jnp.sum(o2**2) - 0.1 * jnp.sum(a**2)


def planning_case(name, model_cfg, spec: TaskSpec, planner, evals_per_call, reward_fn,
                  terminated_fn, particles):  # fmt: skip
    """A timed unit: one planning call (from a fixed warm-start state) through the ensemble."""
    model = make_model(model_cfg, spec.obs_dim, spec.act_dim)
    params = model.init(jax.random.PRNGKey(1))

    @jax.jit
    def plan(params, state, key, obs):
        objective = model_objective(model, params, obs, reward_fn=reward_fn,
                                    terminated_fn=terminated_fn, method="tsinf",
                                    particles=particles)  # fmt: skip
        seq, state, info = planner.plan(state, key, obs, objective)
        return seq[0], state, info.best_return

    args = (params, planner.init(), jax.random.PRNGKey(2), jnp.zeros(spec.obs_dim, jnp.float32))
    flops = evals_per_call * model_flops(model_cfg, spec.obs_dim, spec.act_dim)
    return {"name": name, "fn": plan, "args": args, "flops": flops, "evals": evals_per_call}


def pets_size():
    cfg = ModelConfig(kind="gaussian", members=5, hidden=(200, 200, 200, 200), activation="silu")
    spec = TaskSpec("halfcheetah-size", 17, 6, (-1.0,) * 6, (1.0,) * 6, 1000, 0.05)
    pop, horizon, iters, particles = 500, 30, 5, 20
    planner = cem(horizon=horizon, low=spec.act_low, high=spec.act_high, population=pop,
                  elites=50, iterations=iters)  # fmt: skip
    evals = pop * particles * horizon * iters
    res = planning_case("pets_size", cfg, spec, planner, evals, quadratic_reward, None,
                        particles)  # fmt: skip
    res["rows_per_step"] = pop * particles
    return res


def default_size():
    pcfg = PETSConfig()
    task = tasks.make("cartpole-swingup")
    spec = task.spec
    planner = build_planner(pcfg.planner, spec)
    p = pcfg.planner
    if p.name == "icem":
        n_keep = int(round(p.keep_elites * p.elites))
        sizes = [min(p.population, max(int(p.population / p.decay**i), 2 * p.elites))
                 for i in range(p.iterations)]  # fmt: skip
        cands = sum(sizes) + n_keep * p.iterations + 1
    else:
        cands = p.population * p.iterations
    evals = cands * pcfg.n_particles * p.horizon
    res = planning_case("make_run_default", pcfg.ensemble, spec, planner, evals, task.reward,
                        task.terminated, pcfg.n_particles)  # fmt: skip
    res["rows_per_step"] = p.population * pcfg.n_particles
    return res, pcfg


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--write", action="store_true", help="write results and BENCHMARKS.md")
    args = ap.parse_args()
    load0 = os.getloadavg()

    pets = pets_size()
    dflt, pcfg = default_size()
    rows, k, h = pets["rows_per_step"], pcfg.ensemble.members, pcfg.ensemble.hidden[0]
    rows_d = dflt["rows_per_step"]
    units = {
        "square": gemm((2048, 2048), (2048, 2048), calls=5),
        "same": gemm((5, rows // 5, 200), (5, 200, 200)),
        "pets": (pets["fn"], pets["args"], pets["flops"]),
        "same_d": gemm((k, rows_d // k, h), (k, h, h), calls=50),
        "dflt": (dflt["fn"], dflt["args"], dflt["flops"]),
    }
    first = {}
    for name, (fn, a, _) in units.items():  # warm-up: compile and first call
        first[name] = once(fn, a)
    # interleaved rounds: every unit once per round, so load from other jobs hits them alike
    secs = {name: [] for name in units}
    for _ in range(args.repeats):
        for name, (fn, a, _) in units.items():
            secs[name].append(once(fn, a))
    rate = {n: [units[n][2] / t / 1e9 for t in secs[n]] for n in units}
    med = {n: float(np.median(v)) for n, v in rate.items()}
    # fractions: median over rounds of the per-round ratio (the planner against the GEMMs
    # timed next to it)
    frac = lambda a, b: float(np.median(np.array(rate[a]) / np.array(rate[b])))
    square, same, same_d = med["square"], med["same"], med["same_d"]
    pets.update(latency_s=float(np.median(secs["pets"])), gflops=med["pets"],
                first_call_s=first["pets"])  # fmt: skip
    pets["evals_per_s"] = pets["evals"] / pets["latency_s"]
    dflt.update(latency_s=float(np.median(secs["dflt"])), gflops=med["dflt"],
                first_call_s=first["dflt"])  # fmt: skip
    dflt["evals_per_s"] = dflt["evals"] / dflt["latency_s"]
    f_same, f_square = frac("pets", "same"), frac("pets", "square")
    fd_same, fd_square = frac("dflt", "same_d"), frac("dflt", "square")
    print(f"square GEMM 2048: {square:.1f} GFLOP/s", flush=True)
    print(f"same-shape GEMM [5,{rows // 5},200]@[5,200,200]: {same:.1f} GFLOP/s", flush=True)
    print(f"PETS-size: {pets['latency_s'] * 1e3:.0f} ms/action, "
          f"{pets['evals_per_s'] / 1e6:.2f} M evals/s, {pets['gflops']:.1f} GFLOP/s "
          f"({f_same:.0%} of same-shape, {f_square:.0%} of square)", flush=True)  # fmt: skip
    print(f"default: {dflt['latency_s'] * 1e3:.1f} ms/action, "
          f"{dflt['evals_per_s'] / 1e6:.2f} M evals/s, {dflt['gflops']:.1f} GFLOP/s "
          f"({fd_same:.0%} of its same-shape GEMM {same_d:.1f}, "
          f"{fd_square:.0%} of square)", flush=True)  # fmt: skip
    load1 = os.getloadavg()
    if not args.write:
        return

    figures = [
        {"name": "gemm_square_2048_gflops", "value": square, "unit": "GFLOP/s"},
        {"name": "gemm_pets_shape_gflops", "value": same, "unit": "GFLOP/s"},
        {"name": "pets_size_latency_ms", "value": pets["latency_s"] * 1e3, "unit": "ms"},
        {"name": "pets_size_model_evals_per_s", "value": pets["evals_per_s"], "unit": "1/s"},
        {"name": "pets_size_gflops", "value": pets["gflops"], "unit": "GFLOP/s"},
        {"name": "pets_size_frac_same_shape_gemm", "value": f_same,
         "unit": "ratio", "target": {"min": 0.85}},
        {"name": "pets_size_frac_square_gemm", "value": f_square, "unit": "ratio"},
        {"name": "default_gemm_same_shape_gflops", "value": same_d, "unit": "GFLOP/s"},
        {"name": "default_latency_ms", "value": dflt["latency_s"] * 1e3, "unit": "ms"},
        {"name": "default_model_evals_per_s", "value": dflt["evals_per_s"], "unit": "1/s"},
        {"name": "default_gflops", "value": dflt["gflops"], "unit": "GFLOP/s"},
        {"name": "default_frac_same_shape_gemm", "value": fd_same,
         "unit": "ratio"},
        {"name": "default_frac_square_gemm", "value": fd_square, "unit": "ratio"},
    ]  # fmt: skip
    write_results("roofline", figures, {"load_avg_before": load0, "load_avg_after": load1,
                                        "xla_flags": os.environ.get("XLA_FLAGS", "")})  # fmt: skip
    met = f_same >= 0.85
    p = pcfg.planner
    lines = [
        "## Roofline: planning against the float32 GEMM rate",
        "",
        f"Machine: {machine()}. Date: {time.strftime('%Y-%m-%d')}. Command: "
        f"`.venv/bin/python benchmarks/roofline.py --repeats {args.repeats} --write`. "
        f"Load average (1, 5, 15 min) before: {', '.join(f'{x:.2f}' for x in load0)}; after: "
        f"{', '.join(f'{x:.2f}' for x in load1)} (other jobs may have shared the 2 cores). "
        f"XLA_FLAGS: `{os.environ.get('XLA_FLAGS', '') or '(none)'}`.",
        "",
        "Model FLOPs are counted analytically (2 x fan_in x fan_out per layer per model "
        "evaluation); activations, noise, rewards and ranking are not counted, so the rates "
        "are a lower bound on the work done. Each figure is the median over interleaved rounds "
        "(every GEMM and planner timed once per round, after a warm-up call); a fraction is "
        "the median of the per-round ratios.",
        "",
        "| | value |",
        "|---|---|",
        f"| square GEMM 2048x2048 | {square:.1f} GFLOP/s |",
        f"| same-shape GEMM [5, {rows // 5}, 200] @ [5, 200, 200] | {same:.1f} GFLOP/s |",
        f"| PETS-size CEM (pop 500, H 30, 5 iters, 20 particles, TS-inf, 5x4x200 SiLU, "
        f"obs 17, act 6): latency per action | {pets['latency_s'] * 1e3:.0f} ms |",
        f"| PETS-size model evaluations/s | {pets['evals_per_s'] / 1e6:.2f} M |",
        f"| PETS-size achieved rate | {pets['gflops']:.1f} GFLOP/s = "
        f"{f_same:.0%} of same-shape GEMM (target >= 85%: "
        f"{'met' if met else 'not met'}), {f_square:.0%} of square GEMM |",
        f"| `make run` default ({p.name}, pop {p.population}, H {p.horizon}, "
        f"{p.iterations} iters, {pcfg.n_particles} particles, {pcfg.propagation}, "
        f"{k}x{len(pcfg.ensemble.hidden)}x{h}, cartpole obs 5, act 1): latency per action "
        f"| {dflt['latency_s'] * 1e3:.1f} ms |",
        f"| default model evaluations/s | {dflt['evals_per_s'] / 1e6:.2f} M |",
        f"| default achieved rate | {dflt['gflops']:.1f} GFLOP/s = "
        f"{fd_same:.0%} of its same-shape GEMM "
        f"([{k}, {rows_d // k}, {h}] @ [{k}, {h}, {h}]: {same_d:.1f} GFLOP/s), "
        f"{fd_square:.0%} of square GEMM |",
    ]
    update_section("roofline", "\n".join(lines))


if __name__ == "__main__":
    main()
