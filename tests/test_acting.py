"""The acting loop: one episode as a scan, B environments with their own resets, the Gymnasium
loop, and termination kept apart from truncation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbrax import acting, tasks
from mbrax.algos.pets import PETS, PETSConfig
from mbrax.tasks.cartpole_track import TRACK

TASK = tasks.BUILTIN_TASKS["cartpole-track-terminal"](episode_len=60)


def push_right():
    """Full force to the right: the cart leaves the track within the episode."""
    return acting.actor(lambda s, k, obs, ts: (jnp.ones(1), s, obs[0]))


def test_episode_stops_its_data_at_the_termination():
    ep = jax.jit(lambda k: acting.episode(TASK, push_right(), k))(jax.random.PRNGKey(0))
    valid = np.asarray(ep.valid)
    n = int(valid.sum())
    assert 0 < n < TASK.spec.episode_len  # it did terminate, before the time limit
    assert valid[:n].all() and not valid[n:].any()  # a prefix
    kept = ep.kept()
    assert kept.obs.shape[0] == n
    # the last kept transition is the terminal one, and the only one; the cart is off the track
    assert kept.terminated[-1] and not kept.terminated[:-1].any()
    assert kept.next_obs[-1, 0] > TRACK and np.all(kept.obs[:, 0] <= TRACK)
    assert not kept.truncated.any()  # terminated, not cut by the time limit
    # the return counts the rewards up to and including the terminal step, no further
    np.testing.assert_allclose(float(ep.ret), kept.reward.sum(), rtol=1e-6)
    assert float(ep.ret) != pytest.approx(float(np.sum(ep.transitions.reward)))
    # extras are recorded per step; x holds the state before each step and after the last
    np.testing.assert_allclose(np.asarray(ep.extras)[:n], kept.obs[:, 0])
    np.testing.assert_allclose(np.asarray(ep.x)[1 : n + 1, 0], kept.next_obs[:, 0], atol=1e-6)


def test_a_task_that_does_not_terminate_is_truncated_at_its_time_limit():
    task = tasks.cartpole_track(episode_len=20)
    act = acting.uniform_actor(task.spec.act_low, task.spec.act_high)
    ep = acting.episode(task, act, jax.random.PRNGKey(1))
    kept = ep.kept()
    assert kept.obs.shape[0] == 20
    assert kept.truncated[-1] and not kept.truncated[:-1].any() and not kept.terminated.any()


def test_vmapped_episodes_terminate_each_on_their_own():
    keys = jax.random.split(jax.random.PRNGKey(2), 4)
    # actors that push with different forces leave the track at different steps
    forces = jnp.asarray([1.0, 0.5, 0.25, 0.0])

    def run(k, f):
        act = acting.actor(lambda s, kk, obs, ts: (jnp.full((1,), f), s, ()))
        return acting.episode(TASK, act, k)

    eps = jax.jit(jax.vmap(run))(keys, forces)
    lengths = np.asarray(eps.length)
    assert lengths[0] < lengths[1] < lengths[2] < lengths[3] == TASK.spec.episode_len
    for b in range(4):  # each batch row is the episode that key and force give alone
        one = run(keys[b], forces[b])
        assert int(one.length) == lengths[b]
        np.testing.assert_allclose(np.asarray(eps.ret)[b], float(one.ret), rtol=1e-5)


def test_run_steps_resets_each_environment_at_its_own_end():
    act = push_right()
    envs = acting.envs_init(TASK, act, jax.random.PRNGKey(3), 3)
    steps = 2 * TASK.spec.episode_len
    envs, trs, _ = jax.jit(lambda e: acting.run_steps(TASK, act, e, steps))(envs)
    trs = jax.tree.map(np.asarray, trs)  # [steps, B]
    for b in range(3):
        done = trs.terminated[:, b] | trs.truncated[:, b]
        ends = np.flatnonzero(done)
        assert ends.size >= 2  # at least two episodes ended in this environment
        for t in ends[ends < steps - 1]:
            # the next transition starts a new episode, from a reset state near the centre
            assert trs.episode[t + 1, b] == trs.episode[t, b] + 3
            assert abs(trs.obs[t + 1, b, 0]) < 0.2
            assert trs.next_obs[t, b, 0] > TRACK  # the terminal next_obs is the true one
        # within an episode, each step continues the last
        same = trs.episode[1:, b] == trs.episode[:-1, b]
        np.testing.assert_array_equal(trs.obs[1:, b][same], trs.next_obs[:-1, b][same])
    # episode ids stay unique across environments: environment b's are b, b + 3, b + 6, ...
    np.testing.assert_array_equal(trs.episode % 3, np.broadcast_to(np.arange(3), trs.episode.shape))


def test_gym_episode_stops_at_the_termination():
    tasks.register_jax_tasks_with_gymnasium()
    env = tasks.make_gym_task(
        "mbrax/cartpole-track-terminal-v0",
        episode_len=60,
        reward=TASK.reward,
        terminated=TASK.terminated,
    )
    act = lambda s, k, obs: (np.ones(1, np.float32), s)
    trs, _ = acting.gym_episode(env, act, None, jax.random.PRNGKey(4), episode_id=7)
    n = trs.obs.shape[0]
    assert n < 60 and trs.terminated[-1] and not trs.terminated[:-1].any()
    assert not trs.truncated.any() and np.all(trs.episode == 7)


def test_pets_buffer_holds_no_post_terminal_transition():
    cfg = PETSConfig(episodes=2, seed_episodes=2)
    pets = PETS(TASK, cfg, seed=0)
    # random actions at full scale: a cart that leaves the track ends its episode
    rows = [pets.run_episode() for _ in range(2)]
    buf = jax.tree.map(np.asarray, pets.buffer.data)
    n = int(pets.buffer.size)
    assert n == rows[-1]["env_steps"] and n <= 2 * TASK.spec.episode_len
    for e in range(2):
        sel = buf.episode[:n] == e
        term = buf.terminated[:n][sel]
        # an episode's data ends at its terminal transition: nothing after it
        assert not term[:-1].any()
        assert term[-1] or buf.truncated[:n][sel][-1]
        assert np.all(np.abs(buf.obs[:n][sel][:, 0]) <= TRACK)
