"""Mirror-descent GPS: the C-step's penalty keeps the trajectory near the policy, and the
alternation brings trajectories and policy into agreement without recompiling."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbrax import tasks
from mbrax.algos.gps import GPS, GPSConfig

H = 20
TINY = GPSConfig(conditions=2, samples=1, ilqr_iterations=5, init_horizon=8, init_iterations=2,
                 hidden=(16,), fit_steps=200, batch_size=32, learning_rate=3e-3, eta=0.5,
                 eta_factor=4.0)  # fmt: skip


@pytest.fixture(scope="module")
def gps():
    """One GPS for the module: its jitted steps compile once."""
    return GPS(tasks.make("pendulum-swingup", episode_len=H), TINY)


def test_the_penalty_keeps_the_trajectory_near_the_policy(gps):
    """Against the same fresh policy and from the same warm start, a heavier penalty gives
    trajectories whose actions are closer to the policy's at their states."""
    g = gps
    state = g.init(jax.random.PRNGKey(0))
    gaps = []
    for eta in (0.01, 100.0):
        xs, us, _ = g.c_step(state.student, state.x0, state.us, jnp.float32(eta))
        gaps.append(g.disagreement(state.student, xs, us))
    assert gaps[1] < 0.5 * gaps[0], gaps


def test_trajectories_and_policy_come_to_agree(gps):
    g = gps
    state = g.init(jax.random.PRNGKey(1))
    rows = []
    for _ in range(3):
        state, row = g.iterate(state)
        rows.append(row)
    assert [r["eta"] for r in rows] == [0.5, 2.0, 8.0]
    assert [r["labels"] for r in rows] == [2 * 2 * H * k for k in (1, 2, 3)]
    assert rows[-1]["solves"] == 2 * H + 3 * 2  # the MPC start, then one solve per condition
    assert all(r["loss_after"] < r["loss_before"] for r in rows)
    assert rows[-1]["disagreement_after"] < 0.2 * rows[0]["disagreement_before"]
    assert all(np.isfinite(r["trajectory_cost"]) for r in rows)
    assert g.c_step._cache_size() == 1 and g.s_step._cache_size() == 1
