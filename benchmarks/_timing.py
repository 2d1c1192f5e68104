"""Timing of jitted programs on whichever device JAX runs them: trace, compile and steady calls.

Shared by ``gpu_speed.py``; kept apart so that the measurement itself reads in one place.
"""

from __future__ import annotations

import re
import resource
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import numpy as np


class Timed(NamedTuple):
    """A jitted program's costs: trace (to StableHLO) and XLA compile in seconds, the first run
    of the compiled program (s), and the wall time of each steady call (s), every call waited
    for with ``block_until_ready`` (what a control loop that needs the result sees)."""

    trace_s: float
    compile_s: float
    first_s: float
    calls_s: list[float]

    @property
    def median_s(self) -> float:
        return float(np.median(self.calls_s))


def timed(
    fn: Callable,
    args: tuple,
    *,
    reps: int,
    max_s: float,
    chain: Callable[[tuple, object], tuple] | None = None,
) -> Timed:
    """Trace, compile and time ``jax.jit(fn)`` at ``args``.

    ``reps`` steady calls at most, and fewer once they have taken ``max_s`` seconds (at least
    one); ``chain(args, out) -> args`` makes each call's arguments from the last call's output
    (a planner's warm start, a training state), so the calls are the loop a user runs.
    """
    t0 = time.perf_counter()
    lowered = jax.jit(fn).lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    t3 = time.perf_counter()
    calls = []
    for _ in range(max(1, reps)):
        if chain is not None:
            args = chain(args, out)
        ts = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        calls.append(time.perf_counter() - ts)
        if sum(calls) > max_s:
            break
    return Timed(t1 - t0, t2 - t1, t3 - t2, calls)


class Budget:
    """The wall-clock budget of a whole run: what is left, and whether an optional part fits."""

    def __init__(self, seconds: float):
        self.t0, self.seconds = time.perf_counter(), float(seconds)
        self.skipped: list[str] = []

    def used(self) -> float:
        return time.perf_counter() - self.t0

    def left(self) -> float:
        return self.seconds - self.used()

    def allows(self, what: str, needs_s: float) -> bool:
        """Whether ``needs_s`` more seconds fit; a part that does not is recorded as skipped."""
        if self.left() >= needs_s:
            return True
        self.skipped.append(what)
        print(f"skipped (budget: {self.left():.0f} s left, needs about {needs_s:.0f} s): {what}",
              flush=True)  # fmt: skip
        return False


def cpu_s() -> float:
    """This process's CPU seconds so far (user and system, all its threads)."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def interleaved(fns: dict[str, Callable], rounds: int, reps: int = 5):
    """``(wall, cpu)``: for each of ``fns`` (zero-argument calls, each run twice first to compile
    and warm up), the milliseconds per call of every round, wall clock and CPU, the functions
    taking turns within each round of ``reps`` calls apiece."""
    for f in fns.values():
        jax.block_until_ready(f())
        jax.block_until_ready(f())
    wall: dict[str, list[float]] = {k: [] for k in fns}
    cpu: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(rounds):
        for k, f in fns.items():
            t0, c0 = time.perf_counter(), cpu_s()
            for _ in range(reps):
                jax.block_until_ready(f())
            wall[k].append(1e3 * (time.perf_counter() - t0) / reps)
            cpu[k].append(1e3 * (cpu_s() - c0) / reps)
    return wall, cpu


def device_facts() -> dict:
    """The default device in words: its kind, platform, compute capability (CUDA), and the
    float32 matmul precision in force (``jax_default_matmul_precision``)."""
    dev = jax.devices()[0]
    facts = {"device_kind": dev.device_kind, "platform": dev.platform,
             "device_count": jax.device_count()}  # fmt: skip
    cc = getattr(dev, "compute_capability", None)
    if cc is not None:
        facts["compute_capability"] = str(cc)
    facts["matmul_precision"] = matmul_precision(jax.config.jax_default_matmul_precision)
    return facts


def matmul_precision(setting: str | None, platform: str | None = None) -> str:
    """What float32 matmuls and convolutions compute in under ``setting`` (the value of
    ``jax_default_matmul_precision``) on ``platform`` (the default device's)."""
    platform = platform or jax.devices()[0].platform
    if setting is not None:
        full = " (full float32)" if str(setting).lower() in ("float32", "highest") else ""
        return f"jax_default_matmul_precision={setting!r}{full}"
    if platform == "gpu":
        cc = getattr(jax.devices()[0], "compute_capability", None)
        try:
            tensor_cores = cc is not None and float(cc) >= 8.0
        except ValueError:
            tensor_cores = False
        if tensor_cores:
            return "JAX's default (TF32 on this GPU's tensor cores for float32 matmuls)"
        return "JAX's default (full float32: no TF32 on this GPU)"
    return "JAX's default (full float32 on this platform)"


def slug(text: str) -> str:
    """``NVIDIA H100 80GB HBM3`` -> ``nvidia_h100_80gb_hbm3``: a device kind as a section name."""
    return re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_") or "device"
