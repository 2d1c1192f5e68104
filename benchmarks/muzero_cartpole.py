"""MuZero on cartpole-swingup-discrete: its learning curve against MCTS on the true dynamics.

    .venv/bin/python benchmarks/muzero_cartpole.py [--steps 50000] [--chunk 5000] [--seed 0]
        [--simulations 32] [--rollout 5] [--eval-episodes 3] [--pets-episodes 15] [--write]

The run is one `mbrax train muzero --simulations S` (the MuZeroConfig defaults otherwise:
actions held k = 4 control steps) in benchmarks/out/muzero_cartpole/seed<seed>, trained in
chunks of ``--chunk`` env steps with ``--resume``: rerunning the command continues it where it
stopped. After every chunk the checkpoint's networks are evaluated greedily (the search without
exploration noise) over ``--eval-episodes`` episodes (the learning curve, kept in
seed<seed>-evals.json). The reference is the same search (Gumbel MuZero, S simulations,
greedy, mctx's default Q transform) through the task's true dynamics and exact rewards from the
true state, with a uniform prior, three ways: actions held k steps as MuZero's, a leaf's value
the discounted return of ``--rollout`` random held actions; the same with value 0; and without
the repeat, rollouts of ``rollout * k`` single random actions; evaluated once
(reference-*.json). The figure is MuZero's best evaluated mean return as a share of the
stronger rollout reference (target: 90%). Beside it, PETS (`mbrax train pets` on the
continuous cartpole-swingup, ``--pets-episodes`` episodes) with a planner as cheap in model
calls: CEM, one iteration, one particle of one elite member, population x horizon = 32
(MuZero's learned-model calls per decision) and 8 (per control step) ensemble-member calls per
control step (plus the returned plan's re-evaluation). The markdown section is printed
(``--write`` also puts it in BENCHMARKS.md and the figures in
benchmarks/results/muzero_cartpole.json).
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

from _report import ROOT, loaded, machine, update_section, write_results  # noqa: E402

OUT = ROOT / "benchmarks" / "out" / "muzero_cartpole"
TASK = "cartpole-swingup-discrete"
EPISODE = 200


def rows(run: Path) -> list[dict]:
    path = run / "metrics.csv"
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return [{k: float(v) if v not in ("", None) else float("nan") for k, v in r.items()}
                for r in csv.DictReader(f)]  # fmt: skip


def evaluate(run: Path, seed: int, episodes: int) -> tuple[int, list[float], float]:
    """The checkpoint's env steps, its greedy returns and the search's ms per step."""
    import jax

    from mbrax import tasks
    from mbrax.algos.muzero import MuZero
    from mbrax.cli.muzero import _identity, _stored_args
    from mbrax.runs.checkpoint import config_hash
    from mbrax.runs.runner import restore_state

    mz = MuZero(tasks.make(TASK), _stored_args(run).muzero, seed=seed)
    stored = json.loads((run / "config.json").read_text())
    state, _ = restore_state(run, config_hash(_identity(stored)), mz.state, warn=lambda m: None)
    keys = jax.random.split(jax.random.PRNGKey(10_000 + seed), episodes + 1)
    mz.evaluate(state, keys[0], 1)  # compile
    t = time.perf_counter()
    rets = [float(mz.evaluate(state, k, 1)[0]) for k in keys[1:]]
    ms = 1e3 * (time.perf_counter() - t) / (episodes * EPISODE)
    return int(state.env_steps), rets, ms


def reference(simulations: int, rollout: int, episodes: int, discount: float,
              repeat: int) -> dict:  # fmt: skip
    """MCTS on the true dynamics, greedy: returns and ms per control step, with actions held
    ``repeat`` steps (as MuZero's) and a random-rollout leaf value of ``rollout`` repeated
    actions, the same with value 0, and without the repeat (rollouts of ``rollout * repeat``
    single steps)."""
    import jax

    from mbrax import acting, tasks
    from mbrax.algos.muzero_search import oracle_actor
    from mbrax.tasks.repeat import action_repeat

    inner = tasks.make(TASK)
    out = {}
    for name, steps, k in (("rollout", rollout, repeat), ("zero", 0, repeat),
                           ("single", rollout * repeat, 1)):  # fmt: skip
        act = oracle_actor(inner, "gumbel", simulations=simulations, discount=discount,
                           rollout_steps=steps, repeat=k)  # fmt: skip
        task = action_repeat(inner, k)
        run = jax.jit(lambda key, act=act, task=task: acting.episode(task, act, key).ret)
        keys = jax.random.split(jax.random.PRNGKey(20_000), episodes + 1)
        float(run(keys[0]))  # compile
        t = time.perf_counter()
        rets = [float(run(k)) for k in keys[1:]]
        ms = 1e3 * (time.perf_counter() - t) / (episodes * EPISODE)
        out[name] = {"returns": rets, "mean": sum(rets) / len(rets), "ms": ms,
                     "calls": simulations * (1 + steps)}  # fmt: skip
    return out


PETS_BUDGETS = ((8, 4), (2, 4))  # (population, horizon): 32 and 8 model calls per control step


def train_pets(args, out: Path) -> dict:
    """PETS at each budget of :data:`PETS_BUDGETS`: its returns by episode (resumable)."""
    from mbrax.cli import main

    results = {}
    for pop, horizon in PETS_BUDGETS:
        run = out / f"pets-p{pop}-h{horizon}-seed{args.seed}"
        rs = rows(run)
        if len(rs) < args.pets_episodes and not args.report_only:
            if (run / "config.json").exists():
                argv = ["train", "pets", "--resume", str(run), "--episodes",
                        str(args.pets_episodes), "--quiet"]  # fmt: skip
            else:
                argv = ["train", "pets", "--task", "cartpole-swingup", "--seed", str(args.seed),
                        "--episodes", str(args.pets_episodes), "--planner", "cem",
                        "--population", str(pop), "--horizon", str(horizon), "--iterations",
                        "1", "--elites", str(min(2, pop - 1)), "--particles", "1",
                        "--fitting.elites", "1", "--propagation", "ts1", "--out", str(run),
                        "--quiet"]  # fmt: skip
            if main(argv) != 0:
                raise SystemExit(f"muzero_cartpole: {' '.join(argv)} failed")
            rs = rows(run)
        if rs:
            results[f"{pop}x{horizon}"] = [r["return"] for r in rs]
    return results


def train(args, run: Path, evals_path: Path) -> None:
    from mbrax.cli import main

    evals = json.loads(evals_path.read_text()) if evals_path.exists() else {}
    while True:
        rs = rows(run)
        have = int(rs[-1]["env_steps"]) if rs else 0
        if have and str(have) not in evals:
            t = time.perf_counter()
            steps, rets, ms = evaluate(run, args.seed, args.eval_episodes)
            evals[str(steps)] = {"returns": rets, "ms": ms}
            evals_path.write_text(json.dumps(evals, indent=1) + "\n")
            print(f"  eval at {steps}: {', '.join(f'{r:.1f}' for r in rets)} "
                  f"({time.perf_counter() - t:.0f} s)", flush=True)  # fmt: skip
        if have >= args.steps:
            return
        nxt = min(args.steps, (have // args.chunk + 1) * args.chunk)
        if (run / "config.json").exists():
            argv = ["train", "muzero", "--resume", str(run), "--steps", str(nxt), "--quiet"]
        else:  # no evaluation of the CLI's: this script evaluates every chunk itself
            argv = ["train", "muzero", "--task", TASK, "--simulations", str(args.simulations),
                    "--seed", str(args.seed), "--steps", str(nxt), "--eval-every", "0",
                    "--out", str(run), "--quiet"]  # fmt: skip
        t = time.perf_counter()
        if main(argv) != 0:
            raise SystemExit(f"muzero_cartpole: {' '.join(argv)} failed")
        rs = rows(run)
        last = ", ".join(f"{r['return']:.1f}" for r in rs[-5:])
        print(f"  {int(rs[-1]['env_steps'])} env steps, last returns {last} "
              f"({time.perf_counter() - t:.0f} s)", flush=True)  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=50_000)
    ap.add_argument("--chunk", type=int, default=5000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--simulations", type=int, default=32)
    ap.add_argument("--rollout", type=int, default=5)
    ap.add_argument("--eval-episodes", type=int, default=3)
    ap.add_argument("--share", type=float, default=0.9)
    ap.add_argument("--pets-episodes", type=int, default=15)
    ap.add_argument("--report-only", action="store_true",
                    help="train nothing more: report the run as it stands")  # fmt: skip
    ap.add_argument("--write", action="store_true", help="put the section in BENCHMARKS.md")
    ap.add_argument("--out", type=Path, default=OUT, help="where the runs and evaluations go")
    args = ap.parse_args()
    if args.steps % EPISODE or args.chunk % EPISODE or args.chunk <= 0 or args.steps <= 0:
        print(f"muzero_cartpole: --steps and --chunk must be positive multiples of {EPISODE}",
              file=sys.stderr)  # fmt: skip
        sys.exit(2)
    if min(args.simulations, args.eval_episodes) < 1 or args.rollout < 0:
        print("muzero_cartpole: --simulations and --eval-episodes must be >= 1, --rollout >= 0",
              file=sys.stderr)  # fmt: skip
        sys.exit(2)
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(OUT.parent / "jax_cache"))
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    from mbrax.algos.muzero_config import MuZeroConfig

    defaults = MuZeroConfig()
    loads = [os.getloadavg()[0]]
    k = defaults.action_repeat
    ref_path = out / f"reference-s{args.simulations}-r{args.rollout}-k{k}.json"
    if not ref_path.exists():
        ref = reference(args.simulations, args.rollout, args.eval_episodes, defaults.discount, k)
        ref_path.write_text(json.dumps(ref, indent=1) + "\n")
    ref = json.loads(ref_path.read_text())
    print("reference: " + ", ".join(f"{n} {r['mean']:.1f}" for n, r in ref.items()), flush=True)
    run = out / f"seed{args.seed}"
    evals_path = out / f"seed{args.seed}-evals.json"
    if not args.report_only:
        train(args, run, evals_path)
    pets = train_pets(args, out) if args.pets_episodes > 0 else {}
    loads.append(os.getloadavg()[0])
    report(args, run, evals_path, ref, loads, k, pets)


def report(args, run: Path, evals_path: Path, ref: dict, loads, k: int, pets: dict) -> None:
    rs = rows(run)
    evals = json.loads(evals_path.read_text()) if evals_path.exists() else {}
    curve = sorted((int(k), sum(v["returns"]) / len(v["returns"]), v["ms"])
                   for k, v in evals.items())  # fmt: skip
    denom = max(ref["rollout"]["mean"], ref["single"]["mean"])  # the stronger reference
    best = max(curve, key=lambda c: c[1]) if curve else (0, float("nan"), float("nan"))
    share = best[1] / denom if denom > 0 else float("nan")
    figures = [{"name": "best_eval_share_of_true_mcts", "value": share, "unit": "ratio",
                "target": {"min": args.share}},
               {"name": "best_eval_return", "value": best[1], "unit": "return"},
               {"name": "true_mcts_return", "value": denom, "unit": "return"}]  # fmt: skip
    n = int(rs[-1]["env_steps"]) if rs else 0
    busy = " (other jobs shared the cores: times are inflated)" if loaded(loads) else ""
    cmd = (f"`.venv/bin/python benchmarks/muzero_cartpole.py --steps {args.steps} --simulations "
           f"{args.simulations} --rollout {args.rollout} --seed {args.seed}`")  # fmt: skip
    s, r = args.simulations, args.rollout
    lines = [
        "## MuZero on cartpole-swingup-discrete against MCTS on the true dynamics",
        "",
        f"Machine: {machine()}; {time.strftime('%Y-%m-%d')}; {cmd}{busy}.",
        "",
        f"`mbrax train muzero --simulations {s}` with the MuZeroConfig defaults otherwise "
        f"(actions held {k} control steps; Gumbel MuZero, Q-values not min-max rescaled, "
        "q_scale 0.05; latent 32, 128 x 128 networks; 5-step unroll, 10-step returns at "
        "discount 0.97 bootstrapped by the networks; 50 AdamW steps of 128 after each "
        f"episode), seed {args.seed}, {n} env steps run (of {args.steps}); 5 force levels over "
        f"the continuous task's bounds. Every {args.chunk} env steps the checkpoint is "
        f"evaluated greedily (no Gumbel noise) over {args.eval_episodes} episodes. MuZero's "
        f"search makes {s} learned-model calls per decision ({s / k:g} per control step). The "
        f"reference is the same search ({s} simulations, greedy, mctx's default Q "
        "rescaling) through the true dynamics and reward from the true state, a uniform "
        f"prior, over {args.eval_episodes} episodes; the share is against the stronger of its "
        f"two rollout rows, **{denom:.1f}**.",
        "",
        "| reference | leaf value | true-dynamics calls per control step | return (mean) | "
        "returns | ms per control step |",
        "|---|---|---|---|---|---|",
    ]
    names = {"rollout": (f"actions held {k} steps", f"{r} random held actions"),
             "zero": (f"actions held {k} steps", "0"),
             "single": ("no repeat", f"{r * k} random actions")}  # fmt: skip
    for name, (how, leaf) in names.items():
        x = ref[name]
        rets = ", ".join(f"{v:.1f}" for v in x["returns"])
        lines.append(f"| {how} | {leaf} | {x['calls']} | {x['mean']:.1f} | {rets} | "
                     f"{x['ms']:.1f} |")  # fmt: skip
    lines += [
        "",
        "| env steps | MuZero greedy return (mean) | returns | ms per control step | "
        "share of true MCTS |",
        "|---|---|---|---|---|",
    ]
    for steps, mean, ms in curve:
        rets = ", ".join(f"{v:.1f}" for v in evals[str(steps)]["returns"])
        lines.append(f"| {steps} | {mean:.1f} | {rets} | {ms:.1f} | {mean / denom:.0%} |")
    met = "met" if share >= args.share else "not met"
    lines += [
        "",
        f"- Best evaluation: {best[1]:.1f} at {best[0]} env steps, "
        f"**{share:.0%}** of MCTS on the true dynamics (target {args.share:.0%}: {met}).",
    ]
    for budget, rets in pets.items():
        pop, horizon = map(int, budget.split("x"))
        last = rets[-3:]
        lines.append(f"- PETS, CEM population {pop} x horizon {horizon} ({pop * horizon} model "
                     f"calls per control step), {len(rets)} episodes: mean of the last "
                     f"{len(last)} {sum(last) / len(last):.1f} "
                     f"({sum(last) / len(last) / denom:.0%} of the reference); returns "
                     f"{', '.join(f'{v:.0f}' for v in rets)}.")  # fmt: skip
    if rs:
        rets = ", ".join(f"{x['return']:.0f}" for x in rs)
        lines.append(f"- Training episodes' returns (with Gumbel noise): {rets}.")
    text = "\n".join(lines)
    print(text)
    if args.write:
        write_results("muzero_cartpole", figures, {"seed": args.seed, "curve": curve,
                                                   "reference": ref})  # fmt: skip
        update_section("muzero_cartpole", text)


if __name__ == "__main__":
    main()
