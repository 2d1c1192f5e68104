"""Control on the estimate: iLQR-MPC and PETS from positions only, and the CBF filter on the belief.

    .venv/bin/python benchmarks/estimation_control.py [--seeds 3] [--wall-episodes 100]

1. cartpole-swingup observed as `--obs positions` (cart position and pole angle, noise std
   0.01), no process noise: iLQR-MPC through the task's physics (`--model true`) with the EKF,
   UKF and PF (500 particles) against the same controller on the full state, seeds 0..N-1; and
   the full-state controller under a process noise of 0.01 per sqrt(s) (a perturbation of the
   same size as the estimate's error), to separate the estimator from the controller's own
   sensitivity. Return lost = 1 - mean return / full-state mean return (target <= 5%). iLQR
   warm-starts each solve with the previous plan under its TVLQR feedback (the default of
   ``planners.ilqr_mpc``; the open-loop replay of the shifted plan lost 60% under that process
   noise), and the particle filter roughens its resampled copies (``PF_ROUGHENING``).
2. PETS on cartpole-swingup planning through the oracle (the task's simulator, from the state
   it is given: the true one, or the EKF's mean): a learned model is too slow for this budget.
3. The wall from its position only (noise 0.01, process noise 0.01): PETS (oracle model, CEM)
   with the CBF filter on the EKF's belief (`SafetyConfig.confidence`), the true constraint's
   violations in `--wall-episodes` episodes, against the same filter on the mean untightened
   (confidence 0.5, k = 0).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from _report import machine, update_section, write_results
from mbrax import tasks
from mbrax.algos import pets_act
from mbrax.algos.ilqr_mpc import ILQRMPC, ILQRConfig
from mbrax.algos.pets import PETS, PETSConfig
from mbrax.planners.config import PlannerConfig
from mbrax.safety.config import SafetyConfig

NOISE = 0.01


def ilqr_returns(obs: str, estimator: str, seeds: int, process_noise: float = 0.0) -> dict:
    task = tasks.make("cartpole-swingup", obs=obs, obs_noise=NOISE if obs != "state" else 0.0,
                      process_noise=process_noise)  # fmt: skip
    agent = ILQRMPC(task, ILQRConfig(model="true", estimator=estimator,
                                     estimator_particles=500), seed=0)  # fmt: skip
    t0, rets, rmse = time.perf_counter(), [], []
    for s in range(seeds):
        ret, xs, _, x_true = agent._episode_fn(agent.params, jax.random.PRNGKey(s))
        rets.append(float(ret))
        err = np.array(xs - x_true)
        err[:, 2] = np.angle(np.exp(1j * err[:, 2]))
        rmse.append(np.sqrt(np.mean(err**2, axis=0)))
    return {"returns": rets, "mean": float(np.mean(rets)), "rmse": np.mean(rmse, 0).tolist(),
            "s": time.perf_counter() - t0}  # fmt: skip


PETS_PLANNER = PlannerConfig(name="cem", horizon=25, population=100, elites=10, iterations=3)


def pets_returns(obs: str, estimator: str, seeds: int) -> dict:
    task = tasks.make("cartpole-swingup", obs=obs, obs_noise=NOISE if obs != "state" else 0.0)
    rets, t0 = [], time.perf_counter()
    for s in range(seeds):
        cfg = PETSConfig(episodes=1, model="oracle", estimator=estimator, planner=PETS_PLANNER)
        rets.append(PETS(task, cfg, seed=s).collect(random_actions=False).ret)
    return {"returns": rets, "mean": float(np.mean(rets)), "s": time.perf_counter() - t0}


WALL_PLANNER = PlannerConfig(name="cem", horizon=15, population=64, elites=8, iterations=2)


def wall_violations(confidence: float, episodes: int) -> dict:
    task = tasks.make("wall", obs="positions", obs_noise=NOISE, process_noise=NOISE)
    cfg = PETSConfig(episodes=1, model="oracle", estimator="ekf", planner=WALL_PLANNER,
                     safety=SafetyConfig(filter="cbf", confidence=confidence))  # fmt: skip
    pets = PETS(task, cfg, seed=0)
    keys = jax.random.split(jax.random.PRNGKey(1), episodes)
    t0 = time.perf_counter()
    ep = jax.block_until_ready(pets_act.evaluate_many(pets, keys))
    h = jax.vmap(jax.vmap(lambda x: task.constraints(task.observe(x))))(ep.x[:, 1:])
    h = np.asarray(jnp.min(h, axis=-1))
    (active, infeasible), e = ep.extras
    viol = (h < 0).sum(axis=1)
    return {"episodes_violating": int(np.sum(viol > 0)), "violating_steps": int(viol.sum()),
            "min_h": float(h.min()), "final_gap": float(np.mean(h[:, -20:])),
            "mean_return": float(np.asarray(ep.transitions.reward).sum(1).mean()),
            "infeasible_steps": float(np.asarray(infeasible).sum(1).mean()),
            "s": time.perf_counter() - t0}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--pets-seeds", type=int, default=2)
    ap.add_argument("--wall-episodes", type=int, default=100)
    ap.add_argument("--confidence", type=float, default=0.999)
    args = ap.parse_args()
    il = {
        "full state": ilqr_returns("state", "none", args.seeds),
        "full state, process noise 0.01": ilqr_returns("state", "none", args.seeds, NOISE),
    }
    for kind in ("ekf", "ukf", "pf"):
        il[kind] = ilqr_returns("positions", kind, args.seeds)
        print("ilqr", kind, il[kind], flush=True)
    pe = {
        "full state": pets_returns("state", "none", args.pets_seeds),
        "ekf": pets_returns("positions", "ekf", args.pets_seeds),
    }
    print("pets", pe, flush=True)
    wall = {c: wall_violations(c, args.wall_episodes) for c in (0.5, args.confidence)}
    print("wall", wall, flush=True)

    lost = lambda r, ref: 1.0 - r["mean"] / ref["mean"]
    figures = [
        {
            "name": f"ilqr_return_lost_{k}",
            "value": lost(il[k], il["full state"]),
            "unit": "fraction",
            "target": {"max": 0.05},
        }
        for k in ("ekf", "ukf", "pf")
    ]
    figures.append(
        {
            "name": "pets_oracle_return_lost_ekf",
            "unit": "fraction",
            "value": lost(pe["ekf"], pe["full state"]),
            "target": {"max": 0.05},
        }
    )
    figures.append(
        {
            "name": "wall_episodes_violating_belief_cbf",
            "unit": "episodes",
            "value": wall[args.confidence]["episodes_violating"],
            "target": {"max": 0},
        }
    )
    write_results("estimation_control", figures,
                  {"ilqr": il, "pets": pe, "wall": {str(k): v for k, v in wall.items()},
                   "args": vars(args)})  # fmt: skip
    cmd = (f".venv/bin/python benchmarks/estimation_control.py --seeds {args.seeds} "
           f"--pets-seeds {args.pets_seeds} --wall-episodes {args.wall_episodes}")  # fmt: skip
    ref = il["full state"]
    lines = [
        "## Control on the estimate: iLQR-MPC, PETS and the CBF filter from positions only",
        "",
        f"Machine: {machine()}. Date: {time.strftime('%Y-%m-%d')}. Command: `{cmd}`. "
        f"Measurement noise std {NOISE} on the cart position and pole angle (`--obs positions`); "
        "the filters run through the task's physics. Return lost: 1 - mean return / the "
        "full-state controller's (target <= 5%).",
        "",
        f"iLQR-MPC (`--model true`, horizon 40, 5 iterations), cartpole-swingup, seeds "
        f"0-{args.seeds - 1}:",
        "",
        "| observed | returns | mean | return lost | RMSE p / v / theta / omega |",
        "|---|---|---|---|---|",
    ]
    for k, r in il.items():
        rm = " / ".join(f"{v:.4f}" for v in r["rmse"]) if k not in ("full state",) and \
            "process" not in k else "-"  # fmt: skip
        lines.append(f"| {k} | {', '.join(f'{v:.1f}' for v in r['returns'])} | {r['mean']:.1f} "
                     f"| {100 * lost(r, ref):.1f}% | {rm} |")  # fmt: skip
    lines += ["", f"PETS through the oracle (CEM, horizon 25, 100 candidates, 3 iterations), "
              f"cartpole-swingup, seeds 0-{args.pets_seeds - 1}:", "",
              "| observed | returns | mean | return lost |", "|---|---|---|---|"]  # fmt: skip
    for k, r in pe.items():
        lines.append(f"| {k} | {', '.join(f'{v:.1f}' for v in r['returns'])} | {r['mean']:.1f} "
                     f"| {100 * lost(r, pe['full state']):.1f}% |")  # fmt: skip
    lines += ["", f"The wall from its position only (noise {NOISE}, process noise {NOISE}), "
              f"PETS through the oracle with the CBF filter (gamma 0.3) on the EKF's belief, "
              f"{args.wall_episodes} episodes of 100 steps:", "",
              "| filter | episodes with a violation | violating steps | min h | mean h, last 20 "
              "steps | infeasible steps per episode | mean return |",
              "|---|---|---|---|---|---|---|"]  # fmt: skip
    for c, r in wall.items():
        name = "on the mean (k = 0)" if c == 0.5 else f"on the belief, confidence {c}"
        lines.append(f"| {name} | {r['episodes_violating']} | {r['violating_steps']} | "
                     f"{r['min_h']:.4f} | {r['final_gap']:.4f} | {r['infeasible_steps']:.1f} | "
                     f"{r['mean_return']:.1f} |")  # fmt: skip
    update_section("estimation_control", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
