"""Models fit what they should be able to fit, and each option buys what it promises."""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbrax import tasks
from mbrax.data import buffer_add, buffer_init
from mbrax.models import FitConfig, ModelConfig, ensemble_predict, fit, make_model, member
from mbrax.models.fit import _fitter
from mbrax.types import Transition


def transitions_from(x, a, x_next, reward=None, terminated=None, episode=None):
    n = x.shape[0]
    return Transition(
        obs=x,
        action=a,
        reward=jnp.zeros((n,)) if reward is None else reward,
        next_obs=x_next,
        terminated=jnp.zeros((n,), bool) if terminated is None else terminated,
        truncated=jnp.zeros((n,), bool),
        episode=jnp.zeros((n,), jnp.int32) if episode is None else episode,
    )


@functools.cache
def random_buffer(name: str, episodes: int, seed: int, obs_noise: float = 0.0):
    """Episodes of a built-in task under smoothed random actions (AR(1)-filtered uniform)."""
    task = tasks.make(name, obs_noise=obs_noise)
    buf = buffer_init(episodes * 200, task.spec.obs_dim, task.spec.act_dim)

    @jax.jit
    def run(key, ep):
        k0, k1 = jax.random.split(key)
        s, o = task.reset(k0)
        white = jax.random.uniform(k1, (200, 1), minval=-1, maxval=1)
        acts = jax.lax.scan(lambda a, u: (0.6 * a + 0.4 * u,) * 2, jnp.zeros(1), white)[1]

        def body(c, a):
            s, o = c
            s2, o2, r, d = task.step(s, a)
            trunc = s2.t >= 200
            return (s2, o2), Transition(o, a, r, o2, d, trunc, ep)

        return jax.lax.scan(body, (s, o), acts)[1]

    for ep in range(episodes):
        buf = buffer_add(buf, run(jax.random.PRNGKey(seed * 100 + ep), jnp.int32(ep)))
    return buf


def cartpole_random_buffer(episodes: int = 8, seed: int = 0):
    return random_buffer("cartpole-swingup", episodes, seed)


def test_ensemble_is_one_pytree_with_member_axis():
    model = make_model(ModelConfig(members=4, hidden=(8, 8)), 3, 2)
    params = model.init(jax.random.PRNGKey(0))
    assert all(x.shape[0] == 4 for x in jax.tree.leaves(params))
    # jitted: one compilation each instead of one per eager primitive
    mean, var = jax.jit(lambda p, o, a: ensemble_predict(model, p, o, a))(
        params, jnp.ones(3), jnp.ones(2)
    )
    assert mean.shape == (4, 3) and var.shape == (4, 3)
    assert np.all(np.asarray(var) > 0)
    # members differ (independent initialisation)
    assert not np.allclose(mean[0], mean[1])
    # a key samples around the mean
    sample = jax.jit(lambda p, o, a, k: model.predict(member(p, 0), o, a, key=k).mean)
    s = sample(params, jnp.ones(3), jnp.ones(2), jax.random.PRNGKey(1))
    assert not np.allclose(s, mean[0])


def test_gaussian_variance_is_the_soft_bounded_log_variance():
    """``var`` (what sampling reads) is ``out_std**2 exp(logvar_norm)`` (what the losses
    read): PETS's soft bounds in closed form, from far below to far above them."""
    model = make_model(ModelConfig(kind="gaussian", members=2, hidden=(8,)), 3, 1)
    p = member(model.init(jax.random.PRNGKey(0)), 0)
    p = p.replace(max_logvar=jnp.array([0.5, -1.0, 2.0]), min_logvar=jnp.array([-10.0, -6.0, -3.0]),
                  out_norm=p.out_norm._replace(std=jnp.array([0.5, 1.0, 3.0])))  # fmt: skip

    @jax.jit
    def both(r):  # the raw log-variance output set to r: last layer's weights 0, bias r
        last = p.net.layers[-1]
        bias = jnp.concatenate([jnp.zeros(3), jnp.full(3, r)])
        q = eqx.tree_at(lambda q: (q.net.layers[-1].weight, q.net.layers[-1].bias), p,
                        (jnp.zeros_like(last.weight), bias))  # fmt: skip
        out = model.forward(q, jnp.zeros(3), jnp.zeros(1))
        return out.var, q.out_norm.std**2 * jnp.exp(out.logvar_norm)

    var, ref = jax.vmap(both)(jnp.linspace(-30.0, 30.0, 121))
    # float32: a few ulp of relative error from the exp and the logistic
    np.testing.assert_allclose(var, ref, rtol=1e-5)
    scaled = np.asarray(var / p.out_norm.std**2)
    assert np.all(scaled >= np.exp(p.min_logvar) * (1 - 1e-6))  # the bounds hold
    assert np.all(scaled <= (np.exp(p.max_logvar) + np.exp(p.min_logvar)) * (1 + 1e-6))


