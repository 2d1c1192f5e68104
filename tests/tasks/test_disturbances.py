"""Disturbed tasks (mbrax.tasks.disturbances): each kind on each channel adds what it says,
noise is reproducible from the key with the statistics of its std, the wrapper stays jittable
and vmappable, and the undisturbed path is the task itself."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbrax import acting, tasks
from mbrax.tasks.disturbances import Disturbance, disturbed, parse_disturbance
from mbrax.tasks.wall import wall_task

T = 30
# float32 round-off of O(1) values summed in another order (the disturbed step adds w after the
# nominal one): a few ulps
ATOL = 1e-6


def wall(**kw):
    return wall_task(episode_len=T, **kw)


def actions(key, n=T):
    return jax.random.uniform(key, (n, 1), minval=-0.8, maxval=0.8)


def run(task, key, acts):
    """One open-loop episode: its true states [T + 1, S] and observations [T, D]."""
    ep = acting.episode(task, acting.sequence_actor(acts), key)
    return ep.x, ep.transitions.obs, ep.transitions.next_obs, ep.transitions.reward


run_jit = jax.jit(run, static_argnums=0)


def dynamics_residual(task, xs, acts):
    """x_{t+1} - F(x_t, a_t) for every step: what was added to the nominal next state."""
    pred = jax.vmap(task.dynamics)(xs[:-1], jnp.clip(acts, -1.0, 1.0))
    return np.asarray(xs[1:] - pred)


@pytest.mark.parametrize("kind", ["impulse", "step"])
def test_impulse_and_step_on_the_dynamics_add_exactly_their_magnitude(kind):
    base, t0, m = wall(), 7, 0.25
    task = disturbed(base, Disturbance(kind, "dynamics", m, t0, dims=(1,)))
    acts = actions(jax.random.PRNGKey(1))
    xs, _, next_obs, rew = run_jit(task, jax.random.PRNGKey(0), acts)
    res = dynamics_residual(base, xs, acts)
    t = np.arange(T)
    want_v = np.where(t == t0, m, 0.0) if kind == "impulse" else np.where(t >= t0, m, 0.0)
    np.testing.assert_allclose(res[:, 1], want_v, atol=ATOL)
    np.testing.assert_allclose(res[:, 0], 0.0, atol=ATOL)  # only the velocity is pushed
    # what the step reports is of the disturbed state: observation and reward
    np.testing.assert_allclose(next_obs, xs[1:], atol=0)
    want_r = jax.vmap(base.reward)(xs[:-1], acts, xs[1:])
    np.testing.assert_allclose(rew, want_r, rtol=1e-6, atol=ATOL)


def test_a_per_dim_magnitude_on_all_dims():
    base = wall()
    task = disturbed(base, Disturbance("step", "dynamics", jnp.array([0.1, -0.2]), 3))
    acts = actions(jax.random.PRNGKey(2))
    xs, *_ = run_jit(task, jax.random.PRNGKey(0), acts)
    res = dynamics_residual(base, xs, acts)
    np.testing.assert_allclose(res[:3], 0.0, atol=ATOL)
    np.testing.assert_allclose(res[3:], np.broadcast_to([0.1, -0.2], res[3:].shape), atol=ATOL)


@pytest.mark.parametrize("kind", ["impulse", "step"])
def test_the_action_disturbance_adds_to_the_applied_action_within_its_bounds(kind):
    base, t0, m = wall(), 20, 0.5
    task = disturbed(base, Disturbance(kind, "action", m, t0))
    acts = jnp.concatenate([jnp.full((T // 2, 1), 0.2), jnp.full((T - T // 2, 1), 0.9)])
    xs, *_ = run_jit(task, jax.random.PRNGKey(0), acts)
    t = np.arange(T)[:, None]
    w = np.where(t == t0, m, 0.0) if kind == "impulse" else np.where(t >= t0, m, 0.0)
    applied = np.clip(np.asarray(acts) + w, -1.0, 1.0)  # 0.9 + 0.5 saturates at 1
    assert applied.max() == 1.0
    # the states are those of the nominal task under the applied actions
    xs_nom, *_ = run_jit(base, jax.random.PRNGKey(0), jnp.asarray(applied, jnp.float32))
    np.testing.assert_allclose(xs, xs_nom, atol=ATOL)
    # a command beyond the bounds is clipped before the disturbance is added
    s, _ = task.reset(jax.random.PRNGKey(0))
    s = s._replace(t=jnp.asarray(t0, jnp.int32))
    s2, *_ = task.step(s, jnp.array([5.0]))
    s_nom, *_ = base.step(s, jnp.array([1.0]))  # 1 + 0.5 saturates
    np.testing.assert_allclose(s2.x, s_nom.x, atol=ATOL)
    s_neg, *_ = disturbed(base, Disturbance(kind, "action", -m, t0)).step(s, jnp.array([5.0]))
    s_half, *_ = base.step(s, jnp.array([1.0 - m]))
    np.testing.assert_allclose(s_neg.x, s_half.x, atol=ATOL)


@pytest.mark.parametrize("t0", [0, 5])
def test_the_observation_disturbance_changes_what_is_seen_not_the_state(t0):
    base, m = wall(), jnp.array([0.3, -0.1])
    task = disturbed(base, Disturbance("impulse", "observation", m, t0))
    acts = actions(jax.random.PRNGKey(3))
    xs, obs, next_obs, rew = run_jit(task, jax.random.PRNGKey(0), acts)
    xs_nom, obs_nom, _, rew_nom = run_jit(base, jax.random.PRNGKey(0), acts)
    np.testing.assert_array_equal(xs, xs_nom)  # open loop: the physics is untouched
    np.testing.assert_array_equal(rew, rew_nom)  # the reward is of the true state
    seen = np.concatenate([obs[:1], next_obs])  # o_0 .. o_T
    want = np.asarray(xs) + np.where(np.arange(T + 1)[:, None] == t0, np.asarray(m), 0.0)
    np.testing.assert_allclose(seen, want, atol=ATOL)


def noise_samples(channel, std, n_ep=64, key=0):
    """The noise each episode of a batch added on ``channel``, [n_ep, T, dims]."""
    base = wall()
    task = disturbed(base, Disturbance("noise", channel, std))
    acts = jnp.zeros((T, 1)) if channel == "action" else actions(jax.random.PRNGKey(4))
    keys = jax.random.split(jax.random.PRNGKey(key), n_ep)
    xs, obs, next_obs, _ = jax.jit(jax.vmap(lambda k: run(task, k, acts)))(keys)
    if channel == "dynamics":
        return np.stack([dynamics_residual(base, x, acts) for x in xs])
    if channel == "observation":
        return np.asarray(next_obs - xs[:, 1:])
    # action: the applied action from the velocity change, (v' - v) / (dt * max accel)
    return np.asarray(xs[:, 1:, 1:] - xs[:, :-1, 1:]) / base.spec.dt


@pytest.mark.parametrize("channel", ["dynamics", "action", "observation"])
def test_white_noise_has_its_std_is_white_and_reproducible(channel):
    std = 0.1
    w = noise_samples(channel, std)
    n = w.size
    # five standard errors: the mean's is std / sqrt(n), the sample std's std / sqrt(2 n)
    # (Gaussian samples); round-off (1e-6 / dt at most for the action) is far below both
    assert abs(w.mean()) < 5 * std / np.sqrt(n)
    assert abs(w.std() - std) < 5 * std / np.sqrt(2 * n)
    # white: the lag-1 correlation over time within 5 / sqrt(n) of zero
    a, b = w[:, :-1].ravel(), w[:, 1:].ravel()
    assert abs(np.corrcoef(a, b)[0, 1]) < 5 / np.sqrt(a.size)
    np.testing.assert_array_equal(w, noise_samples(channel, std))  # the same keys, the same
    assert not np.allclose(w, noise_samples(channel, std, key=1))  # other keys, other noise


def test_noise_from_t0_on_and_only_on_its_dims():
    base = wall()
    task = disturbed(base, Disturbance("noise", "dynamics", 0.1, 10, dims=(0,)))
    acts = actions(jax.random.PRNGKey(5))
    xs, *_ = run_jit(task, jax.random.PRNGKey(0), acts)
    res = dynamics_residual(base, xs, acts)
    np.testing.assert_allclose(res[:10], 0.0, atol=ATOL)
    np.testing.assert_allclose(res[:, 1], 0.0, atol=ATOL)
    assert np.all(np.abs(res[10:, 0]) > 0)


def test_jit_and_vmap_over_traced_magnitudes():
    base = wall()
    mags = jnp.linspace(-0.3, 0.3, 5)
    acts = actions(jax.random.PRNGKey(6))

    @jax.jit
    def batch(m):
        task = disturbed(base, Disturbance("step", "dynamics", m, 2, dims=(1,)))
        return run(task, jax.random.PRNGKey(0), acts)[0]

    xs = jax.vmap(batch)(mags)
    for m, x in zip(np.asarray(mags), xs, strict=True):
        res = dynamics_residual(base, x, acts)
        np.testing.assert_allclose(res[2:, 1], m, atol=ATOL)
        np.testing.assert_allclose(res[:2, 1], 0.0, atol=ATOL)


def test_the_undisturbed_path_is_the_task_itself():
    base = wall()
    assert disturbed(base) is base and disturbed(base, Disturbance()) is base
    assert disturbed(base, None, Disturbance("none", "action", 1.0)) is base
    task = disturbed(base, Disturbance("noise", "dynamics", 0.1))
    # the controller's model of the task stays the nominal one
    assert task.dynamics is base.dynamics and task.observe is base.observe
    assert task.reward is base.reward and task.barrier is base.barrier
    assert task.constraints is base.constraints and task.spec == base.spec
    # tasks.make without a disturbance builds the same task, bitwise
    acts = actions(jax.random.PRNGKey(7))
    a = run_jit(tasks.make("wall", episode_len=T), jax.random.PRNGKey(0), acts)
    b = run_jit(tasks.make("wall", episode_len=T, disturbance=None), jax.random.PRNGKey(0), acts)
    for u, v in zip(a, b, strict=True):
        np.testing.assert_array_equal(u, v)
    # a zero disturbance adds nothing to the states
    zero = disturbed(base, Disturbance("step", "dynamics", 0.0))
    np.testing.assert_array_equal(run_jit(zero, jax.random.PRNGKey(0), acts)[0],
                                  run_jit(base, jax.random.PRNGKey(0), acts)[0])  # fmt: skip


def test_the_tasks_own_observation_noise_is_kept_under_a_dynamics_disturbance():
    base = wall(obs_noise=0.05)
    task = disturbed(base, Disturbance("step", "dynamics", 0.2, 0))
    acts = actions(jax.random.PRNGKey(8))
    xs, _, next_obs, _ = run_jit(task, jax.random.PRNGKey(0), acts)
    xs_n, _, next_obs_n, _ = run_jit(base, jax.random.PRNGKey(0), acts)
    np.testing.assert_allclose(next_obs - xs[1:], next_obs_n - xs_n[1:], atol=ATOL)
    assert np.std(np.asarray(next_obs - xs[1:])) > 0.01


def test_make_option_text_form_and_termination_of_the_disturbed_state():
    task = tasks.make("cartpole-track-terminal", episode_len=T,
                      disturbance=["impulse:dynamics:2.0:3:0", Disturbance()])  # fmt: skip
    s, _ = task.reset(jax.random.PRNGKey(0))
    dones = []
    for _ in range(5):
        s, _, _, d = task.step(s, jnp.zeros(1))
        dones.append(bool(d))
    assert dones == [False, False, False, True, True]  # pushed 2 m off the 0.6 m track
    assert parse_disturbance("noise:action:0.1") == Disturbance("noise", "action", 0.1, 0, None)
    d = parse_disturbance("step:dynamics:0.01:20:1,3")
    assert d == Disturbance("step", "dynamics", 0.01, 20, (1, 3))


@pytest.mark.parametrize(
    ("dist", "match"),
    [
        (Disturbance("kick"), "kind"),
        (Disturbance("step", "state", 1.0), "channel"),
        (Disturbance("step", "dynamics", 1.0, 0, (2,)), "out of range"),
    ],
)
def test_bad_disturbances_are_refused(dist, match):
    with pytest.raises(ValueError, match=match):
        task = disturbed(wall(), dist)
        task.step(task.reset(jax.random.PRNGKey(0))[0], jnp.zeros(1))
    with pytest.raises(ValueError, match="expected"):
        parse_disturbance("step:dynamics")
