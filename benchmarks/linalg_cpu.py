"""Matrix solves on CPU: LAPACK's forms (as mbrax used them) against mbrax.linalg's, side by side.

    .venv/bin/python benchmarks/linalg_cpu.py [--sizes 8 16 32 64 128 200 256] [--repeats 10]
        [--rounds 2] [--gp-points 64 200] [--skip-e2e]

jaxlib runs CPU triangular solves, Cholesky and LU factorisations as LAPACK/BLAS calls into
scipy's OpenBLAS, which threads them above some size. Three forms of each operation are timed
in the same process, interleaved (round after round, min and median over the calls of all
rounds): ``lapack`` (jax's call, OpenBLAS with its default thread count), ``lapack-1t`` (the
same call with OpenBLAS set to one thread through its ``set_num_threads``: the diagnosis) and
``mbrax`` (``mbrax.linalg``). ``lapack (O0)`` is the lapack form in a subprocess under
``XLA_FLAGS=--xla_backend_optimization_level=0``, run between the rounds.

End to end (``before``: the GP code with the LAPACK forms put back in place of mbrax.linalg's,
``after``: as it is; interleaved, compilation excluded): a GP fit (100 L-BFGS iterations, 5
inputs, 4 outputs) at each ``--gp-points``, and one PILCO iteration on cart-pole (GP fit, then
policy search with an RBF controller). Results go to benchmarks/results/linalg_cpu.json and
BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import glob
import json
import os
import subprocess
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy  # noqa: E402
from jax import lax  # noqa: E402
from jax.scipy.linalg import cho_solve, solve_triangular  # noqa: E402

from _report import loaded, machine, update_section, write_results  # noqa: E402
from mbrax import linalg  # noqa: E402


def _openblas():
    """scipy's OpenBLAS (the library jaxlib's CPU LAPACK kernels call), or None."""
    libs = os.path.join(os.path.dirname(scipy.__file__), "..", "scipy.libs")
    for path in glob.glob(os.path.join(libs, "libscipy_openblas*.so")):
        lib = ctypes.CDLL(path)
        if hasattr(lib, "scipy_openblas_set_num_threads"):
            return lib
    return None


BLAS = _openblas()
DEFAULT_THREADS = BLAS.scipy_openblas_get_num_threads() if BLAS else None


@contextlib.contextmanager
def blas_threads(n: int | None):
    if BLAS is None or n is None:
        yield
        return
    BLAS.scipy_openblas_set_num_threads(n)
    try:
        yield
    finally:
        BLAS.scipy_openblas_set_num_threads(DEFAULT_THREADS)


def _spd(n: int, dtype, seed: int = 0) -> np.ndarray:
    """A kernel-like SPD matrix: an SE Gram matrix of random points plus noise 1e-2 (cond ~
    1e3-1e4, as a fitted GP's)."""
    x = np.random.default_rng(seed).normal(size=(n, 3))
    d2 = ((x[:, None] - x[None]) ** 2).sum(-1)
    return (np.exp(-0.5 * d2) + 1e-2 * np.eye(n)).astype(dtype)


def _ops(n: int, dtype):
    """name -> (reference fn, mbrax fn, args)."""
    K = jnp.asarray(_spd(n, dtype))
    L = jnp.linalg.cholesky(K)
    eye = jnp.eye(n, dtype=dtype)
    B = jnp.asarray(np.random.default_rng(1).normal(size=(n, n)).astype(dtype))
    Lb = jnp.stack([L, L * 1.1, L * 0.9, L * 1.2])

    def gsum(chol):
        return jax.grad(lambda K: jnp.sum(jnp.sin(chol(K))))

    return {
        "solve L X = I": (lambda L: solve_triangular(L, eye, lower=True), linalg.tril_inverse,
                          (L,)),
        "solve L^T X = B": (lambda L, B: solve_triangular(L, B, lower=True, trans=1),
                            lambda L, B: linalg.tril_solve(L, B, trans=True), (L, B)),
        "solve X L = B (right)": (
            lambda L, B: lax.linalg.triangular_solve(L, B, left_side=False, lower=True),
            lambda L, B: B @ linalg.tril_inverse(L), (L, B)),
        "solve L X = I, batch 4": (
            jax.vmap(lambda L: solve_triangular(L, eye, lower=True)), linalg.tril_inverse, (Lb,)),
        "solve L x = b (vector)": (lambda L, B: solve_triangular(L, B[0], lower=True),
                                   lambda L, B: linalg.tril_solve(L, B[0]), (L, B)),
        "(L L^T)^-1": (lambda L: cho_solve((L, True), eye), linalg.cho_inverse, (L,)),
        "cholesky": (jnp.linalg.cholesky, linalg.cholesky, (K,)),
        "grad of cholesky": (gsum(jnp.linalg.cholesky), gsum(linalg.cholesky), (K,)),
        "inv (LU) / SPD inverse": (jnp.linalg.inv, lambda K: linalg.cho_inverse(
            linalg.cholesky(K)), (K,)),
    }  # fmt: skip


def _time(f, args, repeats: int) -> list[float]:
    jax.block_until_ready(f(*args))
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(f(*args))
        out.append(time.perf_counter() - t)
    return out


def worker(sizes, dtypes, repeats: int) -> dict:
    """The lapack form of every op, in this process (run under other XLA_FLAGS)."""
    res = {}
    for dt in dtypes:
        for n in sizes:
            for name, (ref, _, args) in _ops(n, dt).items():
                res[f"{dt}|{n}|{name}"] = _time(jax.jit(ref), args, repeats)
    return res


def micro(sizes, dtypes, repeats: int, rounds: int) -> dict:
    times: dict = {}
    jitted = {}
    for dt in dtypes:
        for n in sizes:
            for name, (ref, new, args) in _ops(n, dt).items():
                jitted[(dt, n, name)] = (jax.jit(ref), jax.jit(new), args)
    cmd = [sys.executable, __file__, "--worker", "--repeats", str(repeats),
           "--sizes", *map(str, sizes), "--dtypes", *dtypes]  # fmt: skip
    env = {**os.environ, "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") +
                                       " --xla_backend_optimization_level=0").strip()}  # fmt: skip
    for _ in range(rounds):
        for key, (ref, new, args) in jitted.items():
            t = times.setdefault(key, {"lapack": [], "lapack-1t": [], "mbrax": [],
                                       "lapack (O0)": []})  # fmt: skip
            t["lapack"] += _time(ref, args, repeats)
            with blas_threads(1):
                t["lapack-1t"] += _time(ref, args, repeats)
            t["mbrax"] += _time(new, args, repeats)
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout
        for k, v in json.loads(out.strip().splitlines()[-1]).items():
            dt, n, name = k.split("|")
            times[(dt, int(n), name)]["lapack (O0)"] += v
    return times


