"""MBPO against SAC alone on Gymnasium's InvertedPendulum-v5 (stepped in Python), by env steps.

MBPO runs `mbrax train mbpo --task InvertedPendulum-v5 --preset inverted-pendulum` (the paper's
values: an ensemble of 7 x 4 x 200, the 5 best rolling out, refitted to early stopping (at most
100 epochs) every 250 env steps; 100k one-step branched rollouts per refit; 10 SAC updates per
env step on minibatches of 256, 5% of them real; 500 random steps first; target entropy
-0.05). SAC alone runs `mbrax train sac` with the same networks (2 x 256), target entropy and
500 random steps, then one update per env step (its paper's ratio). Both evaluate the
deterministic policy over 10 episodes of a separate environment instance every 1000 env steps.
The paper's mark: a return of at least 950 (of 1000) within 5000 env steps.

The first seed runs MBPO then SAC, then SAC's other seeds (minutes each), then MBPO's. The runs
are resumable: each run directory under ``--out`` is continued where it stopped
(``--resume``, a new episode: the environment is not checkpointed) and the report is rewritten
after every run, so an interrupted benchmark reports how far it got; rerun the same command to
go on.

    nice -n 5 .venv/bin/python benchmarks/mbpo_gym.py --seeds 0 1 2 --steps 5000
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import git_rev, loaded, update_section, write_results  # noqa: E402
from _runs import advance  # noqa: E402
from _runs import metric_rows as rows  # noqa: E402

NAME = "mbpo_inverted_pendulum"
TASK = "InvertedPendulum-v5"
EVAL_EVERY = 1000
SOLVED = 950.0  # the paper's mark for InvertedPendulum
MBPO_FLAGS = ["--preset", "inverted-pendulum"]
SAC_FLAGS = ["--warmup-steps", "500", "--target-entropy", "-0.05", "--buffer-capacity",
             "100000", "--chunk-steps", "250"]  # fmt: skip
ALGOS = ("mbpo", "sac")


def start(seed: int) -> list[str]:
    """The flags of a new run of ``seed``."""
    return ["--task", TASK, "--seed", str(seed), "--eval-every", str(EVAL_EVERY)]


def machine() -> str:
    """``lscpu``'s model name, the cores, the JAX backend and the versions."""
    import jax

    model = "unknown CPU"
    try:
        out = subprocess.check_output(["lscpu"], text=True)
        model = next(ln.split(":", 1)[1].strip() for ln in out.splitlines()
                     if ln.startswith("Model name"))  # fmt: skip
    except (OSError, subprocess.CalledProcessError, StopIteration):
        pass
    return (f"{os.cpu_count()} cores ({model}), {jax.devices()[0].platform}, jax "
            f"{jax.__version__}, Python {sys.version.split()[0]}")  # fmt: skip


def today() -> str:
    try:
        return subprocess.check_output(["date", "+%F"], text=True).strip()
    except (OSError, subprocess.CalledProcessError):
        return time.strftime("%Y-%m-%d")


def _median(values: list[float]) -> float:
    import numpy as np

    return float(np.median(values))


def first_solved(table: list[dict]) -> int | None:
    """The first evaluation's env steps with a return of at least :data:`SOLVED`."""
    return next((int(r["env_steps"]) for r in table if r["return"] >= SOLVED), None)


