"""Learning a model from measurements: the ensemble trained on RTS-smoothed states, on the
filter's means and on the true states (issue: acting on measurements, item 5).

    .venv/bin/python benchmarks/estimation_learning.py [--episodes 6] [--seeds 0 1 2]
        [--pets-episodes 0] [--pets-seeds 0 1]

cartpole-swingup observed as `--obs positions` (cart position and pole angle, noise std
`--noise`, 0.01 by default).
The data: `--episodes` episodes of iLQR-MPC through the task's physics acting on the EKF's
mean, with Gaussian noise (std 0.3) on every action so the data covers more than one swing-up
(the measurements, the actions, the filter's means and the true states are all logged). The
same transitions give three training sets: the true states (the reference a fully observed
system would give), the filtered means (``estimated_transitions``, what PETS learned from
before) and the RTS-smoothed means (``smoothed=True``). Each trains PETS's default ensemble
(5 members, 3x128, 100 epochs with early stopping), for every seed in `--seeds`; each is then
measured on held-out true transitions (2 episodes of the same controller, other seeds): the
one-step RMSE of the mean prediction and the RMSE of a 10-step open-loop rollout of the
members' mean, both in the observation's units.

With `--pets-episodes N > 0`, PETS itself (default config) runs N episodes from positions with
the EKF, learning from smoothed and from filtered states (`--estimates`), and on the full state,
seeds `--pets-seeds` (`--pets-variants` picks among state, smoothed, filtered): the
returns per episode, and the return lost against the full state (mean of the last 3 episodes).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from _report import machine, update_section, write_results
from mbrax import acting, tasks
from mbrax.algos.pets import PETS, PETSConfig
from mbrax.estimation import acting as belief
from mbrax.planners import ilqr_mpc
from mbrax.tasks.base import ilqr_costs
from mbrax.types import Transition

ACTION_NOISE, HORIZON = 0.3, 10


def collect(task, seeds):
    """iLQR-MPC on the EKF's mean with noisy actions: per episode the Episode (measurements as
    obs) and the filter's means."""
    est = belief.build_estimator(task, "ekf")
    cost, final = ilqr_costs(task)
    mpc = ilqr_mpc(dynamics=task.dynamics, cost=cost, final_cost=final, horizon=40,
                   act_dim=1, state_dim=4, low=task.spec.act_low, high=task.spec.act_high,
                   iterations=5)  # fmt: skip

    def act(ms, key, obs, ts):
        u, ms, _ = mpc.step(ms, ts.x)
        return u + ACTION_NOISE * jax.random.normal(key, u.shape), ms, ()

    inner = acting.actor(act, lambda k, o: mpc.init())
    run = jax.jit(lambda k: acting.episode(task, belief.estimating_actor(inner, est, task), k))
    out = []
    for s in seeds:
        ep = run(jax.random.PRNGKey(1000 + s))
        out.append((ep, np.asarray(ep.extras[1].mean)))
    return out


def true_transitions(task, ep):
    obs = np.asarray(jax.vmap(task.observe)(ep.x))
    trs = jax.tree.map(np.asarray, ep.kept())
    return trs._replace(obs=obs[:-1], next_obs=obs[1:])


def training_sets(task, episodes):
    sets = {"true states": [], "filtered": [], "smoothed": []}
    for ep, means in episodes:
        sets["true states"].append(true_transitions(task, ep))
        sets["filtered"].append(belief.estimated_transitions(task, ep.kept(), means))
        sets["smoothed"].append(belief.estimated_transitions(task, ep.kept(), means, True))
    cat = lambda parts: jax.tree.map(lambda *a: np.concatenate(a), *parts)
    return {k: cat(v) for k, v in sets.items()}


def state_rmse(task, episodes):
    """RMSE per state component (angle wrapped) of the filtered and the smoothed means."""
    f, s = [], []
    for ep, means in episodes:
        x = np.asarray(ep.x)
        sm, _ = belief.smoothed_states(task, ep.kept())
        for store, m in ((f, means), (s, np.asarray(sm))):
            e = m - x[: len(m)]
            e[:, 2] = np.angle(np.exp(1j * e[:, 2]))
            store.append(e)
    r = lambda es: np.sqrt(np.mean(np.concatenate(es) ** 2, axis=0)).tolist()
    return {"filtered": r(f), "smoothed": r(s)}


