"""Recalibrated uncertainty: calibration before and after, and PETS's returns with and without.

    .venv/bin/python benchmarks/recalibration.py [--episodes 15] [--seeds 0 1 2] [--noise 0.2]

PETS on cartpole-swingup with ``--ensemble.recalibrate isotonic`` (the variance scale and the
isotonic map refitted after every fit, on the last episode), noise-free
and with heteroskedastic process noise, for the Gaussian ensemble and an MC-dropout model of the
same size. Each final model is diagnosed on the last episode (collected after its last fit):
the expected calibration error of its raw predictive distribution and of the recalibrated one,
one step (exact) and 10 steps (sampled particles through the raw and the recalibrated model),
and the rank correlation of the members' disagreement with the actual error (the epistemic
estimate). Then the returns of the noise-free ensemble with and without recalibration, over
``--seeds``. Every run is saved under benchmarks/out/recalibration/ as it ends, and a second
call skips the runs already there.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np

from _report import ROOT, machine, update_section, write_results
from mbrax import tasks
from mbrax.algos.pets import DEFAULT_ENSEMBLE, PETS, PETSConfig
from mbrax.data.buffer import episode_transitions
from mbrax.runs.diagnose import CAL_K, diagnose

OUT = ROOT / "benchmarks" / "out" / "recalibration"
DIMS = ["p", "v", "sin", "cos", "omega"]
DROPOUT = 0.1


def run(name: str, *, noise: float, dropout: float, recalibrate: str, seed: int, episodes: int):
    path = OUT / f"{name}.json"
    if path.exists():
        return json.loads(path.read_text())
    opts = dict(process_noise=noise, heteroskedastic=True) if noise > 0 else {}
    task = tasks.make("cartpole-swingup", **opts)
    ens = dataclasses.replace(DEFAULT_ENSEMBLE, dropout=dropout, recalibrate=recalibrate)
    cfg = PETSConfig(episodes=episodes, ensemble=ens)
    pets = PETS(task, cfg, seed=seed)
    t0 = time.perf_counter()
    rows = []
    for _ in range(episodes):
        rows.append(pets.run_episode())
        print(f"{name}: episode {rows[-1]['episode']} return {rows[-1]['return']:.1f}", flush=True)
    out = {"name": name, "noise": noise, "dropout": dropout, "recalibrate": recalibrate,
           "seed": seed, "returns": [float(r["return"]) for r in rows],
           "wall_s": time.perf_counter() - t0}  # fmt: skip
    if recalibrate != "none":
        held = [episode_transitions(pets.buffer, episodes - 1)]
        d = diagnose(pets.model, pets.params, np.asarray(pets.elites), held, CAL_K,
                     recalibrated=(pets.model, pets.params))  # fmt: skip
        out |= {"ece": d.ece.tolist(), "ece_after": d.ece_after.tolist(),
                "ece_k": d.ece_k.tolist(), "ece_k_after": d.ece_k_after.tolist(),
                "spearman": d.disagreement_error_corr,
                "scale": np.asarray(pets.params.cal.scale[0]).tolist()}  # fmt: skip
    OUT.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1) + "\n")
    return out


def fmt(v) -> str:
    return " / ".join(f"{x:.3f}" for x in v)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=15)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--noise", type=float, default=0.2)
    args = ap.parse_args()
    ep = args.episodes
    calib = {}
    for noise in (0.0, args.noise):
        for model, dropout in (("ensemble", 0.0), ("mc-dropout", DROPOUT)):
            name = f"{model}_noise{noise}_isotonic_seed0"
            calib[(noise, model)] = run(name, noise=noise, dropout=dropout, recalibrate="isotonic",
                                        seed=0, episodes=ep)  # fmt: skip
    returns = {}
    for seed in args.seeds:
        for recal in ("none", "isotonic"):
            name = f"ensemble_noise0.0_{recal}_seed{seed}"
            returns[(seed, recal)] = run(name, noise=0.0, dropout=0.0, recalibrate=recal,
                                         seed=seed, episodes=ep)  # fmt: skip
    cmd = (f"`.venv/bin/python benchmarks/recalibration.py --episodes {ep} --seeds "
           f"{' '.join(map(str, args.seeds))} --noise {args.noise}`")  # fmt: skip
    lines = [
        "## Recalibration: calibration before and after, ensemble and MC dropout",
        "",
        f"Machine: {machine()}. Date: {time.strftime('%Y-%m-%d')}. Command: {cmd}.",
        "",
        f"PETS on cartpole-swingup, {ep} episodes, seed 0, with `--ensemble.recalibrate "
        "isotonic`: after every fit a variance scale per dimension (temperature scaling) and an "
        "isotonic map of the predictive CDF are fitted on the last episode. The final model "
        "and its recalibration (fitted on the episode before) are diagnosed on the last "
        "episode, which it planned (held out). ECE per dimension (p / v / sin / cos / omega) "
        "of the raw predictive distribution and of the recalibrated one: one step exact, "
        f"{CAL_K} steps by sampled particles (8 per member) through the raw and the "
        f"recalibrated model. MC dropout: one network of the same size with dropout "
        f"{DROPOUT} on its hidden units, its 5 members fixed masks. Spearman: rank correlation "
        "of the members' disagreement with the actual one-step error.",
        "",
        "| noise | model | 1-step ECE raw | 1-step ECE recalibrated | mean raw -> recal. | "
        f"{CAL_K}-step ECE raw | {CAL_K}-step ECE recalibrated | Spearman | last return |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for (noise, model), r in calib.items():
        kind = "none" if noise == 0 else f"heteroskedastic {noise}"
        lines.append(f"| {kind} | {model} | {fmt(r['ece'])} | {fmt(r['ece_after'])} | "
                     f"**{np.mean(r['ece']):.3f} -> {np.mean(r['ece_after']):.3f}** | "
                     f"{fmt(r['ece_k'])} | {fmt(r['ece_k_after'])} | {r['spearman']:.2f} | "
                     f"{r['returns'][-1]:.1f} |")  # fmt: skip
    lines += [
        "",
        f"Returns of the noise-free ensemble without and with recalibration (mean of the last "
        f"3 of {ep} episodes, and the best):",
        "",
        "| seed | none: last 3 | none: best | isotonic: last 3 | isotonic: best |",
        "|---|---|---|---|---|",
    ]
    last3 = {k: float(np.mean(r["returns"][-3:])) for k, r in returns.items()}
    for seed in args.seeds:
        a, b = returns[(seed, "none")], returns[(seed, "isotonic")]
        lines.append(f"| {seed} | {last3[(seed, 'none')]:.1f} | {max(a['returns']):.1f} | "
                     f"{last3[(seed, 'isotonic')]:.1f} | {max(b['returns']):.1f} |")  # fmt: skip
    mean_none = np.mean([last3[(s, "none")] for s in args.seeds])
    mean_iso = np.mean([last3[(s, "isotonic")] for s in args.seeds])
    lines.append(f"| mean | {mean_none:.1f} | | {mean_iso:.1f} | |")
    update_section("recalibration", "\n".join(lines))
    figures = [{"name": f"ece_after_{m}_noise{n}", "value": float(np.mean(r["ece_after"])),
                "unit": "ECE"} for (n, m), r in calib.items()]  # fmt: skip
    figures += [
        {"name": "return_last3_none", "value": float(mean_none), "unit": "return"},
        {"name": "return_last3_isotonic", "value": float(mean_iso), "unit": "return"},
    ]
    write_results("recalibration", figures,
                  {"calibration": {f"{m}_noise{n}": r for (n, m), r in calib.items()},
                   "returns": {f"{s}_{k}": r for (s, k), r in returns.items()}})  # fmt: skip
    print("\n".join(lines))


if __name__ == "__main__":
    main()
