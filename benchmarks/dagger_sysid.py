"""DAgger for system identification vs one-shot identification (pendulum swing-up, small MLP).

Both methods fit the same MLP class on the same budget of real transitions: one-shot on
random-action exploration only, DAgger on the first exploration share plus its own controller
episodes (refit after each). Reported per seed: the DAgger episodes' returns, both final
models' noise-free evaluation returns, and their one-step errors along the controller's path.

    .venv/bin/python benchmarks/dagger_sysid.py [--seeds 0 1 2] [--write]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from mbrax.algos.dagger_sysid import DaggerConfig, compare


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--iterations", type=int, default=DaggerConfig.iterations)
    ap.add_argument(
        "--write", action="store_true", help="write benchmarks/results/dagger_sysid.json"
    )
    args = ap.parse_args()

    t0 = time.perf_counter()
    runs = []
    for seed in args.seeds:
        cfg = DaggerConfig(seed=seed, iterations=args.iterations)
        res = compare(cfg)
        res["seed"] = seed
        runs.append(res)
        one, dag = res["one_shot"], res["dagger"]
        print(f"seed {seed}: DAgger episodes " + ", ".join(f"{r['return']:.1f}"
              for r in dag["rounds"]))  # fmt: skip
    cfg = DaggerConfig(iterations=args.iterations)
    print(f"\nconfig: {cfg}\nbudget: {cfg.budget} real transitions per method "
          f"(one-shot: all random; DAgger: {cfg.explore_steps} random + "
          f"{cfg.iterations} x {cfg.episode_len} controller)\n")  # fmt: skip
    head = (
        f"{'seed':>4} | {'one-shot return':>16} | {'DAgger return':>14} | "
        f"{'one-shot path err':>17} | {'DAgger path err':>15} | {'one-shot on DAgger path':>23}"
    )
    print(head)
    print("-" * len(head))
    for r in runs:
        one, dag = r["one_shot"], r["dagger"]
        print(f"{r['seed']:>4} | {one['eval_return']:>16.1f} | {dag['eval_return']:>14.1f} | "
              f"{one['path_error']:>17.2e} | {dag['path_error']:>15.2e} | "
              f"{r['cross']['one_shot_model_on_dagger_path']:>23.2e}")  # fmt: skip
    one_ret = float(np.mean([r["one_shot"]["eval_return"] for r in runs]))
    dag_ret = float(np.mean([r["dagger"]["eval_return"] for r in runs]))
    one_err = float(np.median([r["one_shot"]["path_error"] for r in runs]))
    dag_err = float(np.median([r["dagger"]["path_error"] for r in runs]))
    wins = sum(r["dagger"]["eval_return"] > r["one_shot"]["eval_return"] for r in runs)
    secs = time.perf_counter() - t0
    print(f"\nmean eval return: one-shot {one_ret:.1f}, DAgger {dag_ret:.1f} "
          f"(DAgger better on {wins}/{len(runs)} seeds); median path error: one-shot "
          f"{one_err:.2e}, DAgger {dag_err:.2e}; {secs:.0f} s")  # fmt: skip

    if args.write:
        from _report import write_results

        figures = [
            {"name": "one_shot_eval_return", "value": one_ret, "unit": "return"},
            {"name": "dagger_eval_return", "value": dag_ret, "unit": "return"},
            {"name": "dagger_minus_one_shot_return", "value": dag_ret - one_ret,
             "unit": "return", "target": {"min": 0.0}},
            {"name": "one_shot_path_error", "value": one_err, "unit": "mse"},
            {"name": "dagger_path_error", "value": dag_err, "unit": "mse"},
            {"name": "path_error_ratio", "value": dag_err / one_err, "unit": "ratio",
             "target": {"max": 1.0}},
            {"name": "dagger_wins", "value": wins, "unit": f"of {len(runs)} seeds"},
            {"name": "seconds", "value": secs, "unit": "s"},
        ]  # fmt: skip
        path = write_results("dagger_sysid", figures, {"config": repr(cfg), "runs": runs})
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
