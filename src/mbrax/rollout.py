"""Uncertainty propagation through any dynamics model, and the objectives planners optimise.

The model is anything that satisfies the model contract (:mod:`mbrax.models.base`): the MLP
ensemble, the GP, an identified physics model; ``params`` carry a leading member axis.

Methods (Chua et al. 2018, PETS, section 5):

- ``ts1``: each particle jumps to a uniformly drawn member at every step (a fresh random
  permutation of all candidates' particles across the member groups, so every member computes
  the same number of states and the batch stays one matmul per layer);
- ``tsinf``: each particle keeps one member for the whole horizon. With ``assignment='random'``
  (default, PETS's TS-inf) the members are assigned at random in every call: one random
  permutation of all ``N * P`` particles across the member groups, so the members a candidate's
  particles use vary from call to call and from candidate to candidate (balanced only over the
  whole batch). ``assignment='stratified'`` gives particle ``p`` of every candidate member
  ``members[p % K]``: with ``P = K`` and no noise that is exactly ``all``;
- ``mean``: one deterministic trajectory per candidate through the average of the members'
  means (the expectation, ignoring the spread);
- ``all``: each member rolls its own deterministic (mean) trajectory; returns are averaged.

``ts1`` and ``tsinf`` draw the aleatoric noise of a probabilistic (``kind='gaussian'``) ensemble;
a deterministic ensemble's particles follow the members' means (PETS's DE-TS), unless
``sample=True`` asks for noise of its holdout-MSE variance. The noise is drawn per particle and
step, shared by all candidates of a call: candidate ``n``'s particle ``p`` sees the same draw
whatever ``N`` is, so candidates are compared under common aleatoric noise (the member
assignment of ``ts1`` and random ``tsinf`` is not common: it is drawn over the whole batch).
``particles`` must be a multiple of the number of members used (the elites, if given).
Returns are the sum over the horizon of the task's reward on predicted observations (or the
learned reward head), with rewards after a predicted termination dropped, averaged over
particles. Violations count the predicted steps where any constraint ``h(obs) < 0``, averaged
over particles.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp

from mbrax.models.base import Model, n_members
from mbrax.types import Array, Objective, PRNGKey, PyTree, RewardFn, TerminationFn

Method = Literal["ts1", "tsinf", "mean", "all"]
METHODS = ("ts1", "tsinf", "mean", "all")
Assignment = Literal["random", "stratified"]
ASSIGNMENTS = ("random", "stratified")


class Rollout(NamedTuple):
    returns: Array  # [N]
    violations: Array  # [N]
    obs: Array | None  # [N, P, H + 1, D] predicted observations, when asked for


def _alive_reward(reward, done, alive):
    """Reward counted only while no termination has been predicted before this step."""
    return reward * alive, alive * (1.0 - done.astype(reward.dtype))


def propagate(
    model: Model,
    params: PyTree,
    key: PRNGKey,
    obs: Array,
    actions: Array,
    *,
    reward_fn: RewardFn | None,
    terminated_fn: TerminationFn | None = None,
    constraints_fn: Callable[[Array], Array] | None = None,
    method: Method = "tsinf",
    particles: int = 5,
    members: Array | None = None,
    sample: bool | None = None,
    assignment: Assignment = "random",
    support: Array | None = None,
    support_margin: float = 0.0,
    support_cost: float = 1.0,
    return_obs: bool = False,
) -> Rollout:
    """Predicted returns of action sequences ``actions[N, H, A]`` from ``obs[D]``.

    ``reward_fn(obs, action, next_obs)`` scores predicted steps; ``None`` uses the model's
    learned reward head. ``terminated_fn(next_obs)`` (or the learned termination head when
    ``None`` and the model has one) stops the reward. ``members[K]`` restricts propagation to
    some members (the elites). ``sample`` draws the aleatoric noise in ``ts1``/``tsinf``;
    ``None`` (default) samples exactly when the model is probabilistic (``kind='gaussian'``).
    ``assignment`` is how ``tsinf`` gives particles to members: ``'random'`` or
    ``'stratified'`` (see the module docstring). ``support[2, D]``, the box of the data
    (:func:`data_support`), costs ``support_cost`` times the distance of every predicted state
    (before a termination) out of it (:func:`support_box`, with ``support_margin``), in box
    widths summed over the dimensions, taken off the return: the model is not trusted where
    it saw no data. A small cost only breaks ties between plans that earn the same (as under
    an alive bonus every plan does that survives the horizon), and pulls the plans back.
    """
    if method not in METHODS:
        raise ValueError(f"unknown propagation '{method}'; choose one of: {', '.join(METHODS)}")
    if assignment not in ASSIGNMENTS:
        raise ValueError(f"unknown assignment '{assignment}'; choose random or stratified")
    n, h, _ = actions.shape
    if members is None:
        members = jnp.arange(n_members(params))
    k = members.shape[0]
    if sample is None:
        sample = model.probabilistic
    if method in ("mean", "all"):
        sample = False
    if method == "all":
        particles, assignment = k, "stratified"
    if method == "mean":
        particles = 1
    if method in ("ts1", "tsinf") and particles % k:
        raise ValueError(f"particles ({particles}) must be a multiple of the members used ({k})")

    use_learned_reward = reward_fn is None
    if use_learned_reward and not model.has_reward:
        raise ValueError("no reward function given and the model has no reward head")
    learned_term = terminated_fn is None and model.has_termination

    box = None if support is None else support_box(support, support_margin)

    def step_terms(o, a, out_mean, out_reward, out_term_logit):
        r = out_reward if use_learned_reward else reward_fn(o, a, out_mean)
        if terminated_fn is not None:
            done = terminated_fn(out_mean)
        elif learned_term:
            done = out_term_logit > 0.0
        else:
            done = jnp.zeros((), bool)
        outside = jnp.zeros(())
        if box is not None:  # how far out of the box, in box widths, summed over dimensions
            lo, hi = box
            width = jnp.maximum(hi - lo, 1e-3)
            gap = jnp.maximum(lo - out_mean, 0.0) + jnp.maximum(out_mean - hi, 0.0)
            outside = jnp.sum(gap / width)
        v = (
            jnp.any(constraints_fn(out_mean) < 0.0).astype(jnp.float32)
            if constraints_fn is not None
            else jnp.zeros(())
        )
        return r - support_cost * outside, done, v

    group_params = jax.tree.map(lambda x: x[members], params)  # [K, ...]

    def member_step(p, o, a, z):
        out = model.predict(p, o, a)
        mean = out.mean
        if sample:
            mean = mean + jnp.sqrt(out.var) * z
        return mean, out.reward, out.term_logit

    def groups_step(o_g, a_g, z_g):
        """All groups' next states for [K, M, ...] inputs: one batched matmul per layer."""
        f = lambda p, oo, aa, zz: jax.vmap(lambda o1, a1, z1: member_step(p, o1, a1, z1))(
            oo, aa, zz
        )
        return jax.vmap(f)(group_params, o_g, a_g, z_g)

    # Trajectory sampling works on S = N * P slots, slot i = (candidate i // P, particle i % P).
    # An assignment is a permutation ``perm[S]``: group g (member members[g]) computes the
    # slots perm[g * M : (g + 1) * M], M = S / K, so every member computes the same number of
    # states and a step stays one batched matmul per layer.
    s = n * particles
    m = s // k
    # stratified: particle p of every candidate goes to group p % K
    stratified = None
    if method != "mean":
        slots = jnp.arange(s).reshape(n, particles // k, k)
        stratified = jnp.moveaxis(slots, 2, 0).reshape(-1)

    def ts_step(o, a_t, key):
        """One step of every slot: o [S, D], a_t [N, A] -> next obs, reward head, term head."""
        k_noise, k_perm = jax.random.split(key)
        if method == "ts1":
            perm = jax.random.permutation(k_perm, s)
        else:
            perm = fixed_perm
        # aleatoric noise per particle and step, common to all candidates
        z = jax.random.normal(k_noise, (particles, o.shape[-1]), o.dtype)
        gather = lambda x: x.reshape(k, m, *x.shape[1:])
        o_g = gather(o[perm])
        a_g = gather(a_t[perm // particles])
        z_g = gather(z[perm % particles])
        outs = groups_step(o_g, a_g, z_g)
        inv = jnp.argsort(perm) if method == "ts1" else fixed_inv
        return jax.tree.map(lambda x: x.reshape(s, *x.shape[2:])[inv], outs)  # slot order

    def scan_step(carry, xs):
        o, alive, ret, viol, key = carry  # o [S, D] (or [N, D] for mean)
        a_t = xs  # [N, A]
        key, k_step = jax.random.split(key)
        if method == "mean":
            outs = jax.vmap(lambda p: jax.vmap(lambda oo, aa: model.predict(p, oo, aa))(o, a_t))(
                group_params
            )
            o_next = outs.mean.mean(0)
            rew_head, term_head = outs.reward.mean(0), outs.term_logit.mean(0)
            a_use = a_t
        else:
            o_next, rew_head, term_head = ts_step(o, a_t, k_step)
            a_use = jnp.repeat(a_t, particles, axis=0)
        r, done, v = jax.vmap(step_terms)(o, a_use, o_next, rew_head, term_head)
        r, alive_next = _alive_reward(r, done, alive)
        return (o_next, alive_next, ret + r, viol + v * alive, key), o_next

    # the assignment kept for the whole horizon (tsinf, all); ts1 draws one per step
    fixed_perm = fixed_inv = None
    if method in ("tsinf", "all"):
        if assignment == "random":
            key, k_assign = jax.random.split(key)
            fixed_perm = jax.random.permutation(k_assign, s)
        else:
            fixed_perm = stratified
        fixed_inv = jnp.argsort(fixed_perm)
    rows = n if method == "mean" else s
    o0 = jnp.broadcast_to(obs, (rows, obs.shape[-1]))
    init = (o0, jnp.ones(rows), jnp.zeros(rows), jnp.zeros(rows), key)
    (_, _, ret, viol, _), traj = jax.lax.scan(scan_step, init, jnp.swapaxes(actions, 0, 1))
    p_out = 1 if method == "mean" else particles
    returns = ret.reshape(n, p_out).mean(1)
    violations = viol.reshape(n, p_out).mean(1)
    traj_obs = None
    if return_obs:
        traj_obs = jnp.concatenate([o0[None], traj], 0)  # [H+1, rows, D]
        traj_obs = jnp.moveaxis(traj_obs.reshape(h + 1, n, p_out, -1), 0, 2)  # [N, P, H+1, D]
    return Rollout(returns, violations, traj_obs)


def data_support(obs: Array, next_obs: Array, valid: Array) -> Array:
    """The box of the observations seen, ``[2, D]`` (row 0 the least, row 1 the greatest of
    every dimension over ``obs`` and ``next_obs`` where ``valid``); ``+-inf`` rows with none."""
    both = jnp.concatenate([obs, next_obs], 0)
    ok = jnp.concatenate([valid, valid], 0)[:, None] & jnp.isfinite(both)
    lo = jnp.min(jnp.where(ok, both, jnp.inf), 0)
    hi = jnp.max(jnp.where(ok, both, -jnp.inf), 0)
    return jnp.stack([lo, hi])


def support_box(support: Array, margin: float) -> tuple[Array, Array]:
    """The box ``support[2, D]`` (:func:`data_support`) widened by ``margin`` times its width
    on both sides of every dimension. It does not stretch to hold the current observation:
    a real state out of it is pulled back, not followed."""
    lo, hi = support[0], support[1]
    pad = margin * (hi - lo)
    return lo - pad, hi + pad


def model_objective(
    model: Model,
    params: PyTree,
    obs: Array,
    *,
    reward_fn: RewardFn | None,
    terminated_fn: TerminationFn | None = None,
    constraints_fn: Callable[[Array], Array] | None = None,
    method: Method = "tsinf",
    particles: int = 5,
    members: Array | None = None,
    sample: bool | None = None,
    assignment: Assignment = "random",
    support: Array | None = None,
    support_margin: float = 0.0,
    support_cost: float = 1.0,
) -> Objective:
    """The planner's objective for a learned model: ``objective(key, actions[N, H, A])``.

    Build it inside the jitted call, from ``params`` passed as an argument. The keyword
    arguments are those of :func:`propagate`.
    """

    def objective(key, actions):
        r = propagate(
            model,
            params,
            key,
            obs,
            actions,
            reward_fn=reward_fn,
            terminated_fn=terminated_fn,
            constraints_fn=constraints_fn,
            method=method,
            particles=particles,
            members=members,
            sample=sample,
            assignment=assignment,
            support=support,
            support_margin=support_margin,
            support_cost=support_cost,
        )
        return r.returns, r.violations

    return objective


def oracle_objective(
    dynamics: Callable[[Array, Array], Array],
    observe: Callable[[Array], Array],
    x: Array,
    *,
    reward_fn: RewardFn,
    terminated_fn: TerminationFn | None = None,
    constraints_fn: Callable[[Array], Array] | None = None,
) -> Objective:
    """The objective with the true, noise-free dynamics from the true state ``x[S]``: the
    oracle every learned model is measured against."""

    def objective(key, actions):
        del key

        def one(seq):
            def step(carry, a):
                x, alive, ret, viol = carry
                o = observe(x)
                x2 = dynamics(x, a)
                o2 = observe(x2)
                r = reward_fn(o, a, o2)
                done = terminated_fn(o2) if terminated_fn is not None else jnp.zeros((), bool)
                v = (
                    jnp.any(constraints_fn(o2) < 0.0).astype(jnp.float32)
                    if constraints_fn is not None
                    else 0.0
                )
                r, alive2 = _alive_reward(r, done, alive)
                return (x2, alive2, ret + r, viol + v * alive), None

            (_, _, ret, viol), _ = jax.lax.scan(step, (x, 1.0, 0.0, 0.0), seq)
            return ret, viol

        return jax.vmap(one)(actions)

    return objective