def test_deterministic_mlp_fits_a_smooth_map():
    key = jax.random.PRNGKey(0)
    x = jax.random.uniform(key, (1500, 2), minval=-2, maxval=2)
    a = jax.random.uniform(jax.random.PRNGKey(1), (1500, 1), minval=-1, maxval=1)
    delta = jnp.stack([0.5 * jnp.sin(x[:, 1]) + 0.3 * a[:, 0], 0.2 * x[:, 0] * a[:, 0]], axis=1)
    buf = buffer_add(buffer_init(1500, 2, 1), transitions_from(x, a, x + delta))
    model = make_model(ModelConfig(kind="deterministic", members=2, hidden=(64, 64)), 2, 1)
    cfg = FitConfig(max_epochs=150, patience=20, batch_size=128, weight_decay=0.0)
    params, res = fit(model, model.init(key), buf, jax.random.PRNGKey(2), cfg)
    xt = jax.random.uniform(jax.random.PRNGKey(3), (500, 2), minval=-1.8, maxval=1.8)
    at = jax.random.uniform(jax.random.PRNGKey(4), (500, 1), minval=-1, maxval=1)
    true = jnp.stack([0.5 * jnp.sin(xt[:, 1]) + 0.3 * at[:, 0], 0.2 * xt[:, 0] * at[:, 0]], 1)
    pred = jax.jit(jax.vmap(lambda o, u: model.predict(member(params, 0), o, u)[0]))(xt, at) - xt
    rmse = float(jnp.sqrt(jnp.mean((pred - true) ** 2)))
    assert rmse < 0.02, rmse  # the targets have std ~0.3
    # the fixed variance of a deterministic model is its own holdout MSE (in data units)
    var = model.predict(member(params, 0), xt[0], at[0]).var
    assert np.all(np.asarray(var) < 1e-2)
    assert res.elite_mse < 0.01


def test_gaussian_variance_is_calibrated_on_known_heteroskedastic_noise():
    n = 4000
    x = jax.random.uniform(jax.random.PRNGKey(0), (n, 1), minval=-1, maxval=1)
    a = jnp.zeros((n, 1))
    sigma = 0.05 + 0.2 * (x[:, 0] + 1.0) / 2.0  # noise std grows from 0.05 to 0.25 with x
    noise = sigma * jax.random.normal(jax.random.PRNGKey(1), (n,))
    x_next = x + (0.3 * x[:, 0] + noise)[:, None]
    buf = buffer_add(buffer_init(n, 1, 1), transitions_from(x, a, x_next))
    model = make_model(ModelConfig(kind="gaussian", members=3, hidden=(32, 32)), 1, 1)
    cfg = FitConfig(max_epochs=120, patience=15, batch_size=256, weight_decay=0.0)
    params, _ = fit(model, model.init(jax.random.PRNGKey(2)), buf, jax.random.PRNGKey(3), cfg)
    xs = jnp.array([[-0.8], [0.0], [0.8]])
    true_std = 0.05 + 0.2 * (xs[:, 0] + 1.0) / 2.0
    _, var = jax.jit(jax.vmap(lambda o: ensemble_predict(model, params, o, jnp.zeros(1))))(xs)
    pred_std = np.sqrt(np.asarray(var).mean(axis=1))[:, 0]
    np.testing.assert_allclose(pred_std, true_std, rtol=0.25)
    assert pred_std[2] > 2.0 * pred_std[0]  # it learned that noise grows with x


