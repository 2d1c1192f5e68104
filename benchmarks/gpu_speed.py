"""Speed on the device JAX runs on (a GPU): MPPI, PETS-size planning, SAC and RSSM updates.

    .venv/bin/python benchmarks/gpu_speed.py [--quick] [--write] [--budget-s 420] [--allow-cpu]

``make bench-gpu`` installs the ``cuda`` extra where ``nvidia-smi`` sees a GPU and runs this
with ``--write``. No training run: every figure is a jitted program timed after its compile,
each call waited for (``block_until_ready``), the trace and XLA compile times recorded apart
(``jit(...).lower()`` and ``.compile()``).

* MPPI (``mppi_rally.py``'s rally setup: the 2 x 32 tanh MLP on the body velocities, Euler
  kinematics, the whole batch in one ``lax.scan``, ``mbrax.planners.mppi`` with one update):
  trajectories per second at horizon 100 over a range of sample counts, and at the AutoRally
  size (2,560 x 150), per planning call and as a closed-loop episode fused in one ``lax.scan``.
  The MLP has random weights (its speed does not depend on them). Anchor: about 42 M
  trajectories/s reported by MPPI-Generic on an RTX 4090 (its own dynamics and sizes).
* Planning at PETS size (``planning_vs_mbrl.py``'s mbrax side and configuration: CEM, population
  500, 5 iterations, horizon 30, 20 TS-infinity particles, a 5 x 4 x 200 Gaussian ensemble),
  against the CPU figure in ``benchmarks/results/planning_vs_mbrl.json`` and, on a GPU machine,
  against the same program on its own CPU in the same run.
* SAC: gradient updates per second (``SAC.update_many``, a ``lax.scan`` of updates on minibatches
  drawn from a buffer of random transitions; cartpole-swingup sizes, networks 2 x 256).
* The RSSM (``world_model_speed.py``'s preset and measurement): ELBO updates per second from
  pixel replay, PlaNet's Gaussian latent and DreamerV2's categorical one.

The float32 matmul precision in force is named in every section (JAX's default is TF32 on
NVIDIA GPUs from Ampere on); the full run repeats the MPPI and PETS-size figures at
``jax_default_matmul_precision="float32"``. ``--budget-s`` bounds the whole run: the parts
after the first of each benchmark run only while the budget allows them, and a skipped part
is named in the output. On a CPU the script refuses to run (status 2) unless ``--allow-cpu``
is given, and then never writes BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402

from _report import RESULTS, git_rev, machine, update_section, write_results  # noqa: E402
from _timing import Budget, device_facts, slug  # noqa: E402

REFUSAL = (
    "gpu_speed.py: JAX's default backend here is {backend}, not a GPU: `make bench-gpu` needs "
    "an NVIDIA GPU that JAX sees (`pip install 'mbrax[cuda]'`); --allow-cpu runs it anyway "
    "without writing BENCHMARKS.md"
)
HORIZON_SWEEP = 100
PRECISIONS_FULL = (None, "float32")  # None: JAX's default


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer sizes and calls (about 2 min)")
    ap.add_argument("--write", action="store_true", help="write BENCHMARKS.md and results/")
    ap.add_argument("--allow-cpu", action="store_true", help="run on a CPU too (never writes)")
    ap.add_argument("--budget-s", type=float, default=420.0, help="wall-clock bound of the run")
    return ap.parse_args(argv)


def check_backend(args) -> str:
    """The default backend, or exit with status 2 where it is not a GPU and the run may not."""
    backend = jax.default_backend()
    if backend == "cpu":
        if not args.allow_cpu:
            print(REFUSAL.format(backend="the CPU"), file=sys.stderr)
            raise SystemExit(2)
        if args.write:
            print("gpu_speed.py: --write records GPU figures only; the CPU's figures are the "
                  "other benchmarks' (drop --write)", file=sys.stderr)  # fmt: skip
            raise SystemExit(2)
    return backend


def cpu_reference(name: str, figure: str) -> dict | None:
    """A figure of an earlier CPU run (``benchmarks/results/<name>.json``) with its machine."""
    path = RESULTS / f"{name}.json"
    if not path.exists():
        return None
    data = json.loads(path.read_text())
    for fig in data["figures"]:
        if fig["name"] == figure:
            return {"value": fig["value"], "machine": data["machine"], "date": data["date"],
                    "commit": data.get("commit")}  # fmt: skip
    return None


def main(argv=None) -> int:
    args = parse(argv)
    budget = Budget(args.budget_s)
    # compile times are a cold compile's: no executable loaded from a persistent cache
    jax.config.update("jax_enable_compilation_cache", False)
    backend = check_backend(args)
    # imported once the backend is known: mppi_rally.py asks for two host devices through
    # XLA_FLAGS at import, which does nothing once JAX has started (one device, as on a GPU)
    import _gpu_parts as parts
    import _gpu_report as report
    from _gpu_parts import mppi_rally, world_model_speed

    facts = device_facts()
    facts.update(parts.gpu_facts())
    print(f"device: {facts}", flush=True)
    quick, full = args.quick, not args.quick
    errors: list[str] = []

    def guarded(what, fn, *a, **kw):
        """Run one part; a failure (out of memory, say) is recorded and the run goes on."""
        try:
            return fn(*a, **kw)
        except Exception as err:  # noqa: BLE001 - any failure of a part is reported, not fatal
            line = f"{what}: {type(err).__name__}: {str(err).splitlines()[0][:200]}"
            print(f"failed: {line}", flush=True)
            errors.append(line)
            return None

    net = parts.random_rally_net()
    mppi_rows = []
    sizes = (2560, 16384) if quick else (2560, 16384, 131072, 1048576)
    for i, n in enumerate(sizes):
        if i < 2 or budget.allows(f"MPPI {n} x {HORIZON_SWEEP}", 30):
            mppi_rows.append(guarded(f"MPPI {n} x {HORIZON_SWEEP}", parts.mppi_call, net, n,
                                     HORIZON_SWEEP, quick=quick))  # fmt: skip
    mppi_rows.append(guarded("MPPI AutoRally size", parts.mppi_call, net, mppi_rally.SAMPLES,
                             mppi_rally.HORIZON, quick=quick))  # fmt: skip
    episode = guarded("MPPI fused episode", parts.mppi_episode, net, 50 if quick else 150)

    plan_rows = [guarded("PETS-size planning", parts.pets_plan, "pets_size", quick=quick)]
    sac_rows = [guarded("SAC batch 256", parts.sac_updates, 256, quick=quick)]
    wm_buf = guarded("world-model replay", world_model_speed.fill_buffer, 2 if quick else 5, 0)
    wm_rows = []
    if wm_buf is not None:
        wm_rows.append(guarded("RSSM gaussian", parts.wm_updates, "gaussian", wm_buf, quick=quick))

    # the optional parts, while the budget allows them
    if full and wm_buf is not None and budget.allows("RSSM categorical", 100):
        wm_rows.append(guarded("RSSM categorical", parts.wm_updates, "categorical", wm_buf,
                               quick=quick))  # fmt: skip
    if full and budget.allows("SAC batch 1024", 30):
        sac_rows.append(guarded("SAC batch 1024", parts.sac_updates, 1024, quick=quick))
    if full and budget.allows("planning at the make run default", 30):
        plan_rows.append(guarded("make run default planning", parts.pets_plan,
                                 "make_run_default", quick=quick))  # fmt: skip
    for prec in PRECISIONS_FULL[1:] if full else ():
        if budget.allows(f"MPPI AutoRally size at {prec}", 20):
            mppi_rows.append(guarded(f"MPPI AutoRally size at {prec}", parts.mppi_call, net,
                                     mppi_rally.SAMPLES, mppi_rally.HORIZON, quick=quick,
                                     precision=prec))  # fmt: skip
        if budget.allows(f"PETS-size planning at {prec}", 30):
            plan_rows.append(guarded(f"PETS-size planning at {prec}", parts.pets_plan,
                                     "pets_size", quick=quick, precision=prec))  # fmt: skip
    if full and backend != "cpu":
        if budget.allows("MPPI AutoRally size on this machine's CPU", 30):
            mppi_rows.append(guarded("MPPI AutoRally size on the CPU", parts.mppi_call, net,
                                     mppi_rally.SAMPLES, mppi_rally.HORIZON, quick=quick,
                                     on_cpu=True))  # fmt: skip
        if budget.allows("PETS-size planning on this machine's CPU", 60):
            plan_rows.append(guarded("PETS-size planning on the CPU", parts.pets_plan,
                                     "pets_size", quick=quick, on_cpu=True))  # fmt: skip

    kept = lambda rs: [r for r in rs if r]  # noqa: E731 - the parts that ran
    rows = {"mppi": kept(mppi_rows), "planning": kept(plan_rows), "sac": kept(sac_rows),
            "world_model": kept(wm_rows)}  # fmt: skip
    refs = {
        "pets_size": cpu_reference("planning_vs_mbrl", "pets_size_mbrax_ms_per_action"),
        "make_run_default": cpu_reference("planning_vs_mbrl",
                                          "make_run_default_mbrax_ms_per_action"),
        "rally_episode": cpu_reference("mppi_rally", "fast_episode_ms_per_step"),
        "wm_gaussian": cpu_reference("world_model_speed", "gaussian_updates_per_s"),
        "wm_categorical": cpu_reference("world_model_speed", "categorical_updates_per_s"),
    }  # fmt: skip
    command = "python benchmarks/gpu_speed.py" + "".join(
        f" {flag}" for flag, on in (("--quick", quick), ("--allow-cpu", args.allow_cpu),
                                    ("--write", args.write)) if on
    )  # fmt: skip
    head = dict(date=time.strftime("%Y-%m-%d"), machine=machine(), commit=git_rev(),
                command=command, facts=facts, wall_s=budget.used(),
                skipped=budget.skipped, errors=errors)  # fmt: skip
    sections = report.sections(rows, episode, refs, head)
    for name, md in sections.items():
        print(f"\n[{name}]\n{md}", flush=True)
    print(f"\ntotal wall time {budget.used():.0f} s of a {budget.seconds:.0f} s budget", flush=True)
    if args.write:
        tag = slug(facts["device_kind"])
        figures = report.figures(rows, episode, refs)
        write_results(f"gpu_speed_{tag}", figures, {"rows": rows, "episode": episode,
                                                    "cpu_references": refs, **head})  # fmt: skip
        for name, md in sections.items():
            update_section(f"{name}_{tag}", md)
        print(f"wrote benchmarks/results/gpu_speed_{tag}.json and {len(sections)} sections of "
              "BENCHMARKS.md", flush=True)  # fmt: skip
    return 1 if errors else 0


if __name__ == "__main__":
    raise SystemExit(main())
