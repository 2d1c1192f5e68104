"""The aleatoric noise drawn before the loop or step by step inside it: the same rollouts.

``propagate`` draws the horizon's noise up front while it is small and each step's inside the
scan past ``noise_max_bytes``; both draw from the same step keys in the same shapes, so the
returns, violations and trajectories must be bit-identical.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbrax import rollout, tasks
from mbrax.algos import pets_act
from mbrax.algos.pets import PETS, PETSConfig
from mbrax.models import ModelConfig
from mbrax.planners.batch import batched
from mbrax.rollout import model_objective, propagate
from mbrax.types import Planner
from test_rollout import DELTAS, KEY, D, constant_delta, gaussian, inputs, limit, reward_fn

prop = jax.jit(
    propagate,
    static_argnums=(0,),
    static_argnames=("reward_fn", "constraints_fn", "method", "particles", "sample",
                     "assignment", "return_obs", "policy", "noise_max_bytes"),
)  # fmt: skip


def policy(w, s, noise):
    """A closed-loop candidate: the action reads the particle's own state and the noise."""
    return jnp.tanh(s[:1] @ w + noise)


@functools.cache
def model_of(kind):
    if kind == "gaussian":
        return gaussian()
    model, params = constant_delta(DELTAS)  # deterministic, noise of variance 1 when sampled
    return model, params.replace(noise_logvar=jnp.zeros_like(params.noise_logvar))


def run(kind, method, assignment, with_policy, noise_max_bytes):
    model, params = model_of(kind)
    obs, actions = inputs()
    kw = {}
    if with_policy:
        kw = dict(policy=policy, policy_params=jnp.full((1, 1), 0.7))
    return prop(model, params, KEY, obs, actions, reward_fn=reward_fn, constraints_fn=limit,
                method=method, particles=4, assignment=assignment, return_obs=True,
                sample=True if kind == "deterministic" else None,
                noise_max_bytes=noise_max_bytes, **kw)  # fmt: skip


def noise_drawn_in_loop(noise_max_bytes, method="tsinf", **kw):
    """Whether the scan's body draws normal noise (the step-by-step path)."""
    model, params = gaussian()
    obs, actions = inputs()
    jaxpr = jax.make_jaxpr(
        lambda p, o, a: propagate(model, p, KEY, o, a, reward_fn=reward_fn, method=method,
                                  particles=4, noise_max_bytes=noise_max_bytes, **kw).returns
    )(params, obs, actions)  # fmt: skip
    scans = [e for e in jaxpr.jaxpr.eqns if e.primitive.name == "scan"]
    body = str(scans[-1].params["jaxpr"])  # the rollout's loop (the keys' scan comes first)
    return "erf_inv" in body  # the normal draw (ts1 draws its permutations there anyway)


# every pair of (method and assignment, model kind, candidates) once: 6 cases, not all 12
# (each compiles two programs, the suite's time is in compiling)
@pytest.mark.parametrize(
    ("method", "assignment", "kind", "with_policy"),
    [
        ("ts1", "random", "gaussian", False),
        ("ts1", "random", "deterministic", True),
        ("tsinf", "random", "gaussian", True),
        ("tsinf", "random", "deterministic", False),
        ("tsinf", "stratified", "gaussian", False),
        ("tsinf", "stratified", "deterministic", True),
    ],
    ids=["ts1-gaussian-open", "ts1-deterministic-policy", "tsinf-random-gaussian-policy",
         "tsinf-random-deterministic-open", "tsinf-stratified-gaussian-open",
         "tsinf-stratified-deterministic-policy"],
)  # fmt: skip
def test_noise_in_the_loop_is_bit_identical_to_the_noise_up_front(
    method, assignment, kind, with_policy
):
    front = run(kind, method, assignment, with_policy, float("inf"))
    loop = run(kind, method, assignment, with_policy, 0)
    np.testing.assert_array_equal(loop.returns, front.returns)
    np.testing.assert_array_equal(loop.violations, front.violations)
    np.testing.assert_array_equal(loop.obs, front.obs)
    np.testing.assert_array_equal(loop.actions, front.actions)
    assert np.all(np.isfinite(front.obs))


