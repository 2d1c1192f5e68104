"""The pure-JAX built-in tasks: physics, rewards, resets, noise, and batching."""

import functools
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mbrax.tasks.cartpole as cartpole_mod
from mbrax import tasks
from mbrax.tasks.cartpole import cartpole_energy, cartpole_observe, cartpole_reward
from mbrax.tasks.pendulum import pendulum_observe, pendulum_reward

NAMES = ("cartpole-swingup", "pendulum-swingup")
DOWN = {"cartpole-swingup": [0.0, 0.0, 0.0, 0.0], "pendulum-swingup": [0.0, 0.0]}
THETA = {"cartpole-swingup": 2, "pendulum-swingup": 0}  # index of the angle in the state


def _simulate(task, x0, action, steps):
    def body(x, _):
        x2 = task.dynamics(x, action)
        return x2, x2

    return jnp.concatenate([x0[None], jax.lax.scan(body, x0, None, length=steps)[1]])


def _rollout(task, state, actions):
    def body(s, a):
        s2, o, r, _ = task.step(s, a)
        return s2, (o, r, s2.x)

    return jax.lax.scan(body, state, actions)[1]


@functools.cache
def make(name, **noise):
    """The task, built once per options so its jitted functions below compile once."""
    return tasks.make(name, **noise)


@functools.cache
def jitted(task):
    return SimpleNamespace(
        reset=jax.jit(task.reset),
        step=jax.jit(task.step),
        vreset=jax.jit(jax.vmap(task.reset)),
        vstep=jax.jit(jax.vmap(task.step)),
        dynamics=jax.jit(task.dynamics),
        observe=jax.jit(jax.vmap(task.observe)),
        simulate=jax.jit(functools.partial(_simulate, task), static_argnums=2),
        rollout=jax.jit(functools.partial(_rollout, task)),
    )


def simulate(task, x0, steps=100, action=0.0):
    """States [steps + 1, S] of the noise-free dynamics under a constant action."""
    a = jnp.full((task.spec.act_dim,), action, jnp.float32)
    return np.asarray(jitted(task).simulate(jnp.asarray(x0, jnp.float32), a, steps))


def rollout(task, state, steps=20):
    """Observations, rewards and states of ``steps`` steps under a fixed action sequence."""
    return jitted(task).rollout(state, jnp.sin(jnp.arange(steps, dtype=jnp.float32))[:, None])


def test_cartpole_energy_is_conserved_without_friction_and_force(monkeypatch):
    monkeypatch.setattr(cartpole_mod, "FRICTION", 0.0)  # read when the dynamics are traced
    task = cartpole_mod.cartpole_swingup()
    xs = simulate(task, [0.0, 0.0, 2.0, 0.0])
    energy = np.asarray(jax.vmap(cartpole_energy)(xs))
    assert np.abs(xs[:, 1]).max() > 0.3  # the swinging pole moves the cart
    assert np.ptp(xs[:, 2]) > 3.0  # and swings through the bottom
    assert np.abs(energy - energy[0]).max() / abs(energy[0]) < 1e-3


def test_cartpole_friction_dissipates_energy_while_the_cart_moves():
    task = make("cartpole-swingup")
    xs = simulate(task, [0.0, 0.0, 2.0, 0.0])
    energy = np.asarray(jax.vmap(cartpole_energy)(xs))
    assert np.abs(xs[:, 1]).max() > 0.3
    assert np.diff(energy).max() < 1e-5  # dE/dt = -b v^2 <= 0
    assert energy[-1] < energy[0] - 0.02 * abs(energy[0])


def test_cartpole_reward():
    reward = jax.jit(cartpole_reward)
    length, zero = cartpole_mod.POLE_LENGTH, jnp.zeros(1)
    # observations [p, v, sin th, cos th, omega]
    up, down = jnp.array([0.0, 0.0, 0.0, -1.0, 0.0]), jnp.array([0.0, 0.0, 0.0, 1.0, 0.0])
    np.testing.assert_allclose(reward(down, zero, up), 1.0, rtol=1e-6)  # scores next_obs
    np.testing.assert_allclose(reward(up, zero, down), np.exp(-4.0), rtol=1e-5)
    np.testing.assert_allclose(reward(up, jnp.array([0.5]), up), 1.0 - 0.01 * 0.25, rtol=1e-6)
    # upright but with the cart one pole length away: the tip misses the target by l
    shifted = jnp.array([length, 0.0, 0.0, -1.0, 0.0])
    np.testing.assert_allclose(reward(up, zero, shifted), np.exp(-1.0), rtol=1e-5)
    # the observation the task produces for the upright state scores the same
    upright_obs = cartpole_observe(jnp.array([0.0, 0.0, np.pi, 0.0]))
    np.testing.assert_allclose(reward(down, zero, upright_obs), 1.0, rtol=1e-5)


