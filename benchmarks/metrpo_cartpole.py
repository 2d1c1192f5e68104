"""ME-TRPO on cartpole-swingup (200-step episodes) against MBPO and SAC alone, by env steps.

ME-TRPO runs `mbrax train metrpo` with its defaults (one real episode per outer iteration, 5
deterministic members of 3 x 128 refitted for at most 30 epochs, 100 fictitious trajectories of
200 steps per policy iteration, PPO-clip with 4 epochs of 4 minibatches, validation on every
member every 5 policy iterations, stopped after 3 validations in a row with fewer than 70% of
the members improving, at most 50 policy iterations per outer iteration) and evaluates the
deterministic policy over 10 episodes after every outer iteration; the curves are compared at
every 1000 env steps. MBPO's and SAC's returns are the runs of benchmarks/results/
mbpo_cartpole.json (the same task, env steps and evaluation: the deterministic policy over 10
episodes every 1000 env steps; their own evaluation start states). The runs are resumable: the
script continues each run directory where it stopped (``--resume``) and rewrites the results
after every stage, so an interrupted benchmark reports how far it got; rerun the same command
to go on.

    nice -n 5 .venv/bin/python benchmarks/metrpo_cartpole.py --seeds 0 1 --steps 10000
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import RESULTS, loaded, machine, update_section, write_results  # noqa: E402
from _runs import advance  # noqa: E402
from _runs import metric_rows as rows  # noqa: E402

TASK = "cartpole-swingup"
EVERY = 1000  # the step counts compared
MARKS = (2000, 5000, 10000)


def spin(run: Path) -> tuple[float, float]:
    """The final policy's deterministic episodes (10, new start states): the mean |pole angular
    velocity| over their last 50 steps, and the share of those steps below 2 rad/s."""
    import jax

    from mbrax import acting, tasks
    from mbrax.algos.metrpo import METRPO
    from mbrax.cli.metrpo import _stored_args
    from mbrax.cli.sac import _identity
    from mbrax.runs.checkpoint import config_hash
    from mbrax.runs.runner import restore_state

    args = _stored_args(run)
    task = tasks.make(TASK)
    metrpo = METRPO(task, args.metrpo)
    stored = json.loads((run / "config.json").read_text())
    state, _ = restore_state(run, config_hash(_identity(stored)),
                             metrpo.init(jax.random.PRNGKey(0)))  # fmt: skip
    actor = metrpo._actor(state.policy, True)
    eps = jax.jit(jax.vmap(lambda k: acting.episode(task, actor, k)))(
        jax.random.split(jax.random.PRNGKey(12345), 10))  # fmt: skip
    omega = np.abs(np.asarray(eps.transitions.next_obs)[:, -50:, 4])  # obs: x, v, sin, cos, w
    return float(omega.mean()), float((omega < 2.0).mean())


def baselines() -> tuple[dict, dict]:
    """MBPO's and SAC's runs of section mbpo_cartpole: ``{algo: {seed: rows}}`` and the file's
    date, commit and machine."""
    d = json.loads((RESULTS / "mbpo_cartpole.json").read_text())
    runs = {a: {sd: d["runs"][f"{a}-seed{sd}"] for sd in d["seeds"]} for a in ("mbpo", "sac")}
    return runs, {k: d[k] for k in ("date", "commit", "machine", "seeds")}


def at(table: list[dict], steps: int) -> dict | None:
    return next((r for r in table if int(r["env_steps"]) == steps), None)


def fmt(values: list[float]) -> str:
    return " / ".join(f"{v:.1f}" for v in values) or "-"


def med(values: list[float]) -> str:
    return f"{float(np.median(values)):.1f}" if values else "-"


def report(out: Path, seeds: list[int], command: str, loads, spins=None) -> None:
    me = {sd: rows(out / f"metrpo-seed{sd}") for sd in seeds}
    base, meta = baselines()
    last = max((int(t[-1]["env_steps"]) for t in me.values() if t), default=0)
    top = max(last, *(int(t[-1]["env_steps"]) for a in base.values() for t in a.values()))
    lines = ["| env steps | ME-TRPO (seeds " + ", ".join(map(str, seeds)) + ") | ME-TRPO median "
             "| policy iterations per outer iteration | phases stopped by the rule "
             "| MBPO median (seeds " + ", ".join(map(str, meta["seeds"])) + ") | SAC median |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    figures = []
    for n in range(EVERY, top + 1, EVERY):
        cells = [r["return"] for sd in seeds if (r := at(me[sd], n)) is not None]
        window = [r for sd in seeds for r in me[sd] if n - EVERY < r["env_steps"] <= n]
        iters = [int(r["policy_iters"]) for r in window]
        stopped = sum(int(r["stopped"]) for r in window)
        m = [r["return"] for t in base["mbpo"].values() if (r := at(t, n)) is not None]
        s = [r["return"] for t in base["sac"].values() if (r := at(t, n)) is not None]
        it_txt = f"{min(iters)}-{max(iters)}, mean {np.mean(iters):.0f}" if iters else "-"
        st_txt = f"{stopped} of {len(window)}" if window else "-"
        lines.append(f"| {n} | {fmt(cells)} | {med(cells)} | {it_txt} | {st_txt} | {med(m)} | "
                     f"{med(s)} |")  # fmt: skip
        if n in MARKS:
            for name, vals in (("metrpo", cells), ("mbpo", m), ("sac", s)):
                if vals:
                    figures.append({"name": f"{name}_median_return_at_{n}",
                                    "value": float(np.median(vals)), "unit": "return",
                                    "seeds": len(vals)})  # fmt: skip
    walls = []
    for sd in seeds:
        if me[sd]:
            r = me[sd][-1]
            walls.append(f"seed {sd}: {r['wall_s']:.0f} s to {int(r['env_steps'])}")
    all_rows = [r for t in me.values() for r in t]
    stops = sum(int(r["stopped"]) for r in all_rows)
    iters = [int(r["policy_iters"]) for r in all_rows]
    best = {sd: max((r["return"] for r in t), default=float("nan")) for sd, t in me.items()}
    write_results("metrpo_cartpole", figures, {
        "seeds": seeds, "reached_env_steps": {sd: int(t[-1]["env_steps"]) if t else 0
                                              for sd, t in me.items()},
        "runs": {f"metrpo-seed{sd}": t for sd, t in me.items()},
        "baselines_from": "mbpo_cartpole.json", "baselines_meta": meta})  # fmt: skip
    base_walls = "; ".join(
        f"{a.upper()} {np.median([t[-1]['wall_s'] for t in base[a].values()]):.0f} s to "
        f"{int(min(t[-1]['env_steps'] for t in base[a].values()))}"
        for a in ("mbpo", "sac")
    )
    findings = ""
    med_at = {}
    for n in range(EVERY, top + 1, EVERY):
        v = [r["return"] for sd in seeds if (r := at(me[sd], n)) is not None]
        if v:
            med_at[n] = float(np.median(v))
    mbpo_end = float(np.median([t[-1]["return"] for t in base["mbpo"].values()]))
    end = int(min(t[-1]["env_steps"] for t in base["mbpo"].values()))
    if med_at:
        first = next((n for n, v in med_at.items() if v >= mbpo_end), None)
        later = [v for n, v in med_at.items() if n >= 4000]
        findings = (f"- ME-TRPO's median first reaches MBPO's median at {end} env steps "
                    f"({mbpo_end:.1f}) at "
                    + (f"{first} env steps ({med_at[first]:.1f})" if first else "no row")
                    + ".")  # fmt: skip
        if later:
            findings += (f"\n- From 4000 env steps on its median stays between "
                         f"{min(later):.1f} and {max(later):.1f} (PETS: 183.3 at 2000 env "
                         "steps, section mbpo_cartpole).")  # fmt: skip
    spin_txt = ""
    if spins:
        spin_txt = ("- The final policies on 10 new start states, the last 50 steps of each "
                    "episode: mean |pole angular velocity| "
                    + ", ".join(f"seed {sd}: {w:.1f} rad/s ({share:.0%} of the steps below 2)"
                                for sd, (w, share) in spins.items())
                    + "; a pole balanced upright turns slowly, one swung round and round fast"
                    ".\n")  # fmt: skip
    where = ("the same machine" if meta["machine"] == machine()
             else f"machine {meta['machine']}")  # fmt: skip
    busy = "; other jobs shared the 2 cores" if loaded(loads) else ""
    reached = ", ".join(f"seed {sd}: {int(t[-1]['env_steps']) if t else 0}" for sd, t in me.items())
    if any(not t or t[-1]["env_steps"] < last for t in me.values()) or not all_rows:
        reached += " (rerun the command to continue)"
    md = f"""## ME-TRPO on cartpole-swingup against MBPO and SAC alone