def test_fit_keeps_best_holdout_params_and_compiles_once():
    # the data and model of the non-finite fit below (their prepare and score compile once)
    buf = cartpole_random_buffer(2, seed=4)
    config = ModelConfig(kind="gaussian", members=2, hidden=(16,))
    model = make_model(config, 5, 1)
    cfg = FitConfig(max_epochs=15, patience=3)
    params, res = fit(model, model.init(jax.random.PRNGKey(0)), buf, jax.random.PRNGKey(1), cfg)
    assert res.epochs >= 1 and np.all(np.isfinite(res.holdout_mse))
    assert len(res.elites) == 2 and res.holdout_mse[res.elites[0]] == res.holdout_mse.min()
    # the reported holdout error is the one of the params returned
    _, _, prepare, epoch, score, _ = _fitter(config, 5, 1, cfg)
    _, data = prepare(params, buf, jax.random.split(jax.random.PRNGKey(1))[0])
    np.testing.assert_allclose(np.asarray(score(params, data)[0]), res.holdout_mse, rtol=1e-4)
    # a second fit on more data reuses the compiled epoch
    n_compiled = epoch._cache_size()
    bigger = buffer_add(buf, jax.tree.map(lambda x: x[:200], buf.data))
    fit(model, params, bigger, jax.random.PRNGKey(2), cfg)
    assert epoch._cache_size() == n_compiled


def k_step_error(model, params, buf, k: int) -> float:
    """Mean squared error (normalised by the state std) of k-step open-loop predictions."""
    from mbrax.data import sample_sequences

    seq = sample_sequences(buf, jax.random.PRNGKey(7), 300, k)
    std = jnp.std(buf.data.obs[: int(buf.size)], axis=0)

    def rollout(obs, acts):
        def step(o, a):
            o2 = jnp.mean(ensemble_predict(model, params, o, a)[0], axis=0)
            return o2, o2

        return jax.lax.scan(step, obs, acts)[1]

    pred = jax.jit(jax.vmap(rollout))(seq.obs[:, 0], seq.action)
    return float(jnp.mean(((pred[:, -1] - seq.next_obs[:, -1]) / std) ** 2))


def test_multistep_loss_lowers_the_ten_step_error():
    # Noisy observations: the one-step loss fits noisy inputs to noisy targets, and its errors
    # compound over a rollout; the multi-step loss scores the rollout itself.
    train = random_buffer("cartpole-swingup", 6, 0, obs_noise=0.03)
    held = cartpole_random_buffer(3, seed=1)  # scored against noise-free trajectories
    config = ModelConfig(kind="deterministic", members=1, hidden=(32, 32))
    model = make_model(config, 5, 1)
    errors = {}
    for horizon in (1, 10):
        cfg = FitConfig(max_epochs=100, patience=100, horizon=horizon, batch_size=64)
        params, _ = fit(model, model.init(jax.random.PRNGKey(0)), train, jax.random.PRNGKey(1),
                        cfg)  # fmt: skip
        errors[horizon] = k_step_error(model, params, held, 10)
    # measured: 0.056 (one-step loss) against 0.031 (ten-step loss)
    assert errors[10] < 0.8 * errors[1], errors


def pendulum_random_states(n: int, seed: int):
    """Pendulum transitions from uniformly random states, covering every reward value."""
    task = tasks.make("pendulum-swingup")
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(seed), 3)
    x = jnp.stack([jax.random.uniform(k1, (n,), minval=-jnp.pi, maxval=jnp.pi),
                   jax.random.uniform(k2, (n,), minval=-6.0, maxval=6.0)], axis=1)  # fmt: skip
    a = jax.random.uniform(k3, (n, 1), minval=-1.0, maxval=1.0)
    x2 = jax.jit(jax.vmap(task.dynamics))(x, a)
    obs, obs2 = jax.jit(jax.vmap(task.observe))(x), jax.vmap(task.observe)(x2)
    reward = jax.jit(jax.vmap(task.reward))(obs, a, obs2)
    return obs, a, obs2, reward


