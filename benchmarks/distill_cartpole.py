"""Distilled MPC on cartpole-swingup: the DAgger student against its teacher, return and compute
per control step.

The teacher is PETS's iCEM (the default planner: 160 candidates, 3 iterations, horizon 25)
through the task's true dynamics (``--teacher oracle``) or through the ensemble of a short PETS
run (``--teacher pets --pets-episodes N``: `mbrax train pets` first, then its saved model and
planner). The student is `mbrax train distill`'s tanh-bounded MLP, fitted on every state its
DAgger rollouts visited, labelled by the teacher. Returns: the deterministic student over 10
episodes after the last iteration, and the teacher alone from the same 10 start states.
Compute per control step: one compiled episode (the action and the task's step, ``lax.scan``)
over its 200 steps, after compile, the best of three, and one jitted action called from Python
(the median of 50). The runs resume where they stopped; rerun the same command to go on.

    .venv/bin/python benchmarks/distill_cartpole.py --seeds 0
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import loaded, machine, update_section, write_results  # noqa: E402
from _runs import metric_rows as rows  # noqa: E402
from mbrax.cli import main  # noqa: E402

TASK = "cartpole-swingup"
RETURN_TARGET = 0.9  # of the teacher's return
COMPUTE_TARGET = 0.01  # of the teacher's compute per control step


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


def pets_run(run: Path, seed: int, episodes: int) -> None:
    if (run / "model.npz").exists() and len(rows(run)) >= episodes:
        return
    if rows(run):
        call(["train", "pets", "--resume", str(run), "--episodes", str(episodes), "--quiet"])
        return
    fresh(run)
    call(["train", "pets", "--task", TASK, "--seed", str(seed), "--episodes", str(episodes),
          "--out", str(run), "--quiet"])  # fmt: skip


def distill_run(run: Path, seed: int, iterations: int, flags: list[str]) -> None:
    have = rows(run)
    if have and int(have[-1]["episode"]) >= iterations and (run / "summary.json").exists():
        return
    if have:
        call(["train", "distill", "--resume", str(run), "--iterations", str(iterations),
              "--quiet"])  # fmt: skip
        return
    fresh(run)
    call(["train", "distill", "--task", TASK, "--seed", str(seed), "--iterations",
          str(iterations), "--out", str(run), *flags, "--quiet"])  # fmt: skip


def report(out: Path, seeds: list[int], teacher: str, command: str, flags, loads) -> None:
    import numpy as np

    done = {sd: out / f"distill-{teacher}-seed{sd}" for sd in seeds}
    done = {sd: r for sd, r in done.items() if (r / "summary.json").exists()}
    if not done:
        return
    sums = {sd: json.loads((r / "summary.json").read_text()) for sd, r in done.items()}
    table = {sd: rows(r) for sd, r in done.items()}
    med = lambda k: float(np.median([s[k] for s in sums.values()]))  # noqa: E731
    ret_ratio, comp_ratio, call_ratio = med("return_ratio"), med("compute_ratio"), med("call_ratio")
    figures = [
        {"name": "teacher_return", "value": med("teacher_return"), "unit": "return"},
        {"name": "student_return", "value": med("student_return"), "unit": "return"},
        {"name": "return_ratio", "value": ret_ratio, "unit": "student/teacher",
         "target": {"min": RETURN_TARGET}},
        {"name": "compute_ratio", "value": comp_ratio, "unit": "student/teacher per step",
         "target": {"max": COMPUTE_TARGET}},
        {"name": "call_ratio", "value": call_ratio, "unit": "student/teacher per call"},
        {"name": "teacher_episode_ms", "value": med("teacher_episode_ms"), "unit": "ms/step"},
        {"name": "student_episode_ms", "value": med("student_episode_ms"), "unit": "ms/step"},
        {"name": "teacher_call_ms", "value": med("teacher_call_ms"), "unit": "ms/call"},
        {"name": "student_call_ms", "value": med("student_call_ms"), "unit": "ms/call"},
    ]  # fmt: skip
    write_results("distill_cartpole", figures, {"seeds": list(done), "teacher": teacher,
                                                "summaries": sums, "runs": table})  # fmt: skip
    iters = max(len(t) for t in table.values())
    head = "| iteration | teacher labels | beta | " + " | ".join(
        f"student, seed {sd}" for sd in done) + " | imitation loss (seed " + \
        f"{min(done)}) |"  # fmt: skip
    lines = [head, "|---" * (4 + len(done)) + "|"]
    first = table[min(done)]
    for i in range(iters):
        r0 = first[i] if i < len(first) else None
        rets = [f"{t[i]['return']:.1f}" if i < len(t) else "-" for t in table.values()]
        lines.append(f"| {i + 1} | {int(r0['labels']) if r0 else '-'} | "
                     f"{r0['beta']:.3g} | " + " | ".join(rets) +
                     f" | {r0['loss_after']:.2g} |")  # fmt: skip
    per_seed = "; ".join(
        f"seed {sd}: teacher {s['teacher_return']:.1f}, student {s['student_return']:.1f} "
        f"({100 * s['return_ratio']:.0f}%)" for sd, s in sums.items())  # fmt: skip
    met = lambda ok: "met" if ok else "**missed**"  # noqa: E731
    miss = "" if ret_ratio >= RETURN_TARGET else (
        f", missed by {100 * (RETURN_TARGET - ret_ratio):.1f} points")  # fmt: skip
    ret_met = met(ret_ratio >= RETURN_TARGET)
    busy = "; other jobs shared the 2 cores" if loaded(loads) else ""
    what = ("PETS's iCEM through the true dynamics from the true state (the oracle)"
            if teacher == "oracle" else "PETS's iCEM through the ensemble of a short PETS run "
            "(its saved model)")  # fmt: skip
    md = f"""## Distilled MPC on cartpole-swingup (DAgger)

