"""The actor that carries a belief: it acts on the estimate, and the estimate tracks the state."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbrax import acting, estimation, tasks
from mbrax.estimation.acting import build_estimator, estimated_transitions, estimating_actor


def test_the_inner_actor_sees_the_belief_and_the_belief_tracks_the_wall():
    task = tasks.make("wall", obs="positions", obs_noise=0.01, process_noise=0.01,
                      episode_len=40)  # fmt: skip

    def act(state, key, obs, task_state):  # a braking controller; records what it was given
        return jnp.clip(-obs[1:2] - obs[0:1] - 0.5, -1, 1), state, (obs, task_state.x)

    est = build_estimator(task, "ekf")
    ep = jax.jit(lambda k: acting.episode(task, estimating_actor(acting.actor(act), est, task),
                                          k))(jax.random.PRNGKey(0))  # fmt: skip
    (obs_seen, x_seen), estimate = ep.extras
    np.testing.assert_allclose(obs_seen, estimate.mean, rtol=1e-6)  # the wall observes x
    np.testing.assert_allclose(x_seen, estimate.mean, rtol=1e-6)
    assert bool(jnp.all(estimate.ok))
    err = np.asarray(estimate.mean - ep.x[:-1])
    sd = np.sqrt(np.asarray(jnp.diagonal(estimate.cov, axis1=1, axis2=2)))
    # the position within the measurement noise, both within 4 of the belief's own std (NEES)
    assert np.sqrt(np.mean(err[10:, 0] ** 2)) < 0.01
    assert np.all(np.abs(err[10:]) < 4 * sd[10:])
    trs = estimated_transitions(task, ep.kept(), estimate.mean)
    assert trs.obs.shape == (39, 2)
    np.testing.assert_allclose(trs.next_obs[:-1], trs.obs[1:])
    # the RTS-smoothed states: every transition kept; each state also conditioned on the
    # measurements after it, so the unmeasured velocity is closer to the truth than filtered
    smooth = estimated_transitions(task, ep.kept(), estimate.mean, smoothed=True)
    assert smooth.obs.shape == (40, 2) and smooth.next_obs.shape == (40, 2)
    np.testing.assert_allclose(smooth.next_obs[:-1], smooth.obs[1:])
    np.testing.assert_array_equal(smooth.action, np.asarray(ep.transitions.action))
    err_s = np.asarray(np.concatenate([smooth.obs, smooth.next_obs[-1:]]) - ep.x)
    rmse = lambda e: np.sqrt(np.mean(e[10:, 1] ** 2))
    assert rmse(err_s) < rmse(err), (rmse(err_s), rmse(err))


def test_an_estimator_needs_a_measured_task_with_noise():
    with pytest.raises(ValueError, match="choose an estimator"):
        build_estimator(tasks.make("wall", obs="positions", obs_noise=0.01), "none")
    with pytest.raises(ValueError, match="partially observed"):
        build_estimator(tasks.make("wall"), "ukf")
    with pytest.raises(ValueError, match="measurement noise"):
        build_estimator(tasks.make("wall", obs="positions"), "pf")
    assert build_estimator(tasks.make("wall"), "none") is None
    with pytest.raises(ValueError, match="unknown estimator 'kf'"):
        estimation.make_estimator("kf", None, state_dim=2)