def model_errors(pets, held_out):
    """One-step RMSE of the elites' mean prediction and the RMSE of a HORIZON-step open-loop
    rollout of it, on held-out true transitions."""
    model, params, elites = pets.model, pets.params, pets.elites

    @jax.jit
    def mean_next(obs, action):
        pred = jax.vmap(lambda e: model.predict(jax.tree.map(lambda p: p[e], params), obs,
                                                action).mean)(elites)  # fmt: skip
        return jnp.mean(pred, axis=0)

    one = jax.vmap(mean_next)
    obs, act, nxt = (jnp.asarray(a) for a in (held_out.obs, held_out.action, held_out.next_obs))
    one_step = float(jnp.sqrt(jnp.mean(jnp.sum((one(obs, act) - nxt) ** 2, -1))))

    @jax.jit
    def rollout(o0, acts):
        def step(o, a):
            o = mean_next(o, a)
            return o, o

        return jax.lax.scan(step, o0, acts)[1]

    T = held_out.obs.shape[0] // 200 * 200
    errs = []
    for start in range(0, T, 200):  # per held-out episode, windows every 25 steps
        for t0 in range(start, start + 200 - HORIZON, HORIZON):
            pred = rollout(obs[t0], act[t0 : t0 + HORIZON])
            errs.append(np.asarray(pred - nxt[t0 : t0 + HORIZON]))
    rollout_rmse = float(np.sqrt(np.mean(np.sum(np.concatenate(errs) ** 2, -1))))
    return one_step, rollout_rmse