Machine: {machine()}{busy}. Date: {time.strftime("%Y-%m-%d")}. Command: `{command}`.
ME-TRPO: `mbrax train metrpo` with its defaults: one real episode (200 env steps) of the
stochastic policy per outer iteration; 5 deterministic members (3 x 128, SiLU) refitted,
warm-started, for at most 30 epochs on all real data; then policy iterations, each on 100
fictitious trajectories of 200 steps from real start states, every step predicted by a random
member; **PPO's clipped objective in place of TRPO** (eps 0.2, 4 epochs of 4 minibatches, Adam
3e-4), a tanh-squashed Gaussian policy (2 x 64 tanh, state-independent log std) and a value
baseline (2 x 64 tanh) with GAE (gamma 0.99, lambda 0.95); validation on each member alone every
5 policy iterations (50 trajectories each), the policy phase stopped after 3 validations in a
row with fewer than 70% of the members (4 of 5) improving on the previous validation, or after
50 policy iterations. Returns: the deterministic policy over 10 episodes after every outer
iteration, shown every 1000 env steps. MBPO and SAC alone: the runs of section mbpo_cartpole
(benchmarks/results/mbpo_cartpole.json: {meta["date"]}, commit {meta["commit"]}, {where};
the same task, env steps and evaluation, the deterministic policy over 10 episodes
every 1000 env steps, each run on its own evaluation start states), not rerun here. Env steps
reached: {reached}.