def test_the_noise_acts_on_both_paths():
    """The equality above is not two noise-free rollouts: without the noise returns differ."""
    model, params = gaussian()
    obs, actions = inputs()
    kw = dict(reward_fn=reward_fn, method="tsinf", particles=4)
    mean_only = prop(model, params, KEY, obs, actions, sample=False, **kw).returns
    for limit_bytes in (0, float("inf")):
        r = prop(model, params, KEY, obs, actions, noise_max_bytes=limit_bytes, **kw).returns
        assert np.max(np.abs(r - mean_only)) > 1e-2


def test_the_threshold_picks_the_path(monkeypatch):
    """Small noise (here 6 steps x 28 rows x 3 floats) is drawn up front under the default
    threshold and in the loop past it: passed, or the module constant lowered."""
    assert not noise_drawn_in_loop(None)
    assert not noise_drawn_in_loop(float("inf"))
    assert noise_drawn_in_loop(0)
    size = 6 * 7 * 4 * D * 4  # H * N * P * D float32: tsinf's noise as the loop reads it
    assert not noise_drawn_in_loop(size) and noise_drawn_in_loop(size - 1)
    assert not noise_drawn_in_loop(6 * 4 * D * 4, method="ts1")  # ts1 reads [H, P, D]
    assert noise_drawn_in_loop(6 * 4 * D * 4 - 1, method="ts1")
    assert not noise_drawn_in_loop(0, sample=False)  # nothing to draw
    monkeypatch.setattr(rollout, "NOISE_UP_FRONT_MAX_BYTES", 16)
    assert noise_drawn_in_loop(None)


def test_a_batch_counts_the_noise_of_all_its_starts(monkeypatch):
    """Under ``batched`` the noise of the B starts counts together (``noise_batch``): a
    threshold one start's noise fits under but the batch's does not moves the draw into the
    loop, with every start's returns unchanged."""
    model, params = gaussian()
    obs, actions = inputs()
    b, one = 3, 6 * 7 * 4 * D * 4  # starts; one start's tsinf noise in bytes

    def plan(state, key, o, objective):  # a planner that scores fixed candidates
        return objective(key, actions)[0], state, None

    objective_of = lambda o: model_objective(model, params, o, reward_fn=reward_fn,
                                             method="tsinf", particles=4)  # fmt: skip
    run_batch = batched(Planner(lambda: jnp.zeros(()), plan), objective_of)
    keys = jax.random.split(KEY, b)
    starts = jnp.stack([obs, 0.5 * obs, -obs])

    def traced(limit_bytes):
        monkeypatch.setattr(rollout, "NOISE_UP_FRONT_MAX_BYTES", limit_bytes)
        f = lambda k, o: run_batch(jnp.zeros(b), k, o)[0]
        jaxpr = jax.make_jaxpr(f)(keys, starts)
        scans = [e for e in jaxpr.jaxpr.eqns if e.primitive.name == "scan"]
        return "erf_inv" in str(scans[-1].params["jaxpr"]), jax.jit(f)(keys, starts)

    front_in_loop, front = traced(b * one)
    loop_in_loop, loop = traced(b * one - 1)
    assert not front_in_loop and loop_in_loop
    np.testing.assert_array_equal(loop, front)
    with rollout.noise_batch(2), rollout.noise_batch(b):  # nested batches multiply
        assert rollout._NOISE_BATCH.get() == 2 * b
    assert rollout._NOISE_BATCH.get() == 1


def test_evaluate_many_counts_its_episodes(monkeypatch):
    """PETS's episodes vmapped in one program (``pets_act.evaluate_many``) count the noise of
    all of them (that a batch's two paths give the same results is the test above)."""
    base = PETSConfig()
    cfg = PETSConfig(ensemble=ModelConfig(members=2, hidden=(16,)), particles=2,
                     planner=dataclasses.replace(base.planner, population=16, elites=4,
                                                 horizon=8, iterations=1))  # fmt: skip
    task = tasks.make("pendulum-swingup")
    keys = jax.random.split(KEY, 2)
    seen, inner = [], rollout.propagate

    def spy(*args, **kw):
        seen.append(rollout._NOISE_BATCH.get())
        return inner(*args, **kw)

    monkeypatch.setattr(rollout, "propagate", spy)
    out = pets_act.evaluate_many(PETS(task, cfg, seed=0), keys)
    assert seen and set(seen) == {2}
    assert np.all(np.isfinite(np.asarray(out.ret))) and np.asarray(out.ret).shape == (2,)
