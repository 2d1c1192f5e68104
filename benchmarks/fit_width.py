"""A model fit on a large replay buffer that holds little data: one epoch of the ensemble fit
shuffling every slot of the buffer (the old epoch, ``width=None``) against the epoch shuffling
only ``window_width`` positions (what ``models.fit.fit`` runs), side by side in one process,
interleaved; the params of both are checked to be equal. PETS's default ensemble (5 x 200 x 4,
Gaussian) on cart-pole-sized transitions (5-d observations, 1-d actions).

    .venv/bin/python benchmarks/fit_width.py --capacity 3000000 --data 5000 --write
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import loaded, machine, update_section, write_results  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--capacity", type=int, default=3_000_000)
    p.add_argument("--data", type=int, default=5_000)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--write", action="store_true")
    args = p.parse_args()

    import jax
    import jax.numpy as jnp

    from mbrax.data.buffer import buffer_add, buffer_init
    from mbrax.models.ensemble import ModelConfig
    from mbrax.models.fit import FitConfig, _fitter, window_width
    from mbrax.types import Transition

    loads = [os.getloadavg()[0]]
    n, cap, D, A = args.data, args.capacity, 5, 1
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n, D)).astype(np.float32)
    act = rng.uniform(-1, 1, (n, A)).astype(np.float32)
    nxt = (obs + 0.05 * rng.normal(size=(n, D))).astype(np.float32)
    ends, eid = (np.arange(n) % 200) == 199, (np.arange(n) // 200).astype(np.int32)
    trs = Transition(obs, act, rng.normal(size=n).astype(np.float32), nxt, np.zeros(n, bool),
                     ends, eid)  # fmt: skip
    buf = buffer_add(buffer_init(cap, D, A), jax.tree.map(jnp.asarray, trs))
    cfg, fitting = ModelConfig(), FitConfig()
    model, opt, prepare, epoch, score, _ = _fitter(cfg, D, A, fitting)
    params, data = prepare(model.init(jax.random.PRNGKey(0)), buf, jax.random.PRNGKey(1))
    state = opt.init(params)
    width = window_width(int(data.n_train), cap)
    key = jax.random.PRNGKey(2)
    outs = {}
    for w in (None, width):  # compile, and check the two agree
        outs[w] = jax.block_until_ready(epoch(params, state, data, key, w))
    pairs = zip(jax.tree.leaves(outs[None]), jax.tree.leaves(outs[width]), strict=True)
    same = all(bool(jnp.all(a == b)) for a, b in pairs)
    times = {None: [], width: []}
    for _ in range(args.rounds):
        for w in (None, width):
            t = time.perf_counter()
            jax.block_until_ready(epoch(params, state, data, key, w))
            times[w].append(time.perf_counter() - t)
    full, narrow = (float(np.median(times[w])) for w in (None, width))
    loads.append(os.getloadavg()[0])
    busy = "; other jobs shared the cores" if loaded(loads) else ""
    print(f"capacity {cap}, {int(data.n_train)} training windows: epoch over every slot "
          f"{1e3 * full:.0f} ms, over {width} positions {1e3 * narrow:.0f} ms "
          f"({full / narrow:.1f}x); equal: {same}")  # fmt: skip
    if args.write:
        write_results("fit_width", [{"name": "fit_epoch_speedup", "value": full / narrow,
                                     "unit": "x"}],
                      {"capacity": cap, "data": n, "width": width, "full_s": times[None],
                       "narrow_s": times[width], "equal": same, "loads": loads})  # fmt: skip
        md = f"""## Model fit on a large buffer: the epoch's shuffle over the data, not the capacity

Machine: {machine()}{busy}. Date: {time.strftime("%Y-%m-%d")}. Command: `.venv/bin/python \
benchmarks/fit_width.py --capacity {cap} --data {n} --write`.

One epoch of PETS's default ensemble fit (5 x 200 x 4, Gaussian, batch 256) on {n} transitions
({int(data.n_train)} training windows) in a buffer of {cap} slots, medians of {args.rounds}
interleaved rounds in one process: shuffling every slot (the epoch before this change) took
{1e3 * full:.0f} ms, shuffling the first {width} positions (`models.fit.window_width`, what
`fit` now runs) {1e3 * narrow:.0f} ms: **{full / narrow:.1f}x**. Params, optimiser state and
loss of the two are {"bit for bit equal" if same else "NOT equal"}. (The holdout score's sort,
once per epoch before, is now done once per fit in `prepare`; not timed here.)
"""
        update_section("fit_width", md)


if __name__ == "__main__":
    main()