{chr(10).join(lines)}

Columns "policy iterations" and "phases stopped": the outer iterations since the row before
(5 per seed), all seeds together; a phase not stopped by the rule ran the cap of 50.

{findings}
- Policy iterations per outer iteration: {min(iters, default="-")}-{max(iters, default="-")}
  (mean {np.mean(iters) if iters else float("nan"):.1f}); the rule stopped {stops} of
  {len(all_rows)} policy phases, the cap the others.
- Best evaluation of each seed: {", ".join(f"seed {sd}: {b:.1f}" for sd, b in best.items())}.
{spin_txt}
Wall time (evaluations included): {"; ".join(walls) or "-"}; {base_walls} (medians, section
mbpo_cartpole).
"""
    update_section("metrpo_cartpole", md)


def cli() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--steps", type=int, default=10_000, help="env steps of each run")
    ap.add_argument("--stage", type=int, default=2000, help="env steps per stage")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/out/metrpo_cartpole"))
    a = ap.parse_args()
    command = "nice -n 5 .venv/bin/python benchmarks/metrpo_cartpole.py " + " ".join(sys.argv[1:])
    a.out.mkdir(parents=True, exist_ok=True)
    loads = []
    n = 0
    while n < a.steps:
        n = min(n + a.stage, a.steps)
        for sd in a.seeds:
            advance("metrpo", a.out / f"metrpo-seed{sd}", n, ["--task", TASK, "--seed", str(sd)])
            loads.append(os.getloadavg()[0])
            report(a.out, a.seeds, command.strip(), loads)
    spins = {sd: spin(a.out / f"metrpo-seed{sd}") for sd in a.seeds}
    report(a.out, a.seeds, command.strip(), loads, spins)


if __name__ == "__main__":
    cli()
