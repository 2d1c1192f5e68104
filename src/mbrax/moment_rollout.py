"""Moment-matching rollouts through a GP and a controller (PILCO's prediction), and the
particle alternative through the same GP.

One step builds the joint Gaussian of ``j = [x, sin x_ang, cos x_ang, u]``: exact moments of
the sin/cos augmentation, of the linear or RBF controller at a Gaussian input and of its sine
squashing, then of the GP at a Gaussian input
(:func:`mbrax.models.moment_matching.moment_match`); the cross-covariances are chained through
PILCO's ``C = S^-1 cov`` matrices. The expected saturating cost of a Gaussian state is closed
form. :func:`mbrax.algos.pilco` optimises a controller through these rollouts. Call under
``jax.enable_x64(True)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from mbrax.models.gp import GPParams, _se_kernel, gp_predict
from mbrax.models.moment_matching import moment_match, pair_weights
from mbrax.policies.controllers import (
    LinearController,
    RBFController,
    _rbf_gp,
    sin_squash_moments,
    trig_moments,
)
from mbrax.tasks.base import Task
from mbrax.tasks.cartpole import POLE_LENGTH, cartpole_pilco_problem
from mbrax.types import Array

# --------------------------------------------------------------------------------------------
# The problem: which dimensions go where


@dataclass(frozen=True)
class PILCOProblem:
    """Static layout of a PILCO problem (hashable, so a static argument of compiled functions).

    Indices refer to ``z = [x, sin x_ang, cos x_ang]`` (policy, cost) and ``j = [z, u]`` (GP).
    The cost is ``1 - exp(-|A (z[cost_idx] - target)|^2 / (2 width^2))``.
    """

    state_dim: int
    angles: tuple[int, ...]
    policy_idx: tuple[int, ...]
    gp_idx: tuple[int, ...]
    u_max: tuple[float, ...]
    cost_idx: tuple[int, ...]
    cost_target: tuple[float, ...]
    cost_A: tuple[tuple[float, ...], ...]
    width: float = 0.25

    @property
    def act_dim(self) -> int:
        return len(self.u_max)


def task_problem(task: Task, width: float) -> PILCOProblem:
    """The PILCO problem a task carries (``task.pilco_problem``) for a cost width."""
    hook = getattr(task, "pilco_problem", None)
    if hook is None:
        raise ValueError(f"PILCO needs a task with a PILCO problem (Task.pilco_problem); "
                         f"'{task.spec.name}' has none")  # fmt: skip
    return PILCOProblem(**hook(width))


def cartpole_problem(width: float = 0.25, pole_length: float = POLE_LENGTH) -> PILCOProblem:
    """The cart-pole's problem (:func:`mbrax.tasks.cartpole.cartpole_pilco_problem`)."""
    return PILCOProblem(**cartpole_pilco_problem(width, pole_length))


def augment(prob: PILCOProblem, x: Array) -> Array:
    """z = [x, sin x_ang, cos x_ang] for a deterministic state."""
    a = x[np.asarray(prob.angles, dtype=int)]  # an int index even for no angles
    return jnp.concatenate([x, jnp.sin(a), jnp.cos(a)])


def augment_moments(prob: PILCOProblem, m: Array, S: Array) -> tuple[Array, Array]:
    """Mean and covariance of z for x ~ N(m, S) (exact)."""
    Mt, Vt, Ct = trig_moments(m, S, prob.angles)
    cross = S @ Ct
    return jnp.concatenate([m, Mt]), jnp.block([[S, cross], [cross.T, Vt]])


# --------------------------------------------------------------------------------------------
# Cost


def _cost_W(prob: PILCOProblem, dtype) -> Array:
    A = jnp.asarray(prob.cost_A, dtype)
    return A.T @ A / prob.width**2


def saturating_cost(prob: PILCOProblem, x: Array) -> Array:
    """The cost of a deterministic state x [D]."""
    z = augment(prob, x)[np.asarray(prob.cost_idx)]
    d = z - jnp.asarray(prob.cost_target, z.dtype)
    return 1.0 - jnp.exp(-0.5 * d @ _cost_W(prob, z.dtype) @ d)


def expected_saturating_cost(mu: Array, Sigma: Array, target: Array, W: Array) -> Array:
    """``E[1 - exp(-1/2 (z - t)^T W (z - t))]`` for ``z ~ N(mu, Sigma)``:

        1 - |I + Sigma W|^-1/2 exp(-1/2 (mu - t)^T W (I + Sigma W)^-1 (mu - t))

    (valid for a singular W, e.g. a distance in a subspace).
    """
    n = mu.shape[0]
    B = jnp.eye(n, dtype=mu.dtype) + Sigma @ W
    d = mu - target
    quad = d @ W @ jnp.linalg.solve(B, d)
    return 1.0 - jnp.exp(-0.5 * quad - 0.5 * jnp.linalg.slogdet(B)[1])


def state_cost(prob: PILCOProblem, m: Array, S: Array) -> Array:
    """Expected cost of the state x ~ N(m, S)."""
    mz, Sz = augment_moments(prob, m, S)
    ci = np.asarray(prob.cost_idx)
    return expected_saturating_cost(mz[ci], Sz[np.ix_(ci, ci)],
                                    jnp.asarray(prob.cost_target, m.dtype),
                                    _cost_W(prob, m.dtype))  # fmt: skip