def test_pendulum_reward():
    reward = jax.jit(pendulum_reward)
    zero = jnp.zeros(1)
    # observations [sin th, cos th, omega]
    up, down = jnp.array([0.0, -1.0, 0.0]), jnp.array([0.0, 1.0, 0.0])
    np.testing.assert_allclose(reward(down, zero, up), 1.0, rtol=1e-6)
    np.testing.assert_allclose(reward(up, zero, down), np.exp(-4.0), rtol=1e-5)
    np.testing.assert_allclose(reward(up, jnp.array([-0.5]), up), 1.0 - 0.01 * 0.25, rtol=1e-6)
    # horizontal: |tip - target|^2 = 2 l^2
    np.testing.assert_allclose(
        reward(up, zero, jnp.array([1.0, 0.0, 0.0])), np.exp(-2.0), rtol=1e-5
    )
    upright_obs = pendulum_observe(jnp.array([np.pi, 0.0]))
    np.testing.assert_allclose(reward(down, zero, upright_obs), 1.0, rtol=1e-5)


@pytest.mark.parametrize("name", NAMES)
def test_reset_near_hanging_at_rest_and_deterministic(name):
    task = make(name)
    f = jitted(task)
    s1, o1 = f.reset(jax.random.PRNGKey(0))
    s1b, o1b = f.reset(jax.random.PRNGKey(0))
    s2, o2 = f.reset(jax.random.PRNGKey(1))
    assert s1.x.shape == (len(DOWN[name]),) and o1.shape == (task.spec.obs_dim,)
    assert int(s1.t) == 0
    assert np.abs(s1.x).max() < 0.15 and np.abs(s2.x).max() < 0.15
    assert np.abs(s1.x).max() > 0.0  # some initial noise
    np.testing.assert_array_equal(s1.x, s1b.x)
    np.testing.assert_array_equal(o1, o1b)
    assert np.abs(s1.x - s2.x).max() > 1e-4
    assert np.abs(o1 - o2).max() > 1e-4


@pytest.mark.parametrize("name", NAMES)
def test_actions_beyond_the_bounds_are_clipped(name):
    f = jitted(make(name))
    state, _ = f.reset(jax.random.PRNGKey(0))
    outs = {a: f.step(state, jnp.array([a])) for a in (5.0, 1.0, 0.5, -5.0, -1.0)}
    for big, bound in ((5.0, 1.0), (-5.0, -1.0)):
        np.testing.assert_array_equal(outs[big][0].x, outs[bound][0].x)
        np.testing.assert_array_equal(outs[big][1], outs[bound][1])
        np.testing.assert_array_equal(outs[big][2], outs[bound][2])  # penalty of the clipped a
    assert np.abs(outs[1.0][0].x - outs[0.5][0].x).max() > 1e-4  # the bound is not zero


def test_a_positive_force_pushes_the_cart_forward():
    task = make("cartpole-swingup")
    plus = simulate(task, DOWN["cartpole-swingup"], action=1.0)[:4]
    minus = simulate(task, DOWN["cartpole-swingup"], action=-1.0)[:4]
    assert np.all(np.diff(plus[:, 1]) > 0.05) and plus[-1, 0] > 0.01
    assert np.all(np.diff(minus[:, 1]) < -0.05) and minus[-1, 0] < -0.01


@pytest.mark.parametrize("name", NAMES)
def test_hanging_is_stable_and_upright_is_unstable(name):
    task, i = make(name), THETA[name]
    x = np.array(DOWN[name])
    x[i] = 0.05
    down = simulate(task, x)
    assert np.abs(down[:, i]).max() < 0.1
    assert np.abs(down[:, i]).max() > 0.01  # it does swing, it is not stuck
    x[i] = np.pi + 0.01
    up = simulate(task, x)
    assert np.abs(up[:, i] - np.pi).max() > 1.0


@pytest.mark.parametrize("name", NAMES)
def test_obs_noise_changes_observations_but_not_rewards(name):
    clean, noisy = make(name), make(name, obs_noise=0.1)
    key = jax.random.PRNGKey(0)
    (s_c, o0_c), (s_n, o0_n) = jitted(clean).reset(key), jitted(noisy).reset(key)
    np.testing.assert_array_equal(s_c.x, s_n.x)  # the true initial state is the same
    assert np.abs(o0_c - o0_n).max() > 1e-3
    obs_c, rew_c, x_c = rollout(clean, s_c)
    obs_n, rew_n, x_n = rollout(noisy, s_n)
    np.testing.assert_allclose(x_n, x_c, atol=1e-6)
    np.testing.assert_allclose(rew_n, rew_c, atol=1e-6)
    err = np.asarray(obs_n - obs_c)
    assert 0.05 < err.std() < 0.2  # about obs_noise


