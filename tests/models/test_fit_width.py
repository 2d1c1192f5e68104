"""A fit's epoch shuffles only the first ``window_width`` window positions: in a buffer far
larger than its data, the epoch is the full-width one exactly, and the width is a power of two
that only grows past its floor."""

import sys

import jax
import jax.numpy as jnp
import numpy as np

from mbrax.data.buffer import buffer_add, buffer_init
from mbrax.models.ensemble import ModelConfig
from mbrax.models.fit import FitConfig, window_width
from mbrax.types import Transition

fit_module = sys.modules["mbrax.models.fit"]  # `mbrax.models.fit` is also the function's name


def test_an_epoch_over_the_first_positions_is_the_full_width_epoch():
    """300 transitions in a buffer of 4096 slots: the epoch over 512 positions (and over 320,
    the training windows and not a whole batch more) gives bit for bit the params, optimiser
    state and loss of the epoch over all 4096."""
    n, cap = 300, 4096
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    act = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    nxt = (0.9 * obs + 0.1 * act).astype(np.float32)
    trs = Transition(obs, act, -np.sum(obs**2, axis=1).astype(np.float32), nxt,
                     np.zeros(n, bool), (np.arange(n) % 50) == 49,
                     (np.arange(n) // 50).astype(np.int32))  # fmt: skip
    buf = buffer_add(buffer_init(cap, 2, 1), jax.tree.map(jnp.asarray, trs))
    cfg = ModelConfig(kind="gaussian", members=2, hidden=(16,))
    fitting = FitConfig(batch_size=64)
    model, opt, prepare, epoch, _, _ = fit_module._fitter(cfg, 2, 1, fitting)
    params, data = prepare(model.init(jax.random.PRNGKey(0)), buf, jax.random.PRNGKey(1))
    n_train = int(data.n_train)
    assert 200 < n_train < 300
    state = opt.init(params)
    key = jax.random.PRNGKey(2)
    full = epoch(params, state, data, key)
    for width in (512, n_train + 20):
        narrow = epoch(params, state, data, key, width)
        for a, b in zip(jax.tree.leaves(full), jax.tree.leaves(narrow), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_the_width_is_the_capacity_up_to_the_floor_then_a_power_of_two():
    assert window_width(100, 4096) == 4096
    assert window_width(100, 1 << 16) == 1 << 16
    assert window_width(100, 3_000_000) == 1 << 16
    assert window_width(70_000, 3_000_000) == 1 << 17
    assert window_width(2_900_000, 3_000_000) == 3_000_000
    assert window_width(5, 3_000_000, floor=8) == 8