def _errors(sizes, dtypes) -> dict:
    """max |fast - reference| / max |reference| per op (the vector op compares one solve)."""
    err = {}
    for dt in dtypes:
        for n in sizes:
            for name, (ref, new, args) in _ops(n, dt).items():
                r, f = np.asarray(ref(*args), np.float64), np.asarray(new(*args), np.float64)
                err[(dt, n, name)] = float(np.max(np.abs(f - r)) / np.max(np.abs(r)))
    return err


# --------------------------------------------------------------------------------------------
# End to end: the GP code with LAPACK's forms put back, against the code as it is


def _ref_tril_inverse(L):
    eye = jnp.broadcast_to(jnp.eye(L.shape[-1], dtype=L.dtype), L.shape)
    return lax.linalg.triangular_solve(L, eye, left_side=True, lower=True)


def _ref_cho_inverse(L):
    eye = jnp.broadcast_to(jnp.eye(L.shape[-1], dtype=L.dtype), L.shape)
    return cho_solve((L, True), eye)


_REFERENCE = {"cholesky": jnp.linalg.cholesky, "tril_inverse": _ref_tril_inverse,
              "cho_inverse": _ref_cho_inverse}  # fmt: skip


@contextlib.contextmanager
def variant(name: str):
    """``before``: mbrax.linalg's functions replaced by the LAPACK forms mbrax used (the jit
    caches cleared on the way in and out, so every program is traced in its variant)."""
    saved = {k: getattr(linalg, k) for k in _REFERENCE}
    jax.clear_caches()
    if name == "before":
        for k, f in _REFERENCE.items():
            setattr(linalg, k, f)
    try:
        yield
    finally:
        for k, f in saved.items():
            setattr(linalg, k, f)
        jax.clear_caches()


def _gp_data(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-2, 2, size=(n, 5))
    Y = np.stack([np.sin(X[:, 0]) * X[:, 1], np.cos(X[:, 2]), X[:, 3] * X[:, 4],
                  np.sin(X.sum(1))], 1) + 0.05 * rng.normal(size=(n, 4))  # fmt: skip
    return X, Y


def e2e(gp_points, rounds: int) -> dict:
    from mbrax.algos.pilco import PILCO, PILCOConfig
    from mbrax.models.gp import fit_gp
    from mbrax.tasks.cartpole import cartpole_swingup

    jobs = {}
    for n in gp_points:
        X, Y = _gp_data(n)
        jobs[f"GP fit, {n} points"] = lambda X=X, Y=Y: fit_gp(X, Y, iterations=100)
    cfg = PILCOConfig(trials=3, policy_iterations=30, restarts=1, gp_iterations=100)
    agent = PILCO(cartpole_swingup(dt=0.1, episode_len=40), cfg, seed=0)
    agent.run_trial()  # the random trial: 40 points, the GP training set padded to 64
    state = agent.state
    jobs["PILCO iteration (64-point GP, 30 policy steps)"] = lambda: agent.iterate(state)[1]
    times: dict = {k: {"before": [], "after": []} for k in jobs}
    outs: dict = {}
    for _ in range(rounds):
        for v in ("after", "before"):
            with variant(v):
                for k, job in jobs.items():
                    jax.block_until_ready(job())  # compile
                    t = time.perf_counter()
                    out = jax.block_until_ready(job())
                    times[k][v].append(time.perf_counter() - t)
                    outs[(k, v)] = out
    agree = {}
    for k in jobs:
        a, b = outs[(k, "after")], outs[(k, "before")]
        if isinstance(a, dict):  # the PILCO row: its predicted cost
            agree[k] = abs(a["predicted_cost"] - b["predicted_cost"])
        else:  # the GP's hyperparameters
            agree[k] = max(float(np.max(np.abs(np.asarray(getattr(a, f)) -
                                               np.asarray(getattr(b, f)))))
                           for f in ("log_ell", "log_sf", "log_sn"))  # fmt: skip
    return {"times": times, "agree": agree}