B = 8


@pytest.mark.parametrize("name", NAMES)
def test_process_noise_depends_on_the_key(name):
    clean, noisy = make(name), make(name, process_noise=0.1)
    s1, _ = jitted(noisy).reset(jax.random.PRNGKey(0))
    s2, _ = jitted(noisy).reset(jax.random.PRNGKey(1))
    s2 = s2._replace(x=s1.x)  # same initial state, different noise keys
    assert np.any(np.asarray(s1.key) != np.asarray(s2.key))
    np.testing.assert_array_equal(rollout(clean, s1)[2], rollout(clean, s2)[2])
    x1, x2 = rollout(noisy, s1)[2], rollout(noisy, s2)[2]
    assert np.abs(x1 - x2).max() > 1e-2
    # each step adds noise of std process_noise * sqrt(dt) to the noise-free next state
    prev = np.concatenate([np.asarray(s1.x)[None], np.asarray(x1[:-1])])
    dyn = jitted(clean).dynamics
    residual = np.stack([x1[t] - dyn(prev[t], jnp.sin(jnp.float32(t))[None]) for t in range(20)])
    np.testing.assert_allclose(residual.std(), 0.1 * np.sqrt(clean.spec.dt), rtol=0.3)
    assert np.abs(residual.mean()) < 0.01


@pytest.mark.parametrize("name", NAMES)
def test_noise_off_by_default(name):
    task = make(name)
    f = jitted(task)
    state, obs = f.reset(jax.random.PRNGKey(3))
    np.testing.assert_allclose(obs, f.observe(state.x[None])[0], atol=1e-6)
    obs_seq, _, x_seq = rollout(task, state)
    np.testing.assert_allclose(obs_seq, f.observe(x_seq), atol=1e-6)
    # and the states follow the noise-free dynamics
    x, a = state.x, jnp.sin(jnp.arange(20, dtype=jnp.float32))
    for t in range(3):
        x = f.dynamics(x, a[t : t + 1])
        np.testing.assert_allclose(x_seq[t], x, atol=1e-6)


@pytest.mark.parametrize("name", NAMES)
def test_reset_and_step_vmap_and_jit(name):
    task = make(name)
    f = jitted(task)
    keys = jax.random.split(jax.random.PRNGKey(4), B)
    states, obs = f.vreset(keys)
    assert states.x.shape[0] == B and obs.shape == (B, task.spec.obs_dim)
    actions = jnp.linspace(-1.0, 1.0, B)[:, None]
    nxt, nobs, rew, done = f.vstep(states, actions)
    assert nobs.shape == (B, task.spec.obs_dim) and rew.shape == (B,) and done.shape == (B,)
    for i in (0, 1, B - 1):
        s, o = f.reset(keys[i])
        np.testing.assert_allclose(states.x[i], s.x, atol=1e-6)
        np.testing.assert_allclose(obs[i], o, atol=1e-6)
        s2, o2, r2, d2 = f.step(s, actions[i])
        np.testing.assert_allclose(nxt.x[i], s2.x, atol=1e-5)
        np.testing.assert_array_equal(nxt.key[i], s2.key)
        np.testing.assert_allclose(nobs[i], o2, atol=1e-5)
        np.testing.assert_allclose(rew[i], r2, atol=1e-5)
        assert bool(done[i]) == bool(d2)
        assert int(nxt.t[i]) == 1
    assert np.abs(np.asarray(nxt.x[0] - nxt.x[-1])).max() > 1e-3  # the batch entries differ


def test_make_unknown_task_names_the_builtin_ones():
    with pytest.raises(ValueError, match="nope") as info:
        tasks.make("nope")
    for name in NAMES:
        assert name in str(info.value)


def test_heteroskedastic_noise_grows_with_angular_speed_and_spares_positions():
    import jax
    import jax.numpy as jnp

    from mbrax import tasks

    task = tasks.make("cartpole-swingup", process_noise=0.5, heteroskedastic=True)
    clean = tasks.make("cartpole-swingup")

    def residual_std(omega):
        x = jnp.array([0.0, 0.0, 1.0, omega])

        def one(key):
            state = task.reset(key)[0]._replace(x=x)
            return task.step(state, jnp.zeros(1))[0].x - clean.dynamics(x, jnp.zeros(1))

        return jnp.std(jax.vmap(one)(jax.random.split(jax.random.PRNGKey(0), 2000)), axis=0)

    slow, fast = residual_std(0.5), residual_std(4.0)
    assert float(slow[0]) == 0.0 and float(slow[2]) == 0.0  # no noise on the positions
    ratio = fast[jnp.array([1, 3])] / slow[jnp.array([1, 3])]
    assert jnp.allclose(ratio, 8.0, rtol=0.1), ratio  # proportional to |omega|
