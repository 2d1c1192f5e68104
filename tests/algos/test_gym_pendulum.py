"""The data-support cost and the seed phase in steps, on Gymnasium's InvertedPendulum-v5.

Every plan that keeps the pole up over the horizon scores the same under an alive-only reward,
so a model that never saw the rail end cannot tell a plan that drives the cart into it from
one that keeps it in the middle. With ``support``, every imagined step outside the box of the
data seen costs a little (its distance out of the box, in box widths), so the plan that stays
inside ranks higher, and a plan that keeps the pole up longer still ranks above one that drops
it.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbrax import tasks
from mbrax.algos.pets import PETS, PETSConfig
from mbrax.data.buffer import buffer_add
from mbrax.models.base import prediction
from mbrax.rollout import data_support, propagate, support_box
from mbrax.types import Transition

H = 25


class RailBlind:
    """The cart moves 0.05 per step per unit of force, the pole stays upright: a model that
    has not learned the rail end at |x| = 1 (deterministic, ``E`` members alike)."""

    obs_dim, act_dim = 4, 1
    probabilistic = False
    has_reward = False
    has_termination = False

    def predict(self, p, obs, action, *, key=None):
        del p, key
        nxt = obs.at[0].add(0.05 * action[0]).at[2].set(0.05 * action[0])
        return prediction(nxt, jnp.zeros_like(nxt))


@pytest.fixture(scope="module")
def task():
    t = tasks.make_gym_task("InvertedPendulum-v5")
    yield t
    t.close()


def returns(task, support=None, margin=0.0, cost=0.02, obs=None):
    model, params = RailBlind(), jnp.zeros((2, 1))
    # candidates: push right all along (x reaches 1.25), stand still, push left for 8 steps
    actions = jnp.stack([jnp.ones((H, 1)), jnp.zeros((H, 1)),
                         jnp.concatenate([-jnp.ones((8, 1)), jnp.zeros((H - 8, 1))])])  # fmt: skip
    obs = jnp.zeros(4) if obs is None else obs
    r = propagate(model, params, jax.random.PRNGKey(0), obs, actions,
                  reward_fn=task.reward, terminated_fn=task.terminated, method="all",
                  support=support, support_margin=margin, support_cost=cost)  # fmt: skip
    return np.asarray(r.returns)


def test_without_support_the_alive_reward_ties_every_plan_that_keeps_the_pole_up(task):
    np.testing.assert_array_equal(returns(task), [H, H, H])
    np.testing.assert_array_equal(returns(task, jnp.full((2, 4), 0.0), cost=0.0), [H, H, H])


def out_cost(xs, lo, hi, cost=0.02):
    """The support cost of cart positions ``xs`` (the other dimensions inside the box)."""
    xs = np.asarray(xs)
    return cost * np.sum((np.maximum(lo - xs, 0) + np.maximum(xs - hi, 0)) / (hi - lo))


def test_support_ranks_the_plan_that_stays_in_the_data_above_one_that_leaves(task):
    support = jnp.array([[-1.0, -0.2, -2.0, -5.0], [1.01, 0.2, 2.0, 5.0]])
    r = returns(task, support)
    t = np.arange(1, H + 1)
    # x = 0.05 t leaves [-1, 1.01] at t = 21
    np.testing.assert_allclose(r, [H - out_cost(0.05 * t, -1.0, 1.01), H, H], rtol=1e-5)
    assert r[1] > r[0] > H - 1
    # widened by half its width (to about [-2, 2]) the box holds every step of the horizon
    np.testing.assert_array_equal(returns(task, support, margin=0.5), [H, H, H])
    # a narrow box: pushing left for 8 steps (x = -0.4) is outside [-0.31, 1.01] from step 7
    narrow = support.at[0, 0].set(-0.31)
    left = -0.05 * np.minimum(t, 8)
    expected = [H - out_cost(0.05 * t, -0.31, 1.01), H, H - out_cost(left, -0.31, 1.01)]
    np.testing.assert_allclose(returns(task, narrow), expected, rtol=1e-5)
    # farther out costs more: the plan back into the box ranks above the one that stays out
    back = np.concatenate([-np.ones((8, 1)), np.ones((8, 1)), np.zeros((H - 16, 1))])
    r = propagate(RailBlind(), jnp.zeros((2, 1)), jax.random.PRNGKey(0), jnp.zeros(4),
                  jnp.stack([jnp.asarray(back, jnp.float32),
                             jnp.concatenate([-jnp.ones((8, 1)), jnp.zeros((H - 8, 1))])]),
                  reward_fn=task.reward, terminated_fn=task.terminated, method="all",
                  support=narrow, support_cost=0.02).returns  # fmt: skip
    assert r[0] > r[1]


def test_a_plan_that_keeps_the_pole_up_longer_outranks_the_support_cost(task):
    # the pole leans 0.19 and the model's pole falls by 0.005 per step unless the cart is
    # pushed: push right (out of the box) keeps it up, standing still drops it at step 3
    class Leaning(RailBlind):
        def predict(self, p, obs, action, *, key=None):
            nxt = super().predict(p, obs, action).mean
            nxt = nxt.at[1].add(0.005 * (1.0 - action[0]))
            return prediction(nxt, jnp.zeros_like(nxt))

    support = jnp.array([[-0.1, -0.2, -2.0, -5.0], [0.1, 0.2, 2.0, 5.0]])
    actions = jnp.stack([jnp.ones((H, 1)), jnp.zeros((H, 1))])
    r = propagate(Leaning(), jnp.zeros((1, 1)), jax.random.PRNGKey(0),
                  jnp.array([0.0, 0.19, 0.0, 0.0]), actions, reward_fn=task.reward,
                  terminated_fn=task.terminated, method="all", support=support,
                  support_cost=0.02).returns  # fmt: skip
    # pushing: x = 0.05 t leaves [-0.1, 0.1] at t = 3; standing: falls at t = 3 (angle 0.205,
    # 0.005 out of the box, its reward 0)
    x = 0.05 * np.arange(1, H + 1)
    np.testing.assert_allclose(r, [H - out_cost(x, -0.1, 0.1), 2.0 - 0.02 * 0.005 / 0.4],
                               rtol=1e-4)  # fmt: skip
    assert r[0] > r[1]


def test_support_box_is_widened_by_its_margin():
    support = jnp.array([[0.0, -1.0], [1.0, 1.0]])
    lo, hi = support_box(support, 0.25)
    np.testing.assert_allclose(lo, [-0.25, -1.5])
    np.testing.assert_allclose(hi, [1.25, 1.5])


def test_a_state_out_of_the_box_is_pulled_back(task):
    # the cart starts at x = 0.6, out of [-0.5, 0.5]: coming back costs less than staying
    support = jnp.array([[-0.5, -0.2, -2.0, -5.0], [0.5, 0.2, 2.0, 5.0]])
    actions = jnp.stack([-jnp.ones((H, 1)), jnp.zeros((H, 1)), jnp.ones((H, 1))])
    r = propagate(RailBlind(), jnp.zeros((1, 1)), jax.random.PRNGKey(0),
                  jnp.array([0.6, 0.0, 0.0, 0.0]), actions, reward_fn=task.reward,
                  terminated_fn=task.terminated, method="all", support=support,
                  support_cost=0.02).returns  # fmt: skip
    assert r[0] > r[1] > r[2]


def test_data_support_is_the_box_of_the_valid_finite_transitions():
    obs = jnp.array([[0.0, 1.0], [2.0, -1.0], [50.0, 50.0], [jnp.nan, 0.5]])
    nxt = jnp.array([[0.5, 3.0], [1.0, -2.0], [-50.0, 50.0], [0.2, 0.4]])
    valid = jnp.array([True, True, False, True])
    box = np.asarray(data_support(obs, nxt, valid))
    np.testing.assert_allclose(box, [[0.0, -2.0], [2.0, 3.0]])


def test_pets_plans_with_the_box_of_its_buffer(task):
    pets = PETS(task, PETSConfig(episodes=2, support_cost=0.05), seed=0)
    rng = np.random.default_rng(0)
    n = 6
    obs = rng.uniform(-0.5, 0.5, (n, 4)).astype(np.float32)
    nxt = obs + 0.1
    trs = Transition(obs=obs, action=np.zeros((n, 1), np.float32),
                     reward=np.ones(n, np.float32), next_obs=nxt,
                     terminated=np.zeros(n, bool), truncated=np.zeros(n, bool),
                     episode=np.zeros(n, np.int32))  # fmt: skip
    pets.buffer = buffer_add(pets.buffer, jax.tree.map(jnp.asarray, trs))
    box = np.asarray(pets.support())
    np.testing.assert_allclose(box[0], np.minimum(obs, nxt).min(0), rtol=1e-6)
    np.testing.assert_allclose(box[1], np.maximum(obs, nxt).max(0), rtol=1e-6)
    off = PETS(task, PETSConfig(episodes=2), seed=0)
    assert off.support() is None
    with pytest.raises(ValueError, match="support margin"):
        PETSConfig(support_margin=-0.1)
    with pytest.raises(ValueError, match="support cost"):
        PETSConfig(support_cost=-1.0)


def test_the_seed_phase_goes_on_until_it_holds_seed_steps(task):
    pets = PETS(task, PETSConfig(episodes=3, seed_steps=40), seed=0)
    row = pets.run_episode()  # random actions: a random episode lasts a few steps here
    assert row["env_steps"] >= 40 and int(pets.buffer.size) == row["env_steps"]
    assert pets.episode == 1
    d = jax.tree.map(lambda a: np.asarray(a)[: row["env_steps"]], pets.buffer.data)
    assert d.terminated.sum() >= 2  # several resets, each ended by the pole's fall
    assert not d.terminated[:-1].all()
    # the buffer has room for the seed steps besides the episodes
    assert pets.buffer.capacity == 3 * task.spec.episode_len + 40
    # without seed steps the seed episode is one reset
    one = PETS(task, PETSConfig(episodes=3), seed=0)
    assert one.run_episode()["env_steps"] < 40
    with pytest.raises(ValueError, match="seed steps"):
        PETSConfig(seed_steps=-1)