def report(out: Path, seeds: list[int], steps: int, command: str, loads) -> None:
    runs = {(a, sd): rows(out / f"{a}-seed{sd}") for a in ALGOS for sd in seeds}
    ran = [sd for sd in seeds if any(runs[a, sd] for a in ALGOS)]
    marks = sorted({int(r["env_steps"]) for t in runs.values() for r in t})
    head = " | ".join(f"{a.upper()} seed {sd}" for a in ALGOS for sd in ran)
    lines = [f"| env steps | {head} | MBPO median (seeds) | SAC median (seeds) |",
             "|---" * (3 + len(ALGOS) * len(ran)) + "|"]  # fmt: skip

    def cell(a, sd, n, key="return"):
        r = next((r for r in runs[a, sd] if int(r["env_steps"]) == n), None)
        return None if r is None else r[key]

    def fmt(v):
        return "-" if v is None else f"{v:.1f}"

    for n in marks:
        vals = {(a, sd): cell(a, sd, n) for a in ALGOS for sd in ran}
        meds = []
        for a in ALGOS:
            got = [v for (b, _), v in vals.items() if b == a and v is not None]
            meds.append(f"{_median(got):.1f} ({len(got)})" if got else "-")
        lines.append(f"| {n} | " + " | ".join(fmt(v) for v in vals.values()) + " | "
                     + " | ".join(meds) + " |")  # fmt: skip
    solved, walls, reached, figures = [], [], {}, []
    for a in ALGOS:
        for sd in ran:
            t = runs[a, sd]
            reached[f"{a}-seed{sd}"] = int(t[-1]["env_steps"]) if t else 0
            if not t:
                continue
            s = first_solved(t)
            last = int(t[-1]["env_steps"])
            solved.append(f"{a.upper()} seed {sd}: " + (f"{s}" if s is not None else
                                                          f"not within {last}"))  # fmt: skip
            walls.append(f"{a.upper()} seed {sd}: {t[-1]['wall_s']:.0f} s to {last}")
            figures.append({"name": f"{a}_seed{sd}_return_at_{last}", "value": t[-1]["return"],
                            "unit": "return"})  # fmt: skip
            target = {"max": steps} if a == "mbpo" and s is not None else None
            figures.append({"name": f"{a}_seed{sd}_steps_to_{int(SOLVED)}", "value": s,
                            "unit": "env steps", "target": target})  # fmt: skip
            figures.append({"name": f"{a}_seed{sd}_wall_s", "value": t[-1]["wall_s"],
                            "unit": "s"})  # fmt: skip
    tables = {f"{a}-seed{sd}": t for (a, sd), t in runs.items()}
    write_results(NAME, figures, {"seeds": seeds, "reached_env_steps": reached,
                                  "runs": tables})  # fmt: skip
    load = f"1-minute load every 30 s: median {_median(loads):.1f}, up to {max(loads):.1f}"
    busy = ("other jobs shared the 2 cores" if loaded(loads)
            else "the cores were not shared")  # fmt: skip
    missing = [name for name in (f"{a}-seed{sd}" for a in ALGOS for sd in seeds)
               if reached.get(name, 0) < steps]  # fmt: skip
    todo = ("" if not missing else
            f" Not (fully) run: {', '.join(missing)} (rerun the command to continue).")  # fmt: skip
    md = f"""## MBPO on InvertedPendulum-v5 against SAC alone (Gymnasium, stepped in Python)

Machine: {machine()}; {busy} ({load}). Date: {today()}.
Commit: {git_rev()}. Command: `{command}`.
MBPO: `mbrax train mbpo --task {TASK} --preset inverted-pendulum` (the paper's values: an
ensemble of 7 x 4 x 200 refitted to early stopping (at most 100 epochs) every 250 env steps,
the 5 best rolling out; 100k one-step branched rollouts per refit; 10 SAC updates per env step
on minibatches of 256, 5% real; 500 random steps first; target entropy -0.05). SAC alone:
`mbrax train sac --task {TASK} {" ".join(SAC_FLAGS)}` (the same 2 x 256 networks, target
entropy and random steps, one update per env step). The environment is stepped in Python, one
jitted act and one jitted add-and-update call per env step. Returns: the deterministic policy
over 10 episodes of a separate environment instance every {EVAL_EVERY} env steps (at most
1000).{todo}

{chr(10).join(lines)}

Env steps to a return >= {SOLVED:.0f} (first evaluation): {"; ".join(solved) or "-"}.

Wall time (evaluations included): {"; ".join(walls) or "-"}.
"""
    update_section(NAME, md)


def cli() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--steps", type=int, default=5000, help="MBPO's and SAC's env steps")
    ap.add_argument("--algos", nargs="+", choices=ALGOS, default=list(ALGOS))
    ap.add_argument("--out", type=Path, default=Path("benchmarks/out/mbpo_gym"))
    a = ap.parse_args()
    command = "nice -n 5 .venv/bin/python benchmarks/mbpo_gym.py " + " ".join(sys.argv[1:])
    a.out.mkdir(parents=True, exist_ok=True)
    loads = [os.getloadavg()[0]]

    def sample_load() -> None:  # the 1-minute load every 30 s, for the machine line
        while True:
            time.sleep(30)
            loads.append(os.getloadavg()[0])

    threading.Thread(target=sample_load, daemon=True).start()
    flags = {"mbpo": MBPO_FLAGS, "sac": SAC_FLAGS}
    # the first seed of both first, then SAC's other seeds (minutes), then MBPO's (longer)
    first, rest = a.seeds[:1], a.seeds[1:]
    order = [(algo, sd) for sd in first for algo in a.algos]
    order += [(algo, sd) for algo in ("sac", "mbpo") if algo in a.algos for sd in rest]
    for algo, sd in order:
        advance(algo, a.out / f"{algo}-seed{sd}", a.steps, [*start(sd), *flags[algo]])
        loads.append(os.getloadavg()[0])
        report(a.out, a.seeds, a.steps, command.strip(), loads)


if __name__ == "__main__":
    cli()
