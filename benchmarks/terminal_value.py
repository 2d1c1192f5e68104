"""Terminal values in the planner's objective on cartpole-swingup, through the true dynamics.

A short SAC run (``--sac-steps`` env steps) gives a critic ``Q(s, a)`` (the smaller of its twin
critics); iCEM (160 candidates, 3 iterations, as PETS's default) plans through the oracle at a
short horizon with and without that critic closing every candidate's return
(``value_kind='q'``: ``sum_{t<H-1} g^t r_t + g^(H-1) Q(s_(H-1), a_(H-1))``, g = SAC's 0.99),
against horizon 25 without. Every configuration runs the same start states (``--episodes``),
each episode one compiled ``lax.scan``; time per step is the best of the timed episodes'
wall time after compile over their 200 steps. The SAC actor alone is reported for reference.

    .venv/bin/python benchmarks/terminal_value.py
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from _report import loaded, machine, update_section, write_results  # noqa: E402
from mbrax import acting  # noqa: E402
from mbrax.planners import make_planner  # noqa: E402
from mbrax.policies import networks as nets  # noqa: E402
from mbrax.policies.sac import SAC, SACConfig, evaluate  # noqa: E402
from mbrax.rollout import oracle_objective  # noqa: E402
from mbrax.tasks.cartpole import cartpole_swingup  # noqa: E402


def train_sac(task, steps: int, seed: int):
    cfg = SACConfig(hidden=(128, 128), warmup_steps=2000, chunk_steps=1000)
    sac = SAC(task, cfg)
    state, envs = sac.init(jax.random.PRNGKey(seed)), sac.envs_init(jax.random.PRNGKey(seed + 1))
    for _ in range(steps // cfg.chunk_steps):
        state, envs, _ = sac.train_chunk(state, envs)
    return state, cfg.discount


def mpc_episode_fn(task, horizon: int, use_value: bool, discount: float):
    spec = task.spec
    planner = make_planner("icem", horizon=horizon, low=spec.act_low, high=spec.act_high,
                           population=160, elites=16, iterations=3)  # fmt: skip

    def q(critic, o, a):
        return jnp.min(nets.twin_q(critic, o[None], a[None], spec.act_low, spec.act_high))

    @jax.jit
    def run(critic, key):
        def act(pstate, k, obs, task_state):
            kw = dict(terminal_value=q, value_params=critic, value_kind="q", discount=discount)
            kw = kw if use_value else {}
            objective = oracle_objective(task.dynamics, task.observe, task_state.x,
                                         reward_fn=task.reward, **kw)  # fmt: skip
            seq, pstate, _ = planner.plan(pstate, k, obs, objective)
            return seq[0], pstate, ()

        actor = acting.actor(act, init=lambda k, obs: planner.init())
        return acting.episode(task, actor, key).ret

    return run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sac-steps", type=int, default=20000)
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.sac_steps < 3000 or args.episodes < 1:
        print("terminal_value: --sac-steps must be >= 3000 and --episodes >= 1", file=sys.stderr)
        sys.exit(2)
    task = cartpole_swingup()
    t0 = time.perf_counter()
    sac_state, discount = train_sac(task, args.sac_steps, args.seed)
    sac_time = time.perf_counter() - t0
    keys = jax.random.split(jax.random.PRNGKey(1000 + args.seed), args.episodes)
    sac_ret = float(np.mean(np.asarray(evaluate(sac_state, task, keys[0], args.episodes))))
    configs = [(25, False), (10, False), (10, True), (5, False), (5, True)]
    rows, loads = [], [os.getloadavg()[0]]
    for horizon, use_value in configs:
        run = mpc_episode_fn(task, horizon, use_value, discount)
        jax.block_until_ready(run(sac_state.critic, keys[0]))  # compile
        rets, times = [], []
        for k in keys:
            t = time.perf_counter()
            rets.append(float(jax.block_until_ready(run(sac_state.critic, k))))
            times.append(time.perf_counter() - t)
        loads.append(os.getloadavg()[0])
        rows.append(dict(horizon=horizon, value=use_value, ret=float(np.mean(rets)),
                         ret_std=float(np.std(rets)),
                         ms=1e3 * min(times) / task.spec.episode_len))  # fmt: skip
        print(rows[-1], flush=True)
    figures = [dict(name=f"return_h{r['horizon']}{'_q' if r['value'] else ''}", value=r["ret"],
                    unit="return") for r in rows]  # fmt: skip
    figures += [dict(name=f"ms_per_step_h{r['horizon']}{'_q' if r['value'] else ''}",
                     value=r["ms"], unit="ms") for r in rows]  # fmt: skip
    figures.append(dict(name="sac_actor_return", value=sac_ret, unit="return"))
    write_results("terminal_value", figures, {"sac_steps": args.sac_steps})
    lines = [
        "## terminal_value: short horizons closed by a learned critic (cartpole-swingup, oracle)",
        "",
        f"Machine: {machine()}; {time.strftime('%Y-%m-%d')}; "
        f"`.venv/bin/python benchmarks/terminal_value.py --sac-steps {args.sac_steps} "
        f"--episodes {args.episodes} --seed {args.seed}`"
        + (" (other jobs shared the cores: times are inflated)" if loaded(loads) else ""),
        "",
        f"iCEM (160 candidates, 3 iterations) through the true dynamics, {args.episodes} "
        f"episodes of 200 steps from the same starts; the terminal value is the smaller twin "
        f"critic of a SAC run of {args.sac_steps} env steps ({sac_time:.0f} s to train; its "
        f"deterministic actor alone returns {sac_ret:.1f}), as Q at the last planned step, "
        f"discount {discount}.",
        "",
        "| horizon | terminal value | return (mean ± std) | ms per step |",
        "|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['horizon']} | {'SAC critic Q' if r['value'] else 'none'} | "
                     f"{r['ret']:.1f} ± {r['ret_std']:.1f} | {r['ms']:.2f} |")  # fmt: skip
    update_section("terminal_value", "\n".join(lines))


if __name__ == "__main__":
    main()