def _ms(ts) -> str:
    return f"{1e3 * min(ts):.3g} / {1e3 * float(np.median(ts)):.3g}"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[8, 16, 32, 64, 128, 200, 256])
    ap.add_argument("--dtypes", nargs="+", default=["float64", "float32"])
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--gp-points", type=int, nargs="+", default=[64, 200])
    ap.add_argument("--skip-e2e", action="store_true")
    ap.add_argument("--worker", action="store_true")
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(worker(args.sizes, args.dtypes, args.repeats)))
        return
    loads = [os.getloadavg()[0]]
    t0 = time.perf_counter()
    times = micro(args.sizes, args.dtypes, args.repeats, args.rounds)
    err = _errors(args.sizes, args.dtypes)
    loads.append(os.getloadavg()[0])
    res = None if args.skip_e2e else e2e(args.gp_points, args.rounds)
    loads.append(os.getloadavg()[0])

    cols = ("lapack", "lapack (O0)", "lapack-1t", "mbrax")
    lines = ["| dtype | n | operation | " + " | ".join(f"{c} ms" for c in cols)
             + " | lapack / mbrax (median) | rel. error |",
             "|---|---|---|" + "---|" * (len(cols) + 2)]  # fmt: skip
    figures = []
    for (dt, n, name), t in times.items():
        ratio = float(np.median(t["lapack"]) / np.median(t["mbrax"]))
        lines.append(f"| {dt} | {n} | {name} | " + " | ".join(_ms(t[c]) for c in cols)
                     + f" | {ratio:.3g} | {err[(dt, n, name)]:.1e} |")  # fmt: skip
        figures.append({"name": f"{dt} n={n} {name}: lapack / mbrax (median)", "value": ratio,
                        "unit": "x"})  # fmt: skip
    e2e_lines = []
    if res is not None:
        e2e_lines = ["| workload | before s (min / median) | after s | before / after | "
                     "max difference |", "|---|---|---|---|---|"]  # fmt: skip
        for k, t in res["times"].items():
            ratio = float(np.median(t["before"]) / np.median(t["after"]))
            e2e_lines.append(f"| {k} | {min(t['before']):.3g} / {np.median(t['before']):.3g} "
                             f"| {min(t['after']):.3g} / {np.median(t['after']):.3g} "
                             f"| {ratio:.3g} | {res['agree'][k]:.1e} |")  # fmt: skip
            figures.append({"name": f"{k}: before / after (median)", "value": ratio,
                            "unit": "x"})  # fmt: skip
    write_results("linalg_cpu", figures, {"loads": loads, "openblas_threads": DEFAULT_THREADS})
    cmd = ".venv/bin/python benchmarks/linalg_cpu.py" + "".join(
        f" {a}" for a in sys.argv[1:])  # fmt: skip
    busy = " (other jobs shared the cores)" if loaded(loads) else ""
    md = "\n".join([
        "## Matrix solves on CPU: LAPACK's forms against mbrax.linalg",
        "",
        f"Machine: {machine()}; OpenBLAS (scipy's, which jaxlib's CPU LAPACK kernels call) on "
        f"{DEFAULT_THREADS} threads by default; load average "
        f"{', '.join(f'{x:.1f}' for x in loads)}{busy}. Date: {time.strftime('%Y-%m-%d')}. "
        f"Command: `{cmd}`; {time.perf_counter() - t0:.0f} s.",
        "",
        "Milliseconds per jitted call, min / median over "
        f"{args.rounds} interleaved rounds of {args.repeats} calls: `lapack` as jax calls it, "
        "`lapack (O0)` the same in a subprocess at XLA's backend optimisation level 0, "
        "`lapack-1t` the same with OpenBLAS set to one thread in this process, `mbrax` the "
        "form of `mbrax.linalg` (tril_inverse, tril_solve, cho_inverse, cholesky). Relative "
        "error: max |mbrax - lapack| / max |lapack| (SE Gram matrices of random points, noise "
        "1e-2).",
        "",
        *lines,
        "",
        "End to end, seconds per call after compilation (`before`: the GP code with the LAPACK "
        "forms put back in place of mbrax.linalg's; `after`: as committed); max difference: of "
        "the fitted log hyperparameters, of PILCO's predicted cost.",
        "",
        *e2e_lines,
    ])  # fmt: skip
    update_section("linalg_cpu", md)
    print(md)


if __name__ == "__main__":
    main()
