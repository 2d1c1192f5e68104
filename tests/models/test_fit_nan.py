"""Non-finite numbers in a model fit: an epoch that turns NaN is rolled back to the params of
the epochs before it, and non-finite transitions in the buffer are left out and counted."""

import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbrax.data.buffer import buffer_add, buffer_init
from mbrax.data.normalizer import fit_normalizer
from mbrax.models.ensemble import ModelConfig, make_model, member
from mbrax.models.fit import FitConfig, fit
from mbrax.types import Transition

fit_module = sys.modules["mbrax.models.fit"]  # `mbrax.models.fit` is also the function's name

CONFIG = ModelConfig(kind="gaussian", members=2, hidden=(16,))
# no early stop: every epoch up to max_epochs runs unless one turns non-finite
FITTING = FitConfig(max_epochs=3, patience=100, batch_size=64)


def buffer(n: int = 240, seed: int = 0):
    """``n`` transitions of a noisy 2-d linear system, in episodes of 40 steps."""
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    act = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    nxt = (0.9 * obs + 0.1 * act + 0.01 * rng.normal(size=(n, 2))).astype(np.float32)
    rew = -np.sum(obs**2, axis=1).astype(np.float32)
    trs = Transition(obs, act, rew, nxt, np.zeros(n, bool), (np.arange(n) % 40) == 39,
                     (np.arange(n) // 40).astype(np.int32))  # fmt: skip
    return buffer_add(buffer_init(n, 2, 1), jax.tree.map(jnp.asarray, trs))


def finite(tree) -> bool:
    return all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(tree))


def poison_epoch(monkeypatch, at: int, what: str):
    """Make the ``at``-th epoch of the fits that follow turn non-finite: its loss NaN
    (``what="loss"``), or its params NaN with a finite loss (``"params"``: the holdout score
    must catch it)."""
    real = fit_module._fitter
    calls = [0]

    def fitter(*args):
        model, opt, prepare, epoch, score, keep_best = real(*args)

        def bad_epoch(params, opt_state, data, key, width=None):
            calls[0] += 1
            new, new_opt, loss = epoch(params, opt_state, data, key, width)
            if calls[0] == at:
                if what == "loss":
                    loss = jnp.asarray(jnp.nan)
                else:
                    new = jax.tree.map(lambda x: x * jnp.nan, new)
            return new, new_opt, loss

        return model, opt, prepare, bad_epoch, score, keep_best

    monkeypatch.setattr(fit_module, "_fitter", fitter)


@pytest.mark.parametrize("what", ["loss", "params"])
def test_a_nan_epoch_returns_exactly_the_params_of_the_epochs_before_it(monkeypatch, what):
    model = make_model(CONFIG, 2, 1)
    params0 = model.init(jax.random.PRNGKey(0))
    buf, key = buffer(), jax.random.PRNGKey(1)
    # the same fit stopped after three epochs: what the rolled-back fit must return
    want, want_res = fit(model, params0, buf, key, FITTING)
    assert not want_res.diverged and want_res.epochs == 3
    poison_epoch(monkeypatch, at=4, what=what)
    lines = []
    cfg = FitConfig(max_epochs=10, patience=100, batch_size=64)
    got, res = fit(model, params0, buf, key, cfg, warn=lines.append)
    assert res.diverged and res.epochs == 3 and res.dropped == 0
    assert finite(got) and np.all(np.isfinite(res.holdout_mse))
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(res.holdout_mse, want_res.holdout_mse)
    for m in range(CONFIG.members):
        mean, var = model.predict(member(got, m), jnp.ones(2), jnp.ones(1))[:2]
        assert np.all(np.isfinite(np.asarray(mean))) and np.all(np.isfinite(np.asarray(var)))
    assert lines == ["mbrax: warning: the model fit turned non-finite in epoch 4; its params "
                     "were rolled back to the best of the 3 finite epochs before it"]  # fmt: skip


def test_a_nan_in_the_first_epoch_keeps_the_starting_params(monkeypatch):
    model = make_model(CONFIG, 2, 1)
    params0 = model.init(jax.random.PRNGKey(0))
    poison_epoch(monkeypatch, at=1, what="loss")
    lines = []
    got, res = fit(model, params0, buffer(), jax.random.PRNGKey(1), FITTING, warn=lines.append)
    assert res.diverged and res.epochs == 0 and finite(got)
    # the network is the one it started from; only the normalisers were fitted on the data
    for a, b in zip(jax.tree.leaves(got.net), jax.tree.leaves(params0.net), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert len(lines) == 1 and "rolled back to those it started from" in lines[0]


def test_non_finite_transitions_are_left_out_of_the_normalisers_and_the_fit():
    clean = buffer()
    bad = np.zeros(clean.capacity, bool)
    bad[[5, 77, 150]] = True
    d = clean.data
    obs = np.asarray(d.obs).copy()
    obs[5, 0] = np.nan  # a diverging simulator
    nxt = np.asarray(d.next_obs).copy()
    nxt[77, 1] = np.inf
    rew = np.asarray(d.reward).copy()
    rew[150] = np.nan
    dirty = clean._replace(data=d._replace(obs=jnp.asarray(obs), next_obs=jnp.asarray(nxt),
                                           reward=jnp.asarray(rew)))  # fmt: skip
    model = make_model(CONFIG, 2, 1)
    lines = []
    params, res = fit(model, model.init(jax.random.PRNGKey(0)), dirty, jax.random.PRNGKey(1),
                      FITTING, warn=lines.append)  # fmt: skip
    assert res.dropped == 3 and not res.diverged and res.epochs == 3
    assert finite(params) and np.all(np.isfinite(res.holdout_mse))
    assert lines == ["mbrax: warning: 3 of 240 transitions hold a NaN or an infinite number; "
                     "the model fit leaves them out"]  # fmt: skip
    # the normalisers are those of the finite transitions alone
    keep = jnp.asarray(~bad)
    x = jnp.concatenate([d.obs, d.action], axis=1)
    want = fit_normalizer(x, keep)
    np.testing.assert_allclose(np.asarray(params.in_norm.mean[0]), np.asarray(want.mean),
                               rtol=1e-5)  # fmt: skip
    np.testing.assert_allclose(np.asarray(params.in_norm.std[0]), np.asarray(want.std), rtol=1e-5)
    mean, var = model.predict(member(params, 0), jnp.ones(2), jnp.ones(1))[:2]
    assert np.all(np.isfinite(np.asarray(mean))) and np.all(np.isfinite(np.asarray(var)))


def test_a_buffer_of_non_finite_transitions_only_is_refused():
    clean = buffer(80)
    d = clean.data
    dirty = clean._replace(data=d._replace(obs=jnp.full_like(d.obs, jnp.nan)))
    model = make_model(CONFIG, 2, 1)
    with pytest.raises(ValueError, match="all 80 transitions in the buffer hold a NaN"):
        fit(model, model.init(jax.random.PRNGKey(0)), dirty, jax.random.PRNGKey(1), FITTING)


def test_a_fit_without_warn_reports_on_stderr(monkeypatch, capsys):
    model = make_model(CONFIG, 2, 1)
    poison_epoch(monkeypatch, at=2, what="loss")
    fit(model, model.init(jax.random.PRNGKey(0)), buffer(), jax.random.PRNGKey(1), FITTING)
    err = capsys.readouterr().err.splitlines()
    assert err == ["mbrax: warning: the model fit turned non-finite in epoch 2; its params "
                   "were rolled back to those of the finite epoch before it"]  # fmt: skip
