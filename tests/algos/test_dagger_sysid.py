"""DAgger for system identification against one-shot identification on the pendulum swing-up."""

import numpy as np
import pytest

from mbrax.algos.dagger_sysid import DaggerConfig, compare


def test_config_validation():
    with pytest.raises(ValueError, match="iterations"):
        DaggerConfig(iterations=0)
    with pytest.raises(ValueError, match="action_noise"):
        DaggerConfig(action_noise=-0.1)
    assert DaggerConfig(explore_steps=300, iterations=4, episode_len=150).budget == 900


def test_dagger_and_one_shot_fit_on_the_same_budget():
    """The loop's mechanics on a small problem. Which method wins is measured by
    benchmarks/dagger_sysid.py (3 seeds, BENCHMARKS.md), not here."""
    cfg = DaggerConfig(episode_len=25, explore_steps=50, iterations=2, eval_episodes=1,
                       hidden=(8,), horizon=5, population=16, elites=4, cem_iterations=1,
                       max_epochs=3, seed=0)  # fmt: skip
    res = compare(cfg)
    one, dag = res["one_shot"], res["dagger"]
    # the same budget of real transitions for both final models
    assert one["transitions"] == dag["transitions"] == cfg.budget == 100
    # each round adds one controller episode to the data the model is refitted on
    rounds = dag["rounds"]
    assert [r["round"] for r in rounds] == [1, 2]
    assert [r["transitions"] for r in rounds] == [75, 100]
    for r in rounds:
        assert np.isfinite(r["return"]) and r["path_error_before_refit"] >= 0.0
    # errors are measured on real paths: finite, and each model scored on the other's path
    for v in (one["path_error"], dag["path_error"], *res["cross"].values()):
        assert np.isfinite(v) and v >= 0.0
    assert len(one["eval_returns"]) == len(dag["eval_returns"]) == 1
