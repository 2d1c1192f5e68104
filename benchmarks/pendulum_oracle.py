"""Why PETS does not balance InvertedPendulum-v5: its planner through MuJoCo's own dynamics.

    .venv/bin/python benchmarks/pendulum_oracle.py [--seeds 0 1 2] [--write]

PETS's default planner (``PlannerConfig()``: iCEM, 160 candidates, horizon 25, 3 iterations,
the best candidate executed) plans one episode of InvertedPendulum-v5 through a perfect model:
every candidate is rolled out by MuJoCo itself (``mujoco.rollout``, called from the jitted
planner through ``jax.pure_callback``) from the environment's exact physics state, and scored
by the registry's JAX reward and termination on the predicted observations, as PETS scores its
ensemble's predictions. The variants change only the planning model or the objective:

- ``exact``: the environment's own model, at the default horizon of 25 steps (1 s) and at 50;
- ``no rail``: the same model with the cart's slider limit (the rail ends at x = +-1) switched
  off, i.e. a perfect model of everything but the rail, as a model learned from data that
  holds few rail hits is;
- ``no rail + box c``: that, with ``c`` per box width taken off the return for every predicted
  step (before a termination) whose cart position lies beyond the rail's range: PETS's
  ``support_cost`` with the box the rail itself, far above ``ALIVE_BONUS``'s 0.05.

One episode (at most 1,000 steps) per variant and seed. Every run is saved to
benchmarks/results/pendulum_oracle.json when it ends, and a run saved there is skipped when the
script starts again (``--again`` reruns them); ``--write`` writes BENCHMARKS.md's section from
all the saved runs.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import time

import gymnasium as gym
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from _report import RESULTS, loaded, machine, update_section, write_results
from mbrax import tasks
from mbrax.planners.config import PlannerConfig, build_planner
from mbrax.tasks.gym_rewards import GYM_REWARDS

ENV = "InvertedPendulum-v5"
RAIL = 1.0  # the slider's range is [-1, 1]
# (name, the rail in the planning model, box cost per width, horizon)
VARIANTS = [
    ("exact", True, 0.0, 25),
    ("no rail", False, 0.0, 25),
    ("no rail + box 20", False, 20.0, 25),
    ("exact, horizon 50", True, 0.0, 50),
]
PATH = RESULTS / "pendulum_oracle.json"


class MujocoModel:
    """Rollouts of action sequences through a copy of the environment's MuJoCo model."""

    def __init__(self, env, rail: bool, threads: int = 2):
        u = env.unwrapped
        self.model = copy.deepcopy(u.model)
        if not rail:
            self.model.jnt_limited[0] = False  # the cart's slider
        self.frame_skip = u.frame_skip
        self.datas = [mujoco.MjData(self.model) for _ in range(threads)]
        self.kind = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self.nq, self.nv = self.model.nq, self.model.nv

    def state(self, env) -> np.ndarray:
        u = env.unwrapped
        out = np.empty(mujoco.mj_stateSize(u.model, self.kind))
        mujoco.mj_getState(u.model, u.data, out, self.kind)
        return out

    def observations(self, state: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``[N, H, nq + nv]``: the observation (qpos, qvel) after each action of
        ``actions[N, H, A]`` from the full physics ``state``."""
        n, h, _ = actions.shape
        ctrl = np.repeat(np.asarray(actions, np.float64), self.frame_skip, axis=1)
        start = np.repeat(np.asarray(state, np.float64)[None], n, axis=0)
        states, _ = mj_rollout.rollout(self.model, self.datas, start, ctrl,
                                        persistent_pool=True)  # fmt: skip
        after = states[:, self.frame_skip - 1 :: self.frame_skip]  # [N, H, nstate]
        return after[:, :, 1 : 1 + self.nq + self.nv].astype(np.float32)  # after the time


def objective_fn(sim: MujocoModel, reward_fn, terminated_fn, box_cost: float):
    def make(state, obs):
        def objective(key, actions):
            del key
            n, h, _ = actions.shape
            shape = jax.ShapeDtypeStruct((n, h, obs.shape[-1]), jnp.float32)
            nxt = jax.pure_callback(sim.observations, shape, state, actions)
            prev = jnp.concatenate([jnp.broadcast_to(obs, (n, 1, obs.shape[-1])), nxt[:, :-1]],
                                   axis=1)  # fmt: skip
            r = jax.vmap(jax.vmap(reward_fn))(prev, actions, nxt)
            done = jax.vmap(jax.vmap(terminated_fn))(nxt).astype(jnp.float32)
            alive = jnp.cumprod(1.0 - done, axis=1)
            before = jnp.concatenate([jnp.ones((n, 1)), alive[:, :-1]], axis=1)
            out = jnp.maximum(jnp.abs(nxt[..., 0]) - RAIL, 0.0) / (2 * RAIL)
            ret = jnp.sum(r * before, axis=1) - box_cost * jnp.sum(before * out, axis=1)
            return ret, jnp.zeros((n,))

        return objective

    return make


def run(variant, seed: int) -> dict:
    name, rail, box_cost, horizon = variant
    env = gym.make(ENV)
    spec = tasks.make_gym_task(ENV).spec
    entry = GYM_REWARDS[ENV]
    sim = MujocoModel(env, rail)
    planner = build_planner(PlannerConfig(horizon=horizon), spec)
    make = objective_fn(sim, entry.reward, entry.terminated, box_cost)
    plan = jax.jit(lambda ps, key, obs, state: planner.plan(ps, key, obs, make(state, obs)))
    obs, _ = env.reset(seed=seed)
    key = jax.random.PRNGKey(seed)
    ps = planner.init()
    ret, xs, t0 = 0.0, [], time.perf_counter()
    while True:
        key, k = jax.random.split(key)
        seq, ps, _ = plan(ps, k, jnp.asarray(obs, jnp.float32), jnp.asarray(sim.state(env)))
        obs, r, term, trunc, _ = env.step(np.asarray(seq[0]))
        ret += float(r)
        xs.append(obs[:4].copy())
        if term or trunc:
            break
    xs = np.array(xs)
    env.close()
    return {"variant": name, "seed": seed, "return": ret, "steps": len(xs),
            "terminated": bool(term), "end_x": float(xs[-1, 0]),
            "max_abs_x": float(np.abs(xs[:, 0]).max()),
            "mean_abs_v": float(np.abs(xs[:, 2]).mean()),
            "wall_s": time.perf_counter() - t0}  # fmt: skip


def report(rows: list[dict], seeds, loads, command: str, day: str, commit: str) -> str:
    shared = "; other jobs shared the cores" if loaded(loads) else "; otherwise idle cores"
    lines = [
        "## Why PETS does not balance InvertedPendulum-v5: its planner through MuJoCo itself",
        "",
        f"Machine: {machine()}{shared}. Date: {day}. Commit: {commit}. Command: `{command}`.",
        "",
        "PETS's default planner (iCEM, 160 candidates, horizon 25, 3 iterations, the best "
        "candidate executed) through a perfect model: each candidate rolled out by MuJoCo "
        "(`mujoco.rollout`) from the environment's exact state and scored by the registry's "
        "reward and termination. `no rail`: the planning model without the cart's slider limit "
        "(the rail ends at x = +-1), a perfect model of all but the rail; `box c`: c per box "
        "width off the return for every predicted step with the cart beyond [-1, 1] (PETS's "
        "support cost with the rail as the box, far above the alive-bonus preset's 0.05). One "
        "episode per seed, at most 1,000 steps; `ends at` is the cart position when it ended.",
        "",
        "| planning model | "
        + " | ".join(f"seed {s}: return (ends at x)" for s in seeds)
        + " | mean \\|v\\| |",
        "|---|" + "---|" * len(seeds) + "---|",
    ]
    for name in dict.fromkeys(r["variant"] for r in rows):
        mine = {r["seed"]: r for r in rows if r["variant"] == name}
        cells = []
        for s in seeds:
            r = mine.get(s)
            if r is None:
                cells.append("-")
            else:
                end = f"ends at {r['end_x']:+.2f}" if r["terminated"] else "time limit"
                cells.append(f"{r['return']:.0f} ({end})")
        v = np.mean([r["mean_abs_v"] for r in mine.values()])
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {v:.2f} |")
    ended = [r for r in rows if r["terminated"]]
    have = {(r["variant"], r["seed"]) for r in rows}
    missing = [f"{v[0]} seed {s}" for v in VARIANTS for s in seeds if (v[0], s) not in have]
    at_rail = sum(abs(r["end_x"]) >= 0.99 * RAIL for r in ended)
    lines += [
        "",
        f"Of the {len(ended)} episodes that ended before the time limit, {at_rail} ended with "
        "the cart at a rail end (|x| >= 0.99). Under the alive-only reward every plan that "
        "keeps the pole up over the horizon scores the same: nothing in the objective keeps "
        "the cart near the centre or slow, and the exact model, rail and all, does no better "
        "than the models without it.",
        *_horizon_lines(rows),
        *(
            [f"Not run yet: {'; '.join(missing)} (run the command again to go on)."]
            if missing
            else []
        ),
    ]
    return "\n".join(lines)


def _horizon_lines(rows: list[dict]) -> list[str]:
    """What doubling the horizon changes, from the exact model's runs at 25 and 50 steps."""
    by = {h: [r for r in rows if r["variant"] == name] for name, _, _, h in VARIANTS
          if name.startswith("exact")}  # fmt: skip
    if not by.get(50):
        return []
    mean = {h: np.mean([r["return"] for r in rs]) for h, rs in by.items() if rs}
    rail = sum(r["terminated"] and abs(r["end_x"]) >= 0.99 * RAIL for r in by[50])
    return [
        "",
        f"Exact model, horizon 50 (2 s): mean return {mean[50]:.0f} over {len(by[50])} seed(s) "
        f"against {mean.get(25, float('nan')):.0f} at 25; {rail} of those episodes still ended "
        "at a rail end: the longer horizon delays the drift towards a rail end, and where an "
        "episode still ends there it does not stop it (section pets_critic_pendulum adds a "
        "learned value of the state beyond the horizon).",
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--write", action="store_true", help="write BENCHMARKS.md's section")
    ap.add_argument("--report-only", action="store_true",
                    help="write the section from the saved results")  # fmt: skip
    ap.add_argument("--again", action="store_true", help="rerun the runs saved")
    args = ap.parse_args()
    command = ("env OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/pendulum_oracle.py "
               + " ".join(["--seeds", *map(str, args.seeds), "--write"]))  # fmt: skip
    saved = json.loads(PATH.read_text()) if PATH.exists() else {"runs": [], "loads": []}
    done = {(r["variant"], r["seed"]) for r in saved["runs"]}
    for variant in VARIANTS if not args.report_only else []:
        for seed in args.seeds:
            if (variant[0], seed) in done and not args.again:
                continue
            row = run(variant, seed)
            runs = [r for r in saved["runs"] if (r["variant"], r["seed"]) != (variant[0], seed)]
            saved["runs"] = [*runs, row]
            saved["loads"] = [*saved["loads"], os.getloadavg()[0]]
            figures = [{"name": f"{r['variant']} seed {r['seed']}", "value": r["return"],
                        "unit": "return"} for r in saved["runs"]]  # fmt: skip
            write_results("pendulum_oracle", figures, {"runs": saved["runs"],
                                                       "loads": saved["loads"],
                                                       "command": command})  # fmt: skip
            print(f"{row['variant']:30s} seed {seed}: return {row['return']:5.0f}, ends at x "
                  f"{row['end_x']:+.2f} ({row['wall_s']:.0f} s)", flush=True)  # fmt: skip
    if args.write or args.report_only:
        saved = json.loads(PATH.read_text())
        update_section("pendulum_oracle", report(saved["runs"], args.seeds, saved["loads"],
                                                 saved["command"], saved["date"],
                                                 saved["commit"]))  # fmt: skip


if __name__ == "__main__":
    main()
