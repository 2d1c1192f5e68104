"""Sparse GP (greedy subset of data): close to the exact GP at a fraction of the points."""

import jax
import jax.numpy as jnp
import numpy as np

from mbrax.models.gp import fit_gp, gp_predict
from mbrax.models.sparse_gp import fit_sparse_gp, greedy_subset


def test_greedy_subset_spreads_and_skips_duplicates():
    X = np.concatenate([np.zeros((50, 1)), np.linspace(-3, 3, 7)[:, None]])  # 50 copies of 0
    idx = greedy_subset(X, np.zeros((1, 1)), np.zeros(1), 7)
    assert len(set(idx.tolist())) == 7
    chosen = np.sort(X[idx, 0])
    np.testing.assert_allclose(chosen, np.linspace(-3, 3, 7), atol=1e-12)  # one zero at most
    # more points asked for than there are distinct ones: the duplicates fill the rest in a
    # valid order (no division by a pivot of rounding noise, no index taken twice)
    with np.errstate(all="raise"):
        idx = greedy_subset(X, np.zeros((1, 1)), np.zeros(1), 20)
    assert len(set(idx.tolist())) == 20
    assert sorted(X[idx[:7], 0].tolist()) == sorted(np.linspace(-3, 3, 7).tolist())


def test_sparse_gp_predicts_well_from_a_fifth_of_the_data():
    rng = np.random.default_rng(0)
    X = rng.uniform(-3.0, 3.0, (300, 2))
    Y = np.stack([np.sin(X[:, 0]) * np.cos(X[:, 1]), X[:, 1] ** 2 / 4], 1)
    Y = Y + 0.01 * rng.standard_normal(Y.shape)
    with jax.enable_x64(True):
        sparse, idx = fit_sparse_gp(X, Y, 60, iterations=30)
        assert sparse.X.shape == (60, 2) and len(set(idx.tolist())) == 60
        xs = jnp.asarray(rng.uniform(-2.5, 2.5, (200, 2)))
        pred = jax.jit(jax.vmap(gp_predict, in_axes=(None, 0)))
        ms, _ = pred(sparse, xs)
        truth = jnp.stack([jnp.sin(xs[:, 0]) * jnp.cos(xs[:, 1]), xs[:, 1] ** 2 / 4], 1)
        err_sparse = float(jnp.sqrt(jnp.mean((ms - truth) ** 2)))
        # a random subset of the same size is worse than the greedy one
        rand = rng.choice(300, 60, replace=False)
        mr, _ = pred(fit_gp(X[rand], Y[rand], iterations=30), xs)
        err_rand = float(jnp.sqrt(jnp.mean((mr - truth) ** 2)))
    assert err_sparse < 0.03, err_sparse
    assert err_sparse < err_rand, (err_sparse, err_rand)
