"""The shortened PETS that the seed benchmarks run (`pets_seeds.py`, `sweep_seeds.py`): iCEM
population 100, 3 iterations, horizon 15, 6 particles, 3 members of 2 x 64, 10 fit epochs, on
cartpole-swingup; each script sets its own episodes. And the load sampler both report."""

from __future__ import annotations

import os
import threading

TASK = "cartpole-swingup"
SHORT = {"particles": 6, "planner.population": 100, "planner.iterations": 3,
         "planner.horizon": 15, "planner.elites": 10, "ensemble.members": 3,
         "ensemble.hidden": [64, 64], "fitting.max_epochs": 10}  # fmt: skip


def flags(fixed: dict) -> list[str]:
    """`mbrax train pets` flags for the config fields ``fixed`` on :data:`TASK`."""
    from mbrax.cli.sweep_spec import flag

    out = ["--task", TASK]
    for k, v in fixed.items():
        out += flag(k, v)
    return out


class Loads:
    """The 1-minute load average, sampled every 10 s while a phase runs."""

    def __init__(self):
        self.samples: list[float] = []
        self._stop = threading.Event()

    def __enter__(self):
        def sample():
            while not self._stop.wait(10):
                self.samples.append(os.getloadavg()[0])

        self.samples.append(os.getloadavg()[0])
        self._thread = threading.Thread(target=sample, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.samples.append(os.getloadavg()[0])