Machine: {machine()}{busy}. Date: {time.strftime("%Y-%m-%d")}. Command: `{command}`.

Teacher: {what}; 160 candidates, 3 iterations, horizon 25.
Student: `mbrax train distill {" ".join(flags)}`: a tanh-bounded MLP fitted (warm-started Adam,
squared error in action units) on every state its rollouts visited, labelled by the teacher.
The rollouts execute the teacher's action with probability beta (1 in the first iteration,
halved every iteration), the student's otherwise, with Gaussian noise on the executed action
(DART). Returns: the deterministic student over 10 episodes after each iteration; the teacher
alone from the same 10 start states.

{chr(10).join(lines)}

- Return after the last iteration: student {med("student_return"):.1f} against teacher \
{med("teacher_return"):.1f} = **{100 * ret_ratio:.1f}%** (target {100 * RETURN_TARGET:.0f}%: \
{ret_met}{miss}); {per_seed}.
- Compute per control step (one compiled episode over its steps, after compile): teacher \
{med("teacher_episode_ms"):.3g} ms, student {1e3 * med("student_episode_ms"):.3g} us = \
**1/{1 / comp_ratio:.0f}** (target 1/100: {met(comp_ratio <= COMPUTE_TARGET)}). One jitted \
action called from Python: teacher {med("teacher_call_ms"):.3g} ms, student \
{1e3 * med("student_call_ms"):.3g} us (1/{1 / call_ratio:.0f}: the student's is dispatch).
- Teacher labels (planner calls) in all: {int(first[-1]["labels"])} per seed.
"""
    update_section(f"distill_cartpole_{teacher}", md)


def cli() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--iterations", type=int, default=12)
    ap.add_argument("--teacher", choices=("oracle", "pets"), default="oracle")
    ap.add_argument("--pets-episodes", type=int, default=10, help="teacher pets: its episodes")
    ap.add_argument("--rollouts", type=int, default=8)
    ap.add_argument("--hidden", type=int, nargs="+", default=[128, 128])
    ap.add_argument("--fit-steps", type=int, default=2000)
    ap.add_argument("--noise", type=float, default=0.2, help="action noise of the rollouts")
    ap.add_argument("--learning-rate", type=float, default=3e-4)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/out/distill_cartpole"))
    a = ap.parse_args()
    command = ".venv/bin/python benchmarks/distill_cartpole.py " + " ".join(sys.argv[1:])
    a.out.mkdir(parents=True, exist_ok=True)
    flags = ["--rollouts", str(a.rollouts), "--hidden", *map(str, a.hidden), "--fit-steps",
             str(a.fit_steps), "--noise", str(a.noise), "--learning-rate",
             str(a.learning_rate)]  # fmt: skip
    loads = []
    for sd in a.seeds:
        seed_flags = list(flags)
        if a.teacher == "pets":
            pets = a.out / f"pets-seed{sd}"
            pets_run(pets, sd, a.pets_episodes)
            seed_flags += ["--teacher", "pets", "--teacher-run", str(pets)]
        distill_run(a.out / f"distill-{a.teacher}-seed{sd}", sd, a.iterations, seed_flags)
        loads.append(os.getloadavg()[0])
        report(a.out, a.seeds, a.teacher, command.strip(), flags, loads)


if __name__ == "__main__":
    cli()
