"""PETS on InvertedPendulum-v5 with a learned critic closing every candidate's return.

    env OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/pets_critic_pendulum.py \
        [--seeds 0 1 2] [--steps 3000] [--write]

Through MuJoCo itself (``benchmarks/pendulum_oracle.py``) PETS's planner drifts into a rail end:
under the alive-only reward every plan that keeps the pole up over the horizon scores the same.
Here PETS runs as ``benchmarks/pets_registry.py`` runs it on this task (the default config with
the alive-bonus preset, ``pets_config.ALIVE_BONUS``), and a SAC learner (``policies.sac``: 2 x
256 networks, target entropy -0.05, discount 0.99) is trained off-policy on PETS's own real
transitions after every episode, ``--updates`` updates per new env step. From the first update
on, iCEM ranks each candidate by its discounted return through the ensemble closed by the
smaller twin critic at its last step (``rollout.model_objective`` with ``terminal_value``,
``value_kind='q'``: ``sum_{t<H-1} g^t r_t + g^(H-1) Q(s_(H-1), a_(H-1))``, as LOOP and
``mbrax train mbpo --act plan`` do), so what lies beyond the 1 s horizon (a rail end ahead)
enters the plan. The critic is an argument of the compiled step: nothing recompiles as it
learns.

Target (issue: InvertedPendulum-v5): a return of at least 950 within 3,000 env steps on 3 seeds.
Each seed is saved to benchmarks/results/pets_critic_pendulum.json when it ends and skipped when
the script starts again (``--again`` reruns it).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from _report import RESULTS, loaded, machine, update_section, write_results  # noqa: E402
from mbrax import tasks  # noqa: E402
from mbrax.algos.pets import PETS  # noqa: E402
from mbrax.algos.pets_config import ALIVE_BONUS, PETSConfig  # noqa: E402
from mbrax.data.buffer import buffer_init, sample_transitions  # noqa: E402
from mbrax.policies import networks as nets  # noqa: E402
from mbrax.policies.sac import SAC, SACConfig  # noqa: E402
from mbrax.rollout import model_objective  # noqa: E402

ENV = "InvertedPendulum-v5"
NAME = "pets_critic_pendulum"
PATH = RESULTS / f"{NAME}.json"
SOLVED = 950.0
CHUNK = 250  # critic updates per compiled call
SAC_CONFIG = SACConfig(hidden=(256, 256), target_entropy=-0.05, discount=0.99)


class PETSWithCritic(PETS):
    """PETS whose planner's objective is closed by ``self.critic`` (once it is set): the
    critic is traced as an argument of the compiled step, read by the objective while the step
    is traced."""

    critic = None
    _value_params = None

    def _objective(self, params, members, obs, true_x=None, support=None, bonus=None):
        if self._value_params is None:
            return super()._objective(params, members, obs, true_x, support, bonus)
        c, spec = self.cfg, self.spec

        def q_value(critic, o, a):
            return jnp.min(nets.twin_q(critic, o[None], a[None], spec.act_low, spec.act_high))

        return model_objective(self.model, params, obs, reward_fn=self.task.reward,
                               terminated_fn=self.task.terminated, method=c.propagation,
                               particles=c.n_particles, members=members,
                               assignment=c.assignment, support=support,
                               support_margin=c.support_margin,
                               support_cost=c.support_cost or 0.0, terminal_value=q_value,
                               value_params=self._value_params, value_kind="q",
                               discount=SAC_CONFIG.discount)  # fmt: skip

    def _gym_act_fn(self):
        if self.critic is None:
            return super()._gym_act_fn()
        if "plan_q" not in self._compiled:

            @jax.jit
            def act(params, members, pstate, key, obs, support, bonus, policy, critic):
                self._value_params = critic  # read by _objective while this is traced
                try:
                    a, pstate, _ = self.actor(params, members, False, support, bonus,
                                              policy).act(pstate, key, obs, None)  # fmt: skip
                finally:
                    self._value_params = None
                return a, pstate

            self._compiled["plan_q"] = act
        act = self._compiled["plan_q"]
        return lambda *args: act(*args, self.critic)


def run(seed: int, steps: int, updates: int) -> dict:
    task = tasks.make_gym_task(ENV)
    cfg = PETSConfig(episodes=steps, **ALIVE_BONUS)
    pets = PETSWithCritic(task, cfg, seed=seed)
    spec = task.spec
    pets.buffer = buffer_init(steps + spec.episode_len + cfg.seed_steps, spec.obs_dim,
                              spec.act_dim)  # fmt: skip
    sac = SAC(task, SAC_CONFIG)
    sac_state = sac.init(jax.random.fold_in(jax.random.PRNGKey(seed), 7))

    @jax.jit
    def train(state, buffer):
        sample = lambda k: sample_transitions(buffer, k, SAC_CONFIG.batch_size)  # noqa: E731
        return sac.updates(state, sample, CHUNK)

    rows, seen, t0 = [], 0, time.perf_counter()
    while pets.episode < cfg.episodes:
        row = pets.run_episode()
        new, seen = row["env_steps"] - seen, row["env_steps"]
        q = float("nan")
        for _ in range(max(1, new * updates // CHUNK)):
            sac_state, metrics = train(sac_state, pets.buffer)
            q = float(metrics["q"])
        pets.critic = sac_state.critic
        rows.append({"episode": row["episode"], "env_steps": row["env_steps"],
                     "return": row["return"], "q": q,
                     "wall_s": time.perf_counter() - t0})  # fmt: skip
        print(f"seed {seed}: episode {row['episode']:3d}, {row['env_steps']:5d} steps, return "
              f"{row['return']:7.1f}, mean Q {q:6.1f} ({time.perf_counter() - t0:.0f} s)",
              flush=True)  # fmt: skip
        if row["env_steps"] >= steps or row["return"] >= 1000:  # the maximum: solved
            break
    first = next((r["env_steps"] for r in rows if r["return"] >= SOLVED), None)
    return {"seed": seed, "rows": rows, "solved_at": first, "load": os.getloadavg()[0]}


def report(runs: list[dict], command: str, date: str, commit: str, steps: int) -> str:
    runs = sorted(runs, key=lambda r: r["seed"])
    solved = [r for r in runs if r["solved_at"] is not None and r["solved_at"] <= steps]
    lines = [
        "## PETS on InvertedPendulum-v5 with a learned critic closing the horizon",
        "",
        f"Machine: {machine()}"
        + ("; other jobs shared the cores" if loaded([r["load"] for r in runs]) else "")
        + f". Date: {date}. Commit: {commit}. Command: `{command}`.",
        "",
        "PETS as in `pets_registry` (default config, alive-bonus preset, horizon 25), with a SAC "
        "critic (2 x 256, discount 0.99) trained off-policy on PETS's real transitions after "
        "every episode closing each candidate's discounted return at the horizon (terminal Q, "
        "as LOOP). Every cell is `return (env steps so far)`.",
        "",
        "| seed | returns per episode (env steps) | best | env steps to 950 |",
        "|---|---|---|---|",
    ]
    for r in runs:
        cells = " ".join(f"{x['return']:.0f} ({x['env_steps']})" for x in r["rows"])
        best = max(x["return"] for x in r["rows"])
        at = "-" if r["solved_at"] is None else str(r["solved_at"])
        lines.append(f"| {r['seed']} | {cells} | {best:.0f} | {at} |")
    lines += [
        "",
        f"A return of at least {SOLVED:.0f} within {steps:,} env steps on {len(solved)} of "
        f"{len(runs)} seeds (without the critic, `pets_registry`: 0 of 3, best 274-417).",
        "The critic's mean Q on its last minibatches: "
        + ", ".join(f"{r['rows'][-1]['q']:.0f}" for r in runs)
        + f" (a discounted alive bonus is at most 1 / (1 - {SAC_CONFIG.discount}) = "
        f"{1 / (1 - SAC_CONFIG.discount):.0f}; SAC's soft Q adds the entropy bonus).",
    ]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--updates", type=int, default=10, help="critic updates per env step")
    ap.add_argument("--write", action="store_true", help="write BENCHMARKS.md's section")
    ap.add_argument("--again", action="store_true", help="rerun the seeds saved")
    args = ap.parse_args()
    command = (
        "env OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/pets_critic_pendulum.py "
        f"--seeds {' '.join(map(str, args.seeds))} --steps {args.steps} --write"
    )
    saved = json.loads(PATH.read_text()) if PATH.exists() else {"runs": []}
    for seed in args.seeds:
        if any(r["seed"] == seed for r in saved["runs"]) and not args.again:
            continue
        result = run(seed, args.steps, args.updates)
        # another process may have saved other seeds meanwhile
        saved = json.loads(PATH.read_text()) if PATH.exists() else {"runs": []}
        saved["runs"] = [r for r in saved["runs"] if r["seed"] != seed] + [result]
        figures = [
            {
                "name": f"seed {r['seed']} env steps to {SOLVED:.0f}",
                "value": r["solved_at"],
                "unit": "env steps",
            }
            for r in saved["runs"]
        ]
        write_results(NAME, figures, {"runs": saved["runs"], "command": command,
                                      "steps": args.steps})  # fmt: skip
        saved = json.loads(PATH.read_text())
    if args.write and PATH.exists():
        saved = json.loads(PATH.read_text())
        update_section(NAME, report(saved["runs"], command, saved["date"],
                                    saved["commit"], saved["steps"]))  # fmt: skip


if __name__ == "__main__":
    main()
