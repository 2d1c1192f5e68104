import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbrax.data import (
    buffer_add,
    buffer_init,
    fit_normalizer,
    load_buffer,
    sample_sequences,
    save_buffer,
    sequence_starts,
    valid_mask,
)
from mbrax.types import Transition


def episode(ep: int, length: int, obs_dim: int = 2, start: float = 0.0) -> Transition:
    """A fake episode whose observation counts the steps, so order is checkable."""
    t = start + jnp.arange(length, dtype=jnp.float32)
    obs = jnp.stack([t] * obs_dim, axis=1)
    trunc = jnp.zeros((length,), bool).at[-1].set(True)
    return Transition(
        obs=obs,
        action=t[:, None],
        reward=t,
        next_obs=obs + 1.0,
        terminated=jnp.zeros((length,), bool),
        truncated=trunc,
        episode=jnp.full((length,), ep, jnp.int32),
    )


def test_add_fills_in_order_and_masks_the_rest():
    buf = buffer_init(10, 2, 1)
    buf = buffer_add(buf, episode(0, 4))
    assert int(buf.size) == 4
    np.testing.assert_array_equal(valid_mask(buf), [True] * 4 + [False] * 6)
    np.testing.assert_array_equal(buf.data.obs[:4, 0], [0, 1, 2, 3])


def test_ring_overwrites_oldest_when_full():
    buf = buffer_init(6, 2, 1)
    buf = buffer_add(buf, episode(0, 4))
    buf = buffer_add(buf, episode(1, 4, start=100.0))
    assert int(buf.size) == 6 and int(buf.ptr) == 2
    # entries 0 and 1 now hold the last two steps of episode 1
    np.testing.assert_array_equal(buf.data.episode, [1, 1, 0, 0, 1, 1])
    np.testing.assert_array_equal(buf.data.obs[:2, 0], [102, 103])


def test_sequence_starts_stay_inside_one_episode():
    buf = buffer_init(20, 2, 1)
    buf = buffer_add(buf, episode(0, 5))
    buf = buffer_add(buf, episode(1, 5, start=50.0))
    starts = np.asarray(sequence_starts(buf, 3))
    # episode 0 at 0..4: starts 0, 1, 2; episode 1 at 5..9: starts 5, 6, 7
    np.testing.assert_array_equal(np.nonzero(starts)[0], [0, 1, 2, 5, 6, 7])
    assert np.asarray(sequence_starts(buf, 1)).sum() == 10


def test_sequence_starts_respect_ring_order_and_terminations():
    buf = buffer_init(6, 2, 1)
    buf = buffer_add(buf, episode(0, 4))
    ep = episode(1, 4, start=100.0)
    ep = ep._replace(terminated=ep.terminated.at[1].set(True))
    buf = buffer_add(buf, ep)
    starts = np.asarray(sequence_starts(buf, 2))
    # episode 1 lives at 4, 5, 0, 1 (in that order); a run may not continue past its
    # termination at index 5; what is left of episode 0 (2, 3) is still a run
    assert starts[4] and not starts[5] and starts[0] and not starts[1]
    assert starts[2] and not starts[3]


def test_sampled_sequences_are_contiguous():
    buf = buffer_init(64, 2, 1)
    for ep in range(4):
        buf = buffer_add(buf, episode(ep, 12, start=100.0 * ep))
    seq = sample_sequences(buf, jax.random.PRNGKey(0), 32, 5)
    assert seq.obs.shape == (32, 5, 2)
    np.testing.assert_allclose(seq.next_obs[:, :-1], seq.obs[:, 1:])
    assert np.all(seq.episode == seq.episode[:, :1])


def test_save_load_roundtrip(tmp_path):
    buf = buffer_add(buffer_init(8, 2, 1), episode(3, 5))
    save_buffer(buf, tmp_path / "b.npz")
    back = load_buffer(tmp_path / "b.npz")
    for a, b in zip(jax.tree.leaves(buf), jax.tree.leaves(back), strict=True):
        np.testing.assert_array_equal(a, b)
    assert not list(tmp_path.glob("*.tmp*"))


def test_normalizer_ignores_masked_rows_and_constant_dims():
    x = jnp.array([[1.0, 5.0], [3.0, 5.0], [100.0, -7.0]])
    norm = fit_normalizer(x, jnp.array([True, True, False]))
    np.testing.assert_allclose(norm.mean, [2.0, 5.0])
    np.testing.assert_allclose(norm.std, [1.0, 1.0])  # constant dim gets std 1


def test_capacity_must_be_positive():
    with pytest.raises(ValueError, match="capacity"):
        buffer_init(0, 2, 1)


def test_grow_keeps_the_transitions_oldest_first():
    from mbrax.data.buffer import buffer_grow

    buf = buffer_init(4, 1, 1)
    for t in range(6):  # a ring of 4 that wrapped: it holds steps 2, 3, 4, 5
        one = Transition(jnp.full((1, 1), t, jnp.float32), jnp.zeros((1, 1)), jnp.zeros(1),
                         jnp.zeros((1, 1)), jnp.zeros(1, bool), jnp.zeros(1, bool),
                         jnp.zeros(1, jnp.int32))  # fmt: skip
        buf = buffer_add(buf, one)
    big = buffer_grow(buf, 7)
    assert big.capacity == 7 and int(big.size) == 4 and int(big.ptr) == 4
    np.testing.assert_array_equal(np.asarray(big.data.obs[:4, 0]), [2, 3, 4, 5])
    assert np.all(np.asarray(big.data.episode[4:]) == -1)  # the rest is empty
    with pytest.raises(ValueError, match="cannot shrink"):
        buffer_grow(buf, 3)
