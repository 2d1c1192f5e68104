"""MBPO on cartpole-swingup (200-step episodes) against SAC alone and PETS, by env steps.

MBPO runs `mbrax train mbpo --preset cartpole-swingup` (a refit every 200 env steps, 1000
rollouts per refit, k from 1 to 10 over 5 epochs, 5 SAC updates per env step, 5% real data), SAC
alone `mbrax train sac` with the same networks (2 x 128), the same 400 random steps and one
update per env step (its paper's ratio); both evaluate the deterministic policy over 10 episodes
every 1000 env steps. PETS's returns are those of benchmarks/results/pets_cartpole.json (the
episode that ends at the step count, median over its seeds). The runs are resumable: the script
continues each run directory where it stopped (``--resume``) and rewrites the results after
every stage, so an interrupted benchmark reports how far it got; rerun the same command to go
on.

    nice -n 10 .venv/bin/python benchmarks/mbpo_cartpole.py --steps 10000
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import RESULTS, loaded, machine, update_section, write_results  # noqa: E402
from _runs import advance  # noqa: E402
from _runs import metric_rows as rows  # noqa: E402

TASK = "cartpole-swingup"
EVAL_EVERY = 1000
MARKS = (2000, 10000)  # the step counts compared
SAC_FLAGS = ["--warmup-steps", "400", "--chunk-steps", "200", "--buffer-capacity", "50000",
             "--hidden", "128", "128"]  # fmt: skip


def pets_returns() -> dict[int, float]:
    """PETS's median return over seeds of the episode ending at each step count."""
    import numpy as np

    path = RESULTS / "pets_cartpole.json"
    rets = np.asarray(json.loads(path.read_text())["returns"], float)  # [seeds, episodes]
    med = np.median(rets, axis=0)
    return {200 * (i + 1): float(r) for i, r in enumerate(med)}


def at(table: list[dict], steps: int) -> dict | None:
    return next((r for r in table if int(r["env_steps"]) == steps), None)


def _median(values: list[float]) -> float:
    import numpy as np

    return float(np.median(values))


def report(out: Path, seeds: list[int], command: str, loads) -> None:
    runs = {(algo, sd): rows(out / f"{algo}-seed{sd}") for algo in ("mbpo", "sac") for sd in seeds}
    pets = pets_returns()
    pets_last = max(pets)
    steps_all = sorted({int(r["env_steps"]) for t in runs.values() for r in t})
    lines = ["| env steps | MBPO (seeds " + ", ".join(map(str, seeds)) + ") | MBPO median | k | "
             "SAC alone | SAC median | PETS |", "|---|---|---|---|---|---|---|"]  # fmt: skip

    def cells(algo: str, n: int, key: str = "return") -> list[float]:
        return [r[key] for sd in seeds if (r := at(runs[algo, sd], n)) is not None]

    for n in steps_all:
        m, s_ = cells("mbpo", n), cells("sac", n)
        k = cells("mbpo", n, "rollout_length")
        p = pets.get(n)
        p_txt = f"{p:.1f}" if p is not None else f"({pets[pets_last]:.1f} at {pets_last})"
        lines.append(f"| {n} | {' / '.join(f'{v:.1f}' for v in m) or '-'} | "
                     f"{f'{_median(m):.1f}' if m else '-'} | {int(k[0]) if k else '-'} | "
                     f"{' / '.join(f'{v:.1f}' for v in s_) or '-'} | "
                     f"{f'{_median(s_):.1f}' if s_ else '-'} | {p_txt} |")  # fmt: skip
    figures, walls = [], []
    for n in MARKS:
        for algo in ("mbpo", "sac"):
            rets, wall = cells(algo, n), cells(algo, n, "wall_s")
            if rets:
                figures.append({"name": f"{algo}_median_return_at_{n}", "value": _median(rets),
                                "unit": "return", "seeds": len(rets)})  # fmt: skip
                figures.append({"name": f"{algo}_median_wall_s_at_{n}", "value": _median(wall),
                                "unit": "s", "seeds": len(wall)})  # fmt: skip
                walls.append(f"{algo.upper()} {_median(wall):.0f} s to {n}")
        p = pets.get(n, pets[pets_last])
        note = None if n in pets else f"PETS's last episode, ending at {pets_last}"
        figures.append({"name": f"pets_median_return_at_{n}", "value": p, "unit": "return",
                        "note": note})  # fmt: skip
    reached = {sd: int(runs["mbpo", sd][-1]["env_steps"]) if runs["mbpo", sd] else 0
               for sd in seeds}  # fmt: skip
    write_results("mbpo_cartpole", figures, {
        "seeds": seeds, "mbpo_reached_env_steps": reached,
        "runs": {f"{a}-seed{sd}": t for (a, sd), t in runs.items()},
        "pets_median_by_steps": pets})  # fmt: skip
    busy = "; other jobs shared the 2 cores" if loaded(loads) else ""
    got = ", ".join(f"seed {sd}: {n}" for sd, n in reached.items())
    if min(reached.values()) < max(MARKS):
        got += " (rerun the command to continue)"
    md = f"""## MBPO on cartpole-swingup against SAC alone and PETS

Machine: {machine()}{busy}. Date: {time.strftime("%Y-%m-%d")}. Command: `{command}`.
MBPO: `mbrax train mbpo --preset cartpole-swingup` (the ensemble, 5 x 128 x 3, refitted for at
most 5 epochs every 200 env steps on all real data; 1000 branched rollouts per refit from real
states through a random one of the 4 elites per step; k from 1 to 10 over the first 5 epochs of
1000 steps; 5 SAC updates per env step on minibatches of 256, 5% of them real; SAC's networks
2 x 128; 400 random steps first). SAC alone: `mbrax train sac` with the same networks and 400
random steps, then one update per env step. Returns: the deterministic policy over 10
episodes. PETS: the median over seeds 0-2 of the training episode ending at that step count
(section pets_cartpole; its runs stop at 3000 steps, the last figure in brackets). MBPO's env
steps reached: {got}.

{chr(10).join(lines)}

Wall time (median over seeds, evaluations included): {"; ".join(walls) or "-"}.
"""
    update_section("mbpo_cartpole", md)


def cli() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--steps", type=int, default=10_000, help="MBPO's and SAC's env steps")
    ap.add_argument("--stage", type=int, default=2000, help="MBPO env steps per stage")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/out/mbpo_cartpole"))
    a = ap.parse_args()
    command = "nice -n 10 .venv/bin/python benchmarks/mbpo_cartpole.py " + " ".join(sys.argv[1:])
    a.out.mkdir(parents=True, exist_ok=True)
    loads = []
    mbpo_flags = ["--preset", TASK]

    def stage(algo: str, n: int, flags: list[str]) -> None:
        for sd in a.seeds:
            start = ["--task", TASK, "--seed", str(sd), "--eval-every", str(EVAL_EVERY)]
            advance(algo, a.out / f"{algo}-seed{sd}", n, [*start, *flags])
            loads.append(os.getloadavg()[0])
            report(a.out, a.seeds, command.strip(), loads)

    n = min(MARKS[0], a.steps)
    stage("mbpo", n, mbpo_flags)
    stage("sac", a.steps, SAC_FLAGS)
    while n < a.steps:
        n = min(n + a.stage, a.steps)
        stage("mbpo", n, mbpo_flags)


if __name__ == "__main__":
    cli()