# --------------------------------------------------------------------------------------------
# Controller on the augmented state


def _prepare(ctrl):
    """A controller ready for many calls: the RBF network's weights solved once."""
    return _rbf_gp(ctrl) if isinstance(ctrl, RBFController) else ctrl


def _ctrl_moments(ready, m, S):
    if isinstance(ready, LinearController):
        return ready.W @ m + ready.b, ready.W @ S @ ready.W.T, ready.W.T
    return moment_match(ready, m, S, deterministic=True)


def _ctrl_apply(ready, x):
    if isinstance(ready, LinearController):
        return ready.W @ x + ready.b
    k = jax.vmap(lambda le: _se_kernel(le, jnp.zeros((), x.dtype), x[None], ready.X)[0])(
        ready.log_ell
    )
    return jnp.sum(k * ready.alpha, axis=1)


def policy_action(prob: PILCOProblem, ctrl, x: Array) -> Array:
    """The squashed action of the controller at the state x [D]."""
    ready = _prepare(ctrl)
    z = augment(prob, x)
    return jnp.asarray(prob.u_max, x.dtype) * jnp.sin(_ctrl_apply(ready, z[np.asarray(
        prob.policy_idx)]))  # fmt: skip


def gp_inputs(prob: PILCOProblem, x: Array, u: Array) -> Array:
    """The GP input j[gp_idx] for a state x [D] and an action u [A]."""
    return jnp.concatenate([augment(prob, x), u])[np.asarray(prob.gp_idx)]


# --------------------------------------------------------------------------------------------
# Moment-matching rollout


def mm_step(prob: PILCOProblem, gp: GPParams, W: Array, ready, m: Array, S: Array):
    """One step x ~ N(m, S) -> x' ~ N(m', S') through the controller and the GP (``W``: the
    GP's :func:`mbrax.models.moment_matching.pair_weights`)."""
    D = prob.state_dim
    mz, Sz = augment_moments(prob, m, S)
    ip = np.asarray(prob.policy_idx)
    Mu_, Su_, Cu_ = _ctrl_moments(ready, mz[ip], Sz[np.ix_(ip, ip)])
    cov_z_ut = Sz[:, ip] @ Cu_
    Mu, Su, Csq = sin_squash_moments(Mu_, Su_, jnp.asarray(prob.u_max, m.dtype))
    cov_z_u = cov_z_ut @ Csq
    mj = jnp.concatenate([mz, Mu])
    Sj = jnp.block([[Sz, cov_z_u], [cov_z_u.T, Su]])
    ig = np.asarray(prob.gp_idx)
    Md, Sd, Cd = moment_match(gp, mj[ig], Sj[np.ix_(ig, ig)], include_noise=True, weights=W)
    cov_x_d = (Sj[:, ig] @ Cd)[:D]
    S2 = S + Sd + cov_x_d + cov_x_d.T
    return m + Md, 0.5 * (S2 + S2.T)


def propagate_mm(prob: PILCOProblem, gp: GPParams, ctrl, m0: Array, S0: Array, horizon: int,
                 W: Array | None = None):  # fmt: skip
    """Moment-matching rollout: means [H, D], covariances [H, D, D] of x_1..x_H and their
    expected costs [H]. ``W``: the GP's cached :func:`mbrax.models.moment_matching.pair_weights`."""
    W = pair_weights(gp) if W is None else W
    ready = _prepare(ctrl)

    def step(carry, _):
        m, S = mm_step(prob, gp, W, ready, *carry)
        return (m, S), (m, S, state_cost(prob, m, S))

    _, (ms, Ss, costs) = jax.lax.scan(step, (m0, S0), None, length=horizon)
    return ms, Ss, costs


def propagate_particles(prob: PILCOProblem, gp: GPParams, ctrl, key, m0: Array, S0: Array,
                        horizon: int, particles: int):  # fmt: skip
    """Particle rollout through the same GP and controller: x_0 ~ N(m0, S0), then
    ``x_{t+1} = x_t + mu(x_t, u_t) + sqrt(var(x_t, u_t)) eps`` with the GP's predictive mean and
    variance (noise included) per output. Returns states [H, P, D] and costs [H, P]."""
    ready = _prepare(ctrl)
    k0, k1 = jax.random.split(key)
    D = prob.state_dim
    x0 = m0 + jax.random.normal(k0, (particles, D), m0.dtype) @ jnp.linalg.cholesky(
        S0 + 1e-12 * jnp.eye(D, dtype=m0.dtype)).T  # fmt: skip
    ip = np.asarray(prob.policy_idx)
    u_max = jnp.asarray(prob.u_max, m0.dtype)

    def one(x, eps):
        u = u_max * jnp.sin(_ctrl_apply(ready, augment(prob, x)[ip]))
        mu, var = gp_predict(gp, gp_inputs(prob, x, u), include_noise=True)
        x2 = x + mu + jnp.sqrt(var) * eps
        return x2, saturating_cost(prob, x2)

    def step(xs, k):
        eps = jax.random.normal(k, xs.shape, xs.dtype)
        xs2, c = jax.vmap(one)(xs, eps)
        return xs2, (xs2, c)

    _, (xs, costs) = jax.lax.scan(step, x0, jax.random.split(k1, horizon))
    return xs, costs
