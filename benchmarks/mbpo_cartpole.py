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
import csv
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import RESULTS, loaded, machine, update_section, write_results  # noqa: E402
from mbrax.cli import main  # noqa: E402

TASK = "cartpole-swingup"
EVAL_EVERY = 1000
MARKS = (2000, 10000)  # the step counts compared
SAC_FLAGS = ["--warmup-steps", "400", "--chunk-steps", "200", "--buffer-capacity", "50000",
             "--hidden", "128", "128"]  # fmt: skip


def rows(run: Path) -> list[dict]:
    path = run / "metrics.csv"
    if not path.exists():
        return []
    with open(path) as f:
        return [{k: float(v) for k, v in r.items() if v != ""} for r in csv.DictReader(f)]


def advance(algo: str, run: Path, steps: int, flags: list[str], seed: int) -> None:
    """Run (or resume) ``algo``'s run in ``run`` up to ``steps`` env steps."""
    have = rows(run)
    if have and have[-1]["env_steps"] >= steps:
        return
    common = ["--steps", str(steps), "--quiet"]
    if (run / "config.json").exists() and have:
        argv = ["train", algo, "--resume", str(run), *common]
    else:
        if run.exists():
            for p in run.iterdir():  # a run stopped before its first checkpoint
                p.unlink()
            run.rmdir()
        argv = ["train", algo, "--task", TASK, "--seed", str(seed), "--eval-every",
                str(EVAL_EVERY), "--out", str(run), *flags, *common]  # fmt: skip
    code = main(argv)
    if code != 0:
        raise SystemExit(code)


def pets_returns() -> dict[int, float]:
    """PETS's median return over seeds of the episode ending at each step count."""
    import numpy as np

    path = RESULTS / "pets_cartpole.json"
    rets = np.asarray(json.loads(path.read_text())["returns"], float)  # [seeds, episodes]
    med = np.median(rets, axis=0)
    return {200 * (i + 1): float(r) for i, r in enumerate(med)}


def at(table: list[dict], steps: int) -> dict | None:
    return next((r for r in table if int(r["env_steps"]) == steps), None)


def report(mbpo_run: Path, sac_run: Path, command: str, seed: int, loads) -> None:
    mbpo, sac, pets = rows(mbpo_run), rows(sac_run), pets_returns()
    pets_last = max(pets)
    figures, lines = [], []
    steps_all = sorted({int(r["env_steps"]) for r in mbpo + sac})
    lines.append("| env steps | MBPO return | MBPO wall s | k | model buffer | model loss | "
                 "SAC return | SAC wall s | PETS return |")  # fmt: skip
    lines.append("|---|---|---|---|---|---|---|---|---|")
    fmt = lambda r, k, f="{:.1f}": "-" if r is None or k not in r else f.format(r[k])  # noqa: E731
    for n in steps_all:
        m, s = at(mbpo, n), at(sac, n)
        p = pets.get(n)
        p_txt = f"{p:.1f}" if p is not None else f"({pets[pets_last]:.1f} at {pets_last})"
        lines.append(f"| {n} | {fmt(m, 'return')} | {fmt(m, 'wall_s', '{:.0f}')} | "
                     f"{fmt(m, 'rollout_length', '{:.0f}')} | "
                     f"{fmt(m, 'model_buffer_size', '{:.0f}')} | "
                     f"{fmt(m, 'model_loss', '{:.3f}')} | {fmt(s, 'return')} | "
                     f"{fmt(s, 'wall_s', '{:.0f}')} | {p_txt} |")  # fmt: skip
    for n in MARKS:
        for name, table in (("mbpo", mbpo), ("sac", sac)):
            r = at(table, n)
            if r is not None:
                figures.append({"name": f"{name}_return_at_{n}", "value": r["return"],
                                "unit": "return"})  # fmt: skip
                figures.append({"name": f"{name}_wall_s_at_{n}", "value": r["wall_s"],
                                "unit": "s"})  # fmt: skip
        p = pets.get(n, pets[pets_last])
        note = None if n in pets else f"PETS's last episode, ending at {pets_last}"
        figures.append({"name": f"pets_return_at_{n}", "value": p, "unit": "return",
                        "note": note})  # fmt: skip
    reached = int(mbpo[-1]["env_steps"]) if mbpo else 0
    write_results("mbpo_cartpole", figures, {
        "seed": seed, "mbpo_reached_env_steps": reached,
        "mbpo": mbpo, "sac": sac, "pets_median_by_steps": pets})  # fmt: skip
    busy = "; other jobs shared the 2 cores" if loaded(loads) else ""
    md = f"""## MBPO on cartpole-swingup against SAC alone and PETS

Machine: {machine()}{busy}. Date: {time.strftime("%Y-%m-%d")}. Command: `{command}`.
Seed {seed}. MBPO: `mbrax train mbpo --preset cartpole-swingup` (the ensemble, 5 x 128 x 3,
refitted for at most 5 epochs every 200 env steps on all real data; 1000 branched rollouts per
refit from real states through a random one of the 4 elites per step; k from 1 to 10 over the
first 5 epochs of 1000 steps; 5 SAC updates per env step on minibatches of 256, 5% of them
real; SAC's networks 2 x 128; 400 random steps first). SAC alone: the same networks and 400
random steps, then one update per env step. Returns: the deterministic policy over 10
episodes. PETS: the median over seeds 0-2 of the training episode ending at that step count (section
pets_cartpole; its runs stop at 3000 steps, the last figure in brackets). MBPO reached
{reached} env steps so far (rerun the command to continue).

{chr(10).join(lines)}
"""
    update_section("mbpo_cartpole", md)


def cli() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=10_000, help="MBPO's and SAC's env steps")
    ap.add_argument("--stage", type=int, default=2000, help="MBPO env steps per stage")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/out/mbpo_cartpole"))
    a = ap.parse_args()
    command = "nice -n 10 .venv/bin/python benchmarks/mbpo_cartpole.py " + " ".join(sys.argv[1:])
    mbpo_run, sac_run = a.out / f"mbpo-seed{a.seed}", a.out / f"sac-seed{a.seed}"
    a.out.mkdir(parents=True, exist_ok=True)
    loads = []
    mbpo_flags = ["--preset", TASK]
    first = min(MARKS[0], a.steps)
    advance("mbpo", mbpo_run, first, mbpo_flags, a.seed)
    loads.append(os.getloadavg()[0])
    advance("sac", sac_run, a.steps, SAC_FLAGS, a.seed)
    loads.append(os.getloadavg()[0])
    report(mbpo_run, sac_run, command.strip(), a.seed, loads)
    n = first
    while n < a.steps:
        n = min(n + a.stage, a.steps)
        advance("mbpo", mbpo_run, n, mbpo_flags, a.seed)
        loads.append(os.getloadavg()[0])
        report(mbpo_run, sac_run, command.strip(), a.seed, loads)


if __name__ == "__main__":
    cli()
