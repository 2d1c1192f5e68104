"""MPC with a policy, the shared pieces (mbrax.policy_prior): the population's split, the
refusals, and the policy's share of a plan as the planners report it (PlanInfo.policy_weight)."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbrax import policy_prior as prior
from mbrax.planners import make_planner
from mbrax.planners.config import PlannerConfig

H, LOW, HIGH = 4, (-1.0,), (1.0,)


def test_the_share_splits_the_population_and_bad_shares_are_refused():
    cfg = PlannerConfig(name="icem", population=40, elites=16)
    assert prior.policy_count(0.25, 40) == 10 and prior.policy_count(0.0, 40) == 0
    sampled = prior.sampled_planner(cfg, 0.25)
    assert (sampled.population, sampled.elites) == (30, 16)
    assert sampled.violation_penalty == cfg.violation_penalty
    assert prior.sampled_planner(cfg, 0.0) is cfg
    for share, planner, fragment in [(1.0, "mppi", "must be in [0, 1)"),
                                     (-0.1, "mppi", "must be in [0, 1)"),
                                     (0.01, "mppi", "gives no candidate"),
                                     (0.99, "mppi", "leaves no sampled"),
                                     (0.2, "random", "sampling planner")]:  # fmt: skip
        with pytest.raises(ValueError, match=re.escape(fragment)):
            prior.check_share(share, 40, planner)


def _plan(name, extra, score_of, **kw):
    """One planning call whose objective scores ``score_of(actions)``, with ``extra``."""
    planner = make_planner(name, horizon=H, low=LOW, high=HIGH, **kw)

    def objective(key, actions):
        return score_of(actions), jnp.zeros(actions.shape[0])

    seq, _, info = jax.jit(lambda k: planner.plan(planner.init(), k, None, objective,
                                                  extra=extra))(jax.random.PRNGKey(0))  # fmt: skip
    return np.asarray(seq), float(info.policy_weight)


@pytest.mark.parametrize("name, kw", [
    ("icem", dict(population=24, elites=4, iterations=2)),
    ("mppi", dict(population=24, iterations=2, temperature=1e-3)),
])  # fmt: skip
def test_a_plan_the_policy_wins_is_its_candidate_and_its_share_is_one(name, kw):
    """The policy's first candidate is the objective's optimum (far from the sampled
    population's centre at 0): the plan is that candidate (iCEM executes the best; MPPI's weights
    all go to it) and the planner's policy weight says the plan was the policy's; with the
    optimum elsewhere the policy's share is 0."""
    extra = jnp.stack([jnp.full((H, 1), 0.9), jnp.full((H, 1), -0.9)])
    seq, share = _plan(name, extra, lambda a: -jnp.sum((a - 0.9) ** 2, axis=(1, 2)), **kw)
    np.testing.assert_allclose(seq, np.asarray(extra[0]), atol=1e-5)
    assert share == pytest.approx(1.0, abs=1e-3)  # MPPI: later samples near it weigh a little
    # the optimum at 0 is nearer the samples than either policy candidate: no share
    seq, share = _plan(name, extra, lambda a: -jnp.sum(a**2, axis=(1, 2)), **kw)
    assert share == pytest.approx(0.0, abs=1e-5)
    assert np.max(np.abs(seq)) < 0.9