def fit_on(task, trs, seed):
    pets = PETS(task, PETSConfig(episodes=trs.obs.shape[0] // 200 + 1, estimator="ekf"), seed=seed)
    pets.add(Transition(*(jnp.asarray(a) for a in trs)))
    res = pets.fit_model()
    return pets, res


def pets_runs(task, estimates, episodes, seed):
    """PETS's returns per episode: from positions with the EKF learning from ``estimates``, or
    (``estimates`` "state") on the fully observed task."""
    if estimates == "state":
        pets = PETS(tasks.make("cartpole-swingup"), PETSConfig(episodes=episodes), seed=seed)
    else:
        cfg = PETSConfig(episodes=episodes, estimator="ekf", estimates=estimates)
        pets = PETS(task, cfg, seed=seed)
    return [float(pets.run_episode()["return"]) for _ in range(episodes)]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--pets-episodes", type=int, default=0)
    ap.add_argument("--pets-seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--pets-variants", nargs="+", default=["state", "smoothed", "filtered"])
    ap.add_argument("--noise", type=float, default=0.01)
    args = ap.parse_args()
    NOISE = args.noise
    task = tasks.make("cartpole-swingup", obs="positions", obs_noise=NOISE)
    t0 = time.perf_counter()
    train_eps = collect(task, range(args.episodes))
    test_eps = collect(task, range(100, 102))
    held_out = jax.tree.map(lambda *a: np.concatenate(a),
                            *[true_transitions(task, ep) for ep, _ in test_eps])  # fmt: skip
    sets = training_sets(task, train_eps)
    est_rmse = state_rmse(task, train_eps)
    print("state RMSE", est_rmse, flush=True)
    res = {k: {"one_step": [], "rollout": [], "transitions": int(v.obs.shape[0])}
           for k, v in sets.items()}  # fmt: skip
    for seed in args.seeds:
        for name, trs in sets.items():
            pets, _ = fit_on(task, trs, seed)
            one, roll = model_errors(pets, held_out)
            res[name]["one_step"].append(one)
            res[name]["rollout"].append(roll)
            print(name, seed, f"one-step {one:.4f} rollout {roll:.4f}", flush=True)
    pets_res = {}
    if args.pets_episodes > 0:
        for est in args.pets_variants:
            pets_res[est] = {s: pets_runs(task, est, args.pets_episodes, s)
                             for s in args.pets_seeds}  # fmt: skip
            print("pets", est, pets_res[est], flush=True)
    wall = time.perf_counter() - t0

    mean = lambda k, f: float(np.mean(res[k][f]))
    figures = [
        {"name": f"model_{f}_rmse_{k.replace(' ', '_')}", "value": mean(k, f), "unit": "obs"}
        for k in res
        for f in ("one_step", "rollout")
    ]
    ratio = mean("smoothed", "rollout") / mean("filtered", "rollout")
    figures.append({"name": "smoothed_over_filtered_rollout_rmse", "unit": "ratio", "value": ratio})
    tag = "" if NOISE == 0.01 else f"_noise{NOISE:g}"
    write_results("estimation_learning" + tag, figures,
                  {"models": res, "state_rmse": est_rmse, "pets": pets_res, "args": vars(args),
                   "wall_s": wall})  # fmt: skip
    cmd = (f".venv/bin/python benchmarks/estimation_learning.py --noise {NOISE:g} "
           f"--episodes {args.episodes} "
           f"--seeds {' '.join(map(str, args.seeds))} --pets-episodes {args.pets_episodes}"
           + (f" --pets-seeds {' '.join(map(str, args.pets_seeds))} --pets-variants "
              f"{' '.join(args.pets_variants)}" if args.pets_episodes
              else ""))  # fmt: skip
    comp = ["p", "v", "theta", "omega"]
    lines = [
        f"## Learning from measurements (noise {NOISE:g}): the ensemble on smoothed, filtered "
        "and true states",
        "",
        f"Machine: {machine()}. Date: {time.strftime('%Y-%m-%d')}. Command: `{cmd}`. "
        f"cartpole-swingup from positions (noise std {NOISE}); {args.episodes} training "
        f"episodes of iLQR-MPC on the EKF's mean with action noise {ACTION_NOISE}; PETS's "
        f"default ensemble fitted on each training set, seeds {args.seeds}; errors on 2 held-out "
        f"episodes' true transitions, in the observation's units.",
        "",
        "The training states against the truth (RMSE per component, angle wrapped):",
        "",
        "| states | " + " | ".join(comp) + " |",
        "|---|" + "---|" * len(comp),
    ]
    for k, v in est_rmse.items():
        lines.append(f"| {k} | " + " | ".join(f"{x:.4f}" for x in v) + " |")
    lines += ["", "The models:", "",
              f"| trained on | transitions | one-step RMSE | {HORIZON}-step rollout RMSE |",
              "|---|---|---|---|"]  # fmt: skip
    for k, v in res.items():
        lines.append(f"| {k} | {v['transitions']} | {mean(k, 'one_step'):.4f} "
                     f"({', '.join(f'{x:.4f}' for x in v['one_step'])}) | "
                     f"{mean(k, 'rollout'):.4f} ({', '.join(f'{x:.4f}' for x in v['rollout'])}) "
                     "|")  # fmt: skip
    if pets_res:
        lines += ["", f"PETS from positions with the EKF (default config), "
                  f"{args.pets_episodes} episodes, returns per episode:", "",
                  "| learns from | seed | returns | best |", "|---|---|---|---|"]  # fmt: skip
        last3 = {e: float(np.mean([np.mean(r[-3:]) for r in runs.values()]))
                 for e, runs in pets_res.items()}  # fmt: skip
        for est, runs in pets_res.items():
            for s, rets in runs.items():
                lines.append(f"| {est} | {s} | {', '.join(f'{r:.1f}' for r in rets)} | "
                             f"{max(rets):.1f} |")  # fmt: skip
        if "state" in last3:
            lines += ["", "Mean of the last 3 episodes over the seeds: " + ", ".join(
                f"{e} {v:.1f} (lost {100 * (1 - v / last3['state']):.1f}%)"
                for e, v in last3.items()) + "."]  # fmt: skip
    lines += ["", f"Wall time {wall:.0f} s."]
    update_section("estimation_learning" + tag, "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
