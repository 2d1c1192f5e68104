"""Model-free fine-tuning on cartpole-swingup (Nagabandi et al. 2018): SAC started from a
distilled MPC student against SAC from scratch, by env steps.

The student is `mbrax train distill`'s DAgger student of PETS's iCEM through the true dynamics
(the oracle teacher; 8 rollouts per iteration, a 128 x 128 tanh MLP, 2000 fit steps, action
noise 0.2). Fine-tuning is `mbrax train finetune --distill DIR`: the SAC actor is the
student's copy (its architecture), the critics 2 x 128 ReLU and fresh; the imitated policy
acts from the first step, 1000 steps before the first update, the critics alone learn through
the first --critic-warmup-steps, then SAC with a behaviour-cloning term toward the student in
the actor's loss (--bc-weight 0.4; a run without it, --bc-weight 0, is the ablation). SAC
from scratch is `mbrax train sac` with the same critics and an actor of 2 x 128 ReLU (SAC's
usual activation), 1000 uniformly random steps, then one update per env step. All evaluate
the deterministic policy over 10 episodes every 1000 env steps (the fine-tuned runs on the
distill run's evaluation start states, SAC on its own 10); the student's own return is the
fine-tuning curve's point at 0 env steps. The distill's teacher labels are not env steps of
the curves (they are the planner's, through the true dynamics) and are reported beside them.
The runs resume where they stopped; rerun the same command to go on.

    taskset -c 0 nice -n 5 env XLA_FLAGS=--xla_cpu_multi_thread_eigen=false \\
        .venv/bin/python benchmarks/finetune_cartpole.py --steps 20000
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
from _runs import metric_rows as rows  # noqa: E402
from mbrax.cli import main  # noqa: E402

TASK = "cartpole-swingup"
EVAL_EVERY = 1000
DISTILL_FLAGS = ["--rollouts", "8", "--hidden", "128", "128", "--fit-steps", "2000", "--noise",
                 "0.2"]  # fmt: skip
SAC_FLAGS = ["--chunk-steps", "200", "--buffer-capacity", "50000", "--hidden", "128", "128",
             "--warmup-steps", "1000"]  # fmt: skip


def fresh(run: Path) -> None:
    """Remove a run directory that stopped before its first checkpoint."""
    if run.exists():
        for p in run.iterdir():
            if p.is_file():
                p.unlink()
        run.rmdir()


def call(argv: list[str]) -> None:
    code = main(argv)
    if code != 0:
        raise SystemExit(code)


def distill_run(run: Path, seed: int, iterations: int) -> None:
    have = rows(run)
    if have and int(have[-1]["episode"]) >= iterations:
        return
    if have:
        call(["train", "distill", "--resume", str(run), "--iterations", str(iterations),
              "--quiet"])  # fmt: skip
        return
    fresh(run)
    call(["train", "distill", "--task", TASK, "--seed", str(seed), "--iterations",
          str(iterations), "--out", str(run), *DISTILL_FLAGS, "--quiet"])  # fmt: skip


def stepped_run(algo: str, run: Path, steps: int, flags: list[str]) -> None:
    """Run (or resume) a `train sac` / `train finetune` run up to ``steps`` env steps."""
    have = rows(run)
    if have and have[-1]["env_steps"] >= steps:
        return
    common = ["--steps", str(steps), "--quiet"]
    if have:
        call(["train", algo, "--resume", str(run), *common])
        return
    fresh(run)
    call(["train", algo, "--eval-every", str(EVAL_EVERY), "--out", str(run), *flags, *common])


def mbpo_medians() -> dict[int, float]:
    """MBPO's median return over its seeds by env steps, from benchmarks/results/mbpo_cartpole.json
    (section mbpo_cartpole: its own runs, 10000 env steps), or nothing."""
    import numpy as np

    path = RESULTS / "mbpo_cartpole.json"
    if not path.exists():
        return {}
    runs = [r for k, r in json.loads(path.read_text())["runs"].items() if k.startswith("mbpo")]
    by = {}
    for table in runs:
        for r in table:
            by.setdefault(int(r["env_steps"]), []).append(r["return"])
    return {k: float(np.median(v)) for k, v in by.items() if len(v) == len(runs)}


def curve(table: list[dict]) -> dict[int, float]:
    return {int(r["env_steps"]): r["return"] for r in table}


def report(out: Path, seeds: list[int], steps: int, command: str, warmup: int, loads) -> None:
    import numpy as np

    done = [sd for sd in seeds if rows(out / f"finetune-seed{sd}") and rows(out / f"sac-seed{sd}")]
    if not done:
        return
    ft = {sd: curve(rows(out / f"finetune-seed{sd}")) for sd in done}
    nobc = {sd: curve(rows(out / f"finetune-nobc-seed{sd}")) for sd in done
            if rows(out / f"finetune-nobc-seed{sd}")}  # fmt: skip
    decay = {sd: curve(rows(out / f"finetune-decay-seed{sd}")) for sd in done
             if rows(out / f"finetune-decay-seed{sd}")}  # fmt: skip
    decay_steps = None
    if decay:
        cfg = json.loads((out / f"finetune-decay-seed{min(decay)}" / "config.json").read_text())
        decay_steps = cfg["finetune"]["bc_decay_steps"]
    sac = {sd: curve(rows(out / f"sac-seed{sd}")) for sd in done}
    student = {sd: json.loads((out / f"finetune-seed{sd}" / "config.json").read_text())
               ["student"]["return"] for sd in done}  # fmt: skip
    labels = {sd: int(rows(out / f"distill-seed{sd}")[-1]["labels"]) for sd in done}
    wall = {sd: (rows(out / f"finetune-seed{sd}")[-1]["wall_s"],
                 rows(out / f"sac-seed{sd}")[-1]["wall_s"]) for sd in done}  # fmt: skip
    points = sorted(set.intersection(*(set(ft[sd]) & set(sac[sd]) for sd in done)))
    med = lambda d, p: float(np.median([d[sd][p] for sd in done]))  # noqa: E731
    figures = [
        {"name": "student_return", "value": float(np.median(list(student.values()))),
         "unit": "return"},
        {"name": "finetune_first_eval", "value": med(ft, points[0]), "unit": "return"},
        {"name": "sac_first_eval", "value": med(sac, points[0]), "unit": "return"},
        {"name": "finetune_final", "value": med(ft, points[-1]), "unit": "return"},
        {"name": "sac_final", "value": med(sac, points[-1]), "unit": "return"},
        {"name": "finetune_best", "value": float(np.median([max(ft[sd].values()) for sd in done])),
         "unit": "return"},
    ]  # fmt: skip
    write_results("finetune_cartpole", figures, {"seeds": done, "steps": steps,
                                                 "finetune": ft, "sac": sac, "student": student,
                                                 "finetune_no_bc": nobc,
                                                 "finetune_bc_decay": decay, "labels": labels,
                                                 "wall_s": wall})  # fmt: skip
    plot(out, done, ft, sac, nobc, decay, student, warmup)
    seeds_txt = ", ".join(map(str, done))
    head = (f"| env steps | fine-tuned (seeds {seeds_txt}) | median | SAC from scratch | median "
            "| fine-tuned without the BC term |"
            + (" BC term decayed |" if decay else "")
            + " MBPO (section mbpo_cartpole) |")  # fmt: skip
    mbpo = mbpo_medians()
    lines = [head, "|---|---|---|---|---|---|" + ("---|" if decay else "") + "---|"]
    st = " / ".join(f"{student[sd]:.1f}" for sd in done)
    lines.append(f"| 0 (the student) | {st} | {float(np.median(list(student.values()))):.1f} "
                 f"| - | - | {st if nobc else '-'} |" + (f" {st} |" if decay else "")
                 + " - |")  # fmt: skip
    for p in points:
        f_ = " / ".join(f"{ft[sd][p]:.1f}" for sd in done)
        s_ = " / ".join(f"{sac[sd][p]:.1f}" for sd in done)
        n_ = " / ".join(f"{c[p]:.1f}" if p in c else "-" for c in nobc.values()) or "-"
        d_ = " / ".join(f"{c[p]:.1f}" if p in c else "-" for c in decay.values())
        lines.append(f"| {p} | {f_} | {med(ft, p):.1f} | {s_} | {med(sac, p):.1f} | {n_} |"
                     + (f" {d_} |" if decay else "")
                     + (f" {mbpo[p]:.1f} |" if p in mbpo else " - |"))  # fmt: skip
    busy = "; other jobs shared the 2 cores" if loaded(loads) else ""
    walls = "; ".join(f"seed {sd}: fine-tuning {w[0]:.0f} s, SAC {w[1]:.0f} s"
                      for sd, w in wall.items())  # fmt: skip
    teachers = []
    for sd in done:
        summ = out / f"distill-seed{sd}" / "summary.json"
        if summ.exists() and "teacher_return" in (t := json.loads(summ.read_text())):
            teachers.append(f"{t['teacher_return']:.1f} (seed {sd})")
    teacher_txt = ", ".join(teachers) or "-"
    decay_txt = "" if not decay else (
        f'; "BC term decayed": its weight falling linearly to 0 over the {decay_steps} env '
        "steps after the warm-up (`--bc-decay-steps`)")  # fmt: skip
    after = [ft[sd][p] for sd in done for p in points if p > warmup]
    s0 = float(np.median(list(student.values())))
    sac_best = max(max(c.values()) for c in sac.values())
    bullets = [
        f"- Fine-tuning starts at the student's return (its first evaluation: "
        f"{med(ft, points[0]):.1f}, the student {s0:.1f}) and after the warm-up stays between "
        f"{min(after):.1f} and {max(after):.1f}; at {points[-1]} env steps its median is "
        f"{med(ft, points[-1]):.1f} ({med(ft, points[-1]) - s0:+.1f} over the student), SAC from "
        f"scratch's {med(sac, points[-1]):.1f} (its best evaluation of all: {sac_best:.1f}).",
    ]  # fmt: skip
    if nobc:
        bullets.append("- Without the BC term the first evaluation after the warm-up falls to "
                       + " / ".join(f"{c[warmup + EVAL_EVERY]:.1f}" for c in nobc.values())
                       + ": the actor follows the critics' action gradient away from the "
                       "student's actions.")  # fmt: skip
    for sd, c in decay.items():
        low = [p for p in sorted(c) if p > warmup and c[p] < 0.5 * student[sd]]
        if low:
            w = max(0.0, 1.0 - (low[0] - warmup) / decay_steps)
            bullets.append(f"- BC term decayed, seed {sd}: the return first falls below half "
                           f"the student's at {low[0]} env steps ({c[low[0]]:.1f}; the weight "
                           f"then {w:.2f} of 0.4), and is {c[points[-1]]:.1f} at the "
                           "end.")  # fmt: skip
    md = f"""## Model-free fine-tuning of distilled MPC on cartpole-swingup, against SAC alone