def test_learned_reward_head_matches_the_true_reward():
    obs, a, obs2, reward = pendulum_random_states(3000, 0)
    data = transitions_from(obs, a, obs2, reward=reward, episode=jnp.arange(3000))
    buf = buffer_add(buffer_init(3000, 3, 1), data)
    config = ModelConfig(kind="gaussian", members=2, hidden=(64, 64), learn_reward=True)
    model = make_model(config, 3, 1)
    cfg = FitConfig(max_epochs=150, patience=30, learning_rate=3e-3)
    params, _ = fit(model, model.init(jax.random.PRNGKey(0)), buf, jax.random.PRNGKey(1), cfg)
    obs, a, _, reward = pendulum_random_states(1000, 1)
    pred = jax.jit(jax.vmap(lambda o, u: model.forward(member(params, 0), o, u).reward))(obs, a)
    mae = float(jnp.mean(jnp.abs(pred - reward)))
    baseline = float(jnp.mean(jnp.abs(reward - reward.mean())))
    # stated tolerance: a mean absolute error below 0.02 (rewards span [-0.01, 1]) and below a
    # tenth of the error of always predicting the mean reward
    assert mae < 0.02 and mae < 0.1 * baseline, (mae, baseline)


def test_learned_termination_head_classifies_terminations():
    n = 3000
    x = jax.random.uniform(jax.random.PRNGKey(0), (n, 1), minval=-1, maxval=1)
    a = jax.random.uniform(jax.random.PRNGKey(1), (n, 1), minval=-0.2, maxval=0.2)
    x_next = x + a + 0.05 * jax.random.normal(jax.random.PRNGKey(9), x.shape)
    term = jnp.abs(x_next[:, 0]) > 0.8
    buf = buffer_add(buffer_init(n, 1, 1), transitions_from(x, a, x_next, terminated=term,
                                                            episode=jnp.arange(n)))  # fmt: skip
    config = ModelConfig(kind="gaussian", members=2, hidden=(32, 32), learn_termination=True)
    model = make_model(config, 1, 1)
    cfg = FitConfig(max_epochs=150, patience=30, learning_rate=3e-3)
    params, _ = fit(model, model.init(jax.random.PRNGKey(2)), buf, jax.random.PRNGKey(3), cfg)
    logits = jax.jit(jax.vmap(lambda o, u: model.forward(member(params, 0), o, u).term_logit))(x, a)
    accuracy = float(jnp.mean((logits > 0) == term))
    # the noise makes terminations near |x'| = 0.8 a coin flip; 21% of the data terminate
    assert accuracy > 0.93, accuracy


def test_bad_configs_raise():
    with pytest.raises(ValueError, match="members"):
        ModelConfig(members=0)
    with pytest.raises(ValueError, match="kind"):
        ModelConfig(kind="bayesian")
    with pytest.raises(ValueError, match="horizon"):
        FitConfig(horizon=0)
    model = make_model(ModelConfig(members=1, hidden=(4,)), 2, 1)
    with pytest.raises(ValueError, match="empty"):
        fit(model, model.init(jax.random.PRNGKey(0)), buffer_init(4, 2, 1), jax.random.PRNGKey(0))


def test_a_fit_that_turns_non_finite_is_rolled_back_and_reported():
    buf = cartpole_random_buffer(2, seed=4)
    model = make_model(ModelConfig(kind="gaussian", members=2, hidden=(16,)), 5, 1)
    params0 = model.init(jax.random.PRNGKey(0))
    # an absurd learning rate blows the weights up within an epoch or two
    cfg = FitConfig(max_epochs=20, patience=20, learning_rate=1e12)
    params, res = fit(model, params0, buf, jax.random.PRNGKey(1), cfg)
    assert res.diverged
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(params))
    assert np.all(np.isfinite(res.holdout_mse))
    mean, var = model.predict(member(params, 0), jnp.zeros(5), jnp.zeros(1))[:2]
    assert np.all(np.isfinite(np.asarray(mean))) and np.all(np.isfinite(np.asarray(var)))
