"""iCEM's decaying population and kept elites, observed through what the objective is called with.

The objective records every batch of candidates it is given, with the key and the returns it
computed (a callback at run time, in program order). All iterations of one planning call
evaluate with the same key, so the iterations of a call are the batches sharing its key; any
other evaluation (e.g. of the returned plan, under a key of its own) is set aside.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbrax.planners.icem import icem

H, A = 4, 2
LOW, HIGH = (-1.0, -2.0), (1.0, 0.5)
# the best sequence, inside the bounds: the ranking by return -|a - target|^2 is known
TARGET = np.array([[0.3, -0.5], [-0.2, 0.1], [0.6, -1.2], [0.0, 0.4]], np.float32)


def _recording_objective(calls):
    def record(key, actions, returns):
        calls.append((np.asarray(key).tobytes(), np.asarray(actions), np.asarray(returns)))

    def objective(key, actions):
        returns = -jnp.sum((actions - TARGET) ** 2, axis=(1, 2))
        kd = jax.random.key_data(key) if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key) \
            else key  # fmt: skip
        jax.debug.callback(record, kd, actions, returns, ordered=True)
        return returns, jnp.zeros(actions.shape[0])

    return objective


def _iterations(calls, n_iter):
    """The batches of each planning call: runs of ``n_iter`` consecutive calls with one key."""
    groups, i = [], 0
    while i < len(calls):
        key = calls[i][0]
        run = [c for c in calls[i : i + n_iter] if c[0] == key]
        if len(run) == n_iter:
            groups.append(run)
            i += n_iter
        else:
            i += 1  # an evaluation outside the iterations
    return groups


def _top(batch, n):
    """The ``n`` best candidates of a batch, best first."""
    _, actions, returns = batch
    order = np.argsort(-returns, kind="stable")
    if 0 < n < len(order):  # a tie at the cut would make the choice ambiguous (unless identical)
        a, b = order[n - 1], order[n]
        assert returns[a] != returns[b] or np.array_equal(actions[a], actions[b])
    return actions[order[:n]]


def _shift(seq):
    return np.concatenate([seq[..., 1:, :], seq[..., -1:, :]], axis=-2)


def _run(cfg, calls_per_test=2, momentum=0.1):
    calls = []
    planner = icem(horizon=H, low=LOW, high=HIGH, momentum=momentum, **cfg)
    objective = _recording_objective(calls)
    plan = jax.jit(lambda s, k: planner.plan(s, k, jnp.zeros(3), objective))
    state = planner.init()
    states = [state]
    for t in range(calls_per_test):
        _, state, _ = plan(state, jax.random.PRNGKey(t))
        states.append(state)
    jax.effects_barrier()
    return _iterations(calls, cfg["iterations"]), states


# population 20, 4 elites, decay 1.5, half of the elites kept: sizes
# min(20, max(int(20 / 1.5^i), 8)) = 20, 13, 8 (8.9), 8 (5.9), 8 (3.95)
CFG = dict(population=20, elites=4, iterations=5, decay=1.5, keep_elites=0.5)


@pytest.fixture(scope="module")
def run():
    return _run(CFG, momentum=0.0)


def test_population_sizes_decay_to_twice_the_elites_plus_kept_elites_and_the_mean(run):
    groups, _ = run
    assert len(groups) == 2  # two planning calls, five iterations each
    n, k, it = CFG["population"], CFG["elites"], CFG["iterations"]
    keep = round(CFG["keep_elites"] * k)
    sizes = [min(n, max(int(n / CFG["decay"] ** i), 2 * k)) for i in range(it)]
    assert sizes == [20, 13, 8, 8, 8]  # the documented formula, worked out above
    for batches in groups:
        got = [b[1].shape for b in batches]
        want = [(keep + s + (i == it - 1), H, A) for i, s in enumerate(sizes)]
        assert got == want
        for _, actions, _ in batches:
            assert np.all(actions >= np.array(LOW)) and np.all(actions <= np.array(HIGH))


def test_kept_elites_carry_to_the_next_iteration_and_the_mean_is_a_candidate(run):
    groups, _ = run
    keep = round(CFG["keep_elites"] * CFG["elites"])
    for batches in groups:
        for prev, cur in zip(batches[:-1], batches[1:], strict=True):
            # the first candidates of an iteration are the previous iteration's best, in order
            np.testing.assert_array_equal(cur[1][:keep], _top(prev, keep))
        # with momentum 0 the mean is the mean of the elites of the iteration before; it is the
        # last candidate of the last iteration (float32 mean of four values: a few ulps)
        elite_mean = _top(batches[-2], CFG["elites"]).astype(np.float64).mean(0)
        np.testing.assert_allclose(batches[-1][1][-1], elite_mean, rtol=0, atol=1e-6)


def test_returned_state_keeps_the_best_of_the_last_iteration_shifted(run):
    groups, states = run
    keep = round(CFG["keep_elites"] * CFG["elites"])
    for batches, state in zip(groups, states[1:], strict=True):
        top = _top(batches[-1], keep)
        np.testing.assert_array_equal(np.asarray(state.elites), _shift(top))
        # they are the closest to the target of the last iteration's candidates, by distances
        # recomputed in float64 (the planner ranked float32 sums of H * A = 8 terms: a relative
        # rounding of at most 8 float32 eps)
        d = np.sum((batches[-1][1].astype(np.float64) - TARGET) ** 2, axis=(1, 2))
        d_kept = np.sum((top.astype(np.float64) - TARGET) ** 2, axis=(1, 2))
        tol = 8 * np.finfo(np.float32).eps * d.max()
        assert np.max(d_kept) <= np.sort(d)[keep - 1] + tol, (d_kept, np.sort(d))


def test_kept_elites_are_evaluated_first_in_the_next_call(run):
    groups, states = run
    keep = round(CFG["keep_elites"] * CFG["elites"])
    # the first call starts from init()'s elites (copies of the midpoint); the second call's
    # first iteration evaluates the first call's kept elites, shifted
    mid = (np.array(LOW) + np.array(HIGH)) / 2
    np.testing.assert_array_equal(groups[0][0][1][:keep], np.broadcast_to(mid, (keep, H, A)))
    np.testing.assert_array_equal(groups[1][0][1][:keep], np.asarray(states[1].elites))
    np.testing.assert_array_equal(groups[1][0][1][:keep], _shift(_top(groups[0][-1], keep)))


def test_no_kept_elites():
    cfg = dict(population=10, elites=3, iterations=3, decay=2.0, keep_elites=0.1)  # round(0.3)
    groups, states = _run(cfg, calls_per_test=1)
    sizes = [10, 6, 6]  # min(10, max(int(10 / 2^i), 6))
    assert [b[1].shape[0] for b in groups[0]] == [sizes[0], sizes[1], sizes[2] + 1]
    assert states[1].elites.shape == (0, H, A)
