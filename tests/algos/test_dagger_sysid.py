"""DAgger for system identification beats one-shot identification on the pendulum swing-up."""

import pytest

from mbrax.algos.dagger_sysid import DaggerConfig, compare


def test_config_validation():
    with pytest.raises(ValueError, match="iterations"):
        DaggerConfig(iterations=0)
    with pytest.raises(ValueError, match="action_noise"):
        DaggerConfig(action_noise=-0.1)
    assert DaggerConfig(explore_steps=300, iterations=4, episode_len=150).budget == 900


def test_dagger_beats_one_shot():
    cfg = DaggerConfig(seed=0)
    res = compare(cfg)
    one, dag = res["one_shot"], res["dagger"]
    # the same budget of real transitions for both final models
    assert one["transitions"] == dag["transitions"] == cfg.budget
    assert len(dag["rounds"]) == cfg.iterations
    # one-shot identification from random actions near hanging down leaves a large model error
    # along the controller's path; aggregation removes most of it ...
    assert dag["path_error"] < 0.1 * one["path_error"], (one["path_error"], dag["path_error"])
    assert res["cross"]["one_shot_model_on_dagger_path"] > 10 * dag["path_error"], res["cross"]
    # ... and the loop's controller scores higher (measured on this seed: 74.4 against 30.9;
    # the margin asked for is smaller, as the returns of a swing-up vary between machines)
    assert dag["eval_return"] > one["eval_return"] + 5.0, (
        one["eval_returns"],
        dag["eval_returns"],
    )
