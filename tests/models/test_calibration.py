"""Post-hoc recalibration: what it fits on known distributions, that the model's draws follow the
recalibrated distribution, and that PETS fits it on the episode its previous model planned."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbrax import tasks
from mbrax.algos.pets import PETS, PETSConfig, PlannerConfig
from mbrax.data.buffer import buffer_init, episode_transitions
from mbrax.models import FitConfig, ModelConfig
from mbrax.models import calibration as cal_mod
from mbrax.models.base import prediction
from mbrax.models.ensemble import fit_recalibration
from mbrax.runs.diagnose import calibration, calibration_of_pit
from mbrax.runs.rundir import load_model, save_model

T = 4000
# the ECE of a calibrated forecaster on T points is a mean of |binomial frequency - level|
# over the levels: about sqrt(l (1 - l) / T) each, at most 0.5 / sqrt(T) ~ 0.008 for T = 4000;
# five times that is a bound a calibrated forecaster misses with negligible probability
CALIBRATED = 5 * 0.5 / np.sqrt(T)


def _targets(rng, n):
    """Three dimensions a unit Gaussian forecast gets wrong in three ways: too wide, too wide
    and heavy-tailed, skewed."""
    return np.stack([0.2 * rng.standard_normal(n), 0.2 * rng.standard_t(3, n),
                     0.3 * (rng.exponential(1.0, n) - 1.0)], axis=1)  # fmt: skip


def test_recalibration_fitted_on_one_sample_calibrates_a_fresh_one():
    rng = np.random.default_rng(0)
    mean, std = np.zeros((T, 3)), np.ones((T, 3))
    fit_y, test_y = _targets(rng, T), _targets(rng, T)
    _, before = calibration(mean, std, test_y)
    assert np.all(before > 0.25)  # far too wide: every interval covers too much
    temp = cal_mod.fit_calibration(mean, std, fit_y, "temperature")
    # the maximum-likelihood variance scale is the mean squared z: the data's variance here
    assert np.allclose(temp.scale, np.mean(fit_y**2, axis=0), rtol=1e-5)
    _, after_t = calibration_of_pit(cal_mod.recalibrated_pit(temp, mean, std, test_y))
    assert after_t[0] < CALIBRATED  # a Gaussian needs only its scale
    iso = cal_mod.fit_calibration(mean, std, fit_y, "isotonic")
    _, after = calibration_of_pit(cal_mod.recalibrated_pit(iso, mean, std, test_y))
    assert np.all(after < CALIBRATED), after
    assert after[1] < after_t[1] and after[2] < after_t[2]  # the shapes a scale cannot fix
    assert np.all(np.diff(np.asarray(iso.cdf), axis=1) > 0)  # strictly increasing: invertible


def test_draws_through_the_recalibrated_member_follow_the_recalibrated_distribution():
    rng = np.random.default_rng(1)
    mean, std = np.zeros((T, 3)), np.ones((T, 3))
    iso = cal_mod.fit_calibration(mean, std, _targets(rng, T), "isotonic")
    pred = prediction(jnp.zeros(3), jnp.ones(3))
    keys = jax.random.split(jax.random.PRNGKey(0), T)
    draws = np.asarray(jax.vmap(lambda k: cal_mod.apply(iso, pred, k).mean)(keys))
    _, ece = calibration_of_pit(cal_mod.recalibrated_pit(iso, mean, std, draws))
    assert np.all(ece < CALIBRATED), ece
    # without a key the member reports that distribution's mean and variance
    nokey = cal_mod.apply(iso, pred, None)
    se = draws.std(0) / np.sqrt(T)
    assert np.all(np.abs(np.asarray(nokey.mean) - draws.mean(0)) < 5 * se)
    assert np.allclose(np.sqrt(np.asarray(nokey.var)), draws.std(0), rtol=0.1)


def test_the_identity_recalibration_leaves_draws_as_they_were():
    pred = prediction(jnp.asarray([1.0, -2.0]), jnp.asarray([0.25, 4.0]))
    ident = cal_mod.identity(2)
    for k in jax.random.split(jax.random.PRNGKey(2), 8):
        plain = pred.mean + jnp.sqrt(pred.var) * jax.random.normal(k, (2,))
        # Phi^-1(Phi(eps)) in float32: exact to a few ulps of Phi near the centre
        np.testing.assert_allclose(cal_mod.apply(ident, pred, k).mean, plain, atol=1e-4)
    np.testing.assert_allclose(cal_mod.apply(ident, pred, None).var, pred.var, rtol=1e-5)


def test_fit_calibration_refuses_what_it_cannot_fit():
    with pytest.raises(ValueError, match="unknown recalibration"):
        cal_mod.fit_calibration(np.zeros((4, 1)), np.ones((4, 1)), np.zeros((4, 1)), "beta")
    with pytest.raises(ValueError, match="at least 2 finite"):
        cal_mod.fit_calibration(np.zeros((2, 1)), np.ones((2, 1)), np.full((2, 1), np.nan))
    with pytest.raises(ValueError, match="unknown recalibration"):
        ModelConfig(recalibrate="beta")


CFG = PETSConfig(
    episodes=3,
    seed_episodes=1,
    particles=2,
    planner=PlannerConfig(name="cem", horizon=6, population=24, elites=4, iterations=2),
    ensemble=ModelConfig(members=2, hidden=(16, 16), recalibrate="isotonic"),
    fitting=FitConfig(max_epochs=3, patience=2),
)


def test_pets_recalibrates_each_fit_on_the_last_episode_and_keeps_it_after_a_short_one(tmp_path):
    pets = PETS(tasks.make("pendulum-swingup"), CFG, seed=0)
    pets.run_episode()  # random
    pets.run_episode()  # fitted on episode 0, recalibrated on it, planned episode 1
    first = pets.params.cal
    pets.run_episode()  # refit on episodes 0-1, recalibrated on episode 1
    got = pets.params.cal
    expected = fit_recalibration(pets.model, pets.params, pets.elites,
                                 episode_transitions(pets.buffer, 1))  # fmt: skip
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(expected), strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.allclose(got.scale, 1.0) and not np.allclose(got.scale, first.scale)
    # stored with the model
    save_model(tmp_path, pets.model, pets.params, np.asarray(pets.elites))
    model, params, _ = load_model(tmp_path)
    assert model.config.recalibrate == "isotonic"
    for a, b in zip(jax.tree.leaves(params.cal), jax.tree.leaves(got), strict=True):
        np.testing.assert_array_equal(a, b)
    # and used: the member's variance is the raw one times the scale and the spread squared
    p0 = jax.tree.map(lambda x: x[0], params)
    obs, act = jnp.asarray(np.asarray(pets.buffer.data.obs[5])), jnp.zeros(1)
    raw = model.forward(p0, obs, act)
    out = model.predict(p0, obs, act)
    c0 = jax.tree.map(lambda x: x[0], params.cal)
    np.testing.assert_allclose(out.var, raw.var * c0.scale * c0.spread**2, rtol=1e-5)
    # an episode too short to recalibrate on keeps the recalibration the model had (the same run,
    # its last episode cut below MIN_RECALIBRATION transitions)
    from mbrax.algos.pets import MIN_RECALIBRATION

    short = jax.tree.map(lambda x: np.asarray(x)[: MIN_RECALIBRATION - 1],
                         episode_transitions(pets.buffer, 2))  # fmt: skip
    pets.buffer = buffer_init(pets.buffer.capacity, 3, 1)
    pets.add(short._replace(episode=np.full(MIN_RECALIBRATION - 1, 2, np.int32)))
    kept = pets._recalibrated(pets.params, pets.elites)
    for a, b in zip(jax.tree.leaves(kept.cal), jax.tree.leaves(got), strict=True):
        np.testing.assert_array_equal(a, b)


def test_a_model_without_recalibration_is_unchanged_by_the_option():
    base = dataclasses.replace(CFG.ensemble, recalibrate="none")
    pets = PETS(tasks.make("pendulum-swingup"), dataclasses.replace(CFG, ensemble=base), seed=0)
    assert pets.params.cal is None


def test_the_safety_margin_of_a_recalibrated_ensemble_shrinks_with_its_scale():
    from mbrax.models.ensemble import make_model, with_calibration
    from mbrax.safety.learned import ensemble_cbf_filter

    raw_model = make_model(dataclasses.replace(CFG.ensemble, recalibrate="none", members=3), 3, 1)
    params = raw_model.init(jax.random.PRNGKey(3))
    cdf = jnp.asarray(np.tile(cal_mod.knots(), (3, 1)))
    quarter = cal_mod.Calibration(jnp.full((3,), 0.25), cdf, jnp.zeros(3), jnp.ones(3))
    cal_model, cal_params = with_calibration(raw_model, params, cal_mod.member_axis(quarter, 3),
                                             "temperature")  # fmt: skip
    obs, u = jnp.asarray([0.3, -0.2, 0.5]), jnp.asarray([0.1])
    barrier = lambda o: jnp.stack([o[0] + 10.0, 2.0 * o[2] - o[1] + 10.0])  # linear, far away
    margins = []
    for m, p in ((raw_model, params), (cal_model, cal_params)):
        flt = ensemble_cbf_filter(m, p, barrier=barrier, low=-1.0, high=1.0, kappa=2.0, sqp_steps=1)
        margins.append(np.asarray(jax.jit(flt.filter)(flt.init(), obs, u)[2].margin))
    assert np.all(margins[0] > 0)
    np.testing.assert_allclose(margins[1], 0.5 * margins[0], rtol=1e-3)  # sqrt(0.25)


def test_recalibration_and_dropout_are_refused_for_models_other_than_the_ensemble():
    for ens in (ModelConfig(recalibrate="isotonic"), ModelConfig(dropout=0.1)):
        with pytest.raises(ValueError, match="options of the ensemble"):
            PETSConfig(model="gp", ensemble=ens)