Machine: {machine()}{busy}. Date: {time.strftime("%Y-%m-%d")}. Command: `{command}`.

Student: `mbrax train distill {" ".join(DISTILL_FLAGS)}` (DAgger on PETS's iCEM through the
true dynamics; {", ".join(f"{labels[sd]}" for sd in done)} teacher labels, planner calls through
the true dynamics, not counted as env steps below). Fine-tuned: `mbrax train finetune --distill
DIR {" ".join(SAC_FLAGS)} --critic-warmup-steps {warmup}`: the SAC actor is the student's copy,
the critics 2 x 128 ReLU and fresh; the imitated policy acts from the first step, the critics
alone learn through {warmup} env steps (targets at tau 0.05), then SAC (temperature from 0.01)
with a behaviour-cloning term toward the student in the actor's loss (weight 0.4 x mean |Q|).
SAC from scratch:
`mbrax train sac {" ".join(SAC_FLAGS)}` (actor and critics 2 x 128 ReLU; 1000 uniformly random
steps first, then one update per env step). Returns: the deterministic policy over 10 episodes
every {EVAL_EVERY} env steps (the fine-tuned run on the distill run's evaluation start states,
SAC on its own 10). Column "without the BC term": the same fine-tuning with `--bc-weight 0`
(SAC's actor loss after the warm-up){decay_txt}.

{chr(10).join(lines)}

{chr(10).join(bullets)}

Wall time to {points[-1]} env steps (evaluations included): {walls}. The teacher (the oracle
iCEM) returns {teacher_txt} on the distill run's evaluation states. MBPO: the median over the
3 seeds of section mbpo_cartpole (its own runs and start states, 10000 env steps).
"""
    update_section("finetune_cartpole", md)


def plot(out: Path, done, ft, sac, nobc, decay, student, warmup: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for i, sd in enumerate(done):
        xs = [0, *sorted(ft[sd])]
        ax.plot(xs, [student[sd], *(ft[sd][x] for x in xs[1:])], "C0-o", ms=3, alpha=0.8,
                label="fine-tuned from the distilled student" if i == 0 else None)  # fmt: skip
        xs = sorted(sac[sd])
        ax.plot(xs, [sac[sd][x] for x in xs], "C1-o", ms=3, alpha=0.8,
                label="SAC from scratch" if i == 0 else None)  # fmt: skip
        if sd in nobc:
            xs = [0, *sorted(nobc[sd])]
            ax.plot(xs, [student[sd], *(nobc[sd][x] for x in xs[1:])], "C2--", lw=1,
                    label="fine-tuned without the BC term" if i == 0 else None)  # fmt: skip
        if sd in decay:
            xs = [0, *sorted(decay[sd])]
            ax.plot(xs, [student[sd], *(decay[sd][x] for x in xs[1:])], "C3-.", lw=1,
                    label="fine-tuned, BC term decayed" if i == 0 else None)  # fmt: skip
    ax.axvline(warmup, color="grey", ls=":", lw=1, label="end of the critic warm-up")
    ax.set_xlabel("env steps")
    ax.set_ylabel("return (deterministic policy, 10 episodes)")
    ax.set_title("cartpole-swingup")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "finetune_cartpole.png", dpi=120)
    plt.close(fig)


def cli() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--iterations", type=int, default=6, help="DAgger iterations")
    ap.add_argument("--critic-warmup-steps", type=int, default=5000)
    ap.add_argument("--actor-lr", type=float, default=None,
                    help="the fine-tuned actor's learning rate (default: SAC's)")  # fmt: skip
    ap.add_argument("--no-ablation", action="store_true",
                    help="skip the fine-tuning run without the behaviour-cloning term")  # fmt: skip
    ap.add_argument("--decay-steps", type=int, default=0,
                    help="also fine-tune with the BC weight decayed to 0 over this many env "
                         "steps after the warm-up (0: not)")  # fmt: skip
    ap.add_argument("--out", type=Path, default=Path("benchmarks/out/finetune"))
    a = ap.parse_args()
    command = ".venv/bin/python benchmarks/finetune_cartpole.py " + " ".join(sys.argv[1:])
    a.out.mkdir(parents=True, exist_ok=True)
    loads = []
    for sd in a.seeds:
        distill = a.out / f"distill-seed{sd}"
        distill_run(distill, sd, a.iterations)
        ft_flags = ["--distill", str(distill), "--seed", str(sd), *SAC_FLAGS,
                    "--critic-warmup-steps", str(a.critic_warmup_steps)]  # fmt: skip
        if a.actor_lr is not None:
            ft_flags += ["--actor-lr", str(a.actor_lr)]
        stepped_run("finetune", a.out / f"finetune-seed{sd}", a.steps, ft_flags)
        loads.append(os.getloadavg()[0])
        if not a.no_ablation:
            stepped_run("finetune", a.out / f"finetune-nobc-seed{sd}", a.steps,
                        [*ft_flags, "--bc-weight", "0"])  # fmt: skip
            loads.append(os.getloadavg()[0])
        if a.decay_steps:
            stepped_run("finetune", a.out / f"finetune-decay-seed{sd}", a.steps,
                        [*ft_flags, "--bc-decay-steps", str(a.decay_steps)])  # fmt: skip
            loads.append(os.getloadavg()[0])
        stepped_run("sac", a.out / f"sac-seed{sd}", a.steps,
                    ["--task", TASK, "--seed", str(sd), *SAC_FLAGS])  # fmt: skip
        loads.append(os.getloadavg()[0])
        report(a.out, a.seeds, a.steps, command.strip(), a.critic_warmup_steps, loads)


if __name__ == "__main__":
    cli()
