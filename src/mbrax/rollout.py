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
Where the noise is small it is drawn for the whole horizon before the loop (random numbers
inside a small model's loop body cost more than its hidden layers); where the noise as the loop
reads it (``[H, N * P, D]`` for ``tsinf``/``all``, ``[H, P, D]`` for ``ts1``) would take more
than ``noise_max_bytes`` (default :data:`NOISE_UP_FRONT_MAX_BYTES`, 64 MiB) it is drawn inside
the loop, one step at a time, from the same step keys and in the same shapes: the two give
bit-identical rollouts, the second holding one step's noise instead of the horizon's. The size
is that of all the calls one trace stands for: under ``vmap`` the size of the batch is not seen
by the call, so a vmap over ``B`` calls declares it with :func:`noise_batch` (as
:func:`mbrax.planners.batch.batched`, PETS's ``evaluate_many`` and its seeds' episodes do) and
the noise counts ``B`` times.
``particles`` must be a multiple of the number of members used (the elites, if given).
Returns are the sum over the horizon of the task's reward on predicted observations (or the
learned reward head; a model whose heads read the next state, ``heads_at``, is scored at the
drawn state, not at its mean), with rewards after a predicted termination dropped, averaged over
particles. Violations count the predicted steps where any constraint ``h(obs) < 0``, averaged
over particles.

Terminal values (``terminal_value``, ``discount``): every particle's return is
``sum_t gamma^t r_t + gamma^H alive_H V(v_params, s_H)`` (``value_kind='v'``), or with a
``Q(v_params, s, a)`` (``value_kind='q'``) the last step's reward is replaced by
``gamma^(H-1) alive_(H-1) Q(s_(H-1), a_(H-1))``, the candidate's own last action; then
particles are averaged as before. ``alive`` is 1 until a termination is predicted: a particle
that terminates inside the horizon keeps its rewards up to the termination and gets no
bootstrap (a terminal state is worth 0). ``discount=1`` without a value is the plain return.
Closed-loop candidates (``policy``): the candidates are noise sequences ``[N, H, A']`` and the
action of a particle at step ``t`` is ``policy(pi_params, s_t, noise_t)``, computed on that
particle's own predicted state.
"""

from __future__ import annotations

import contextlib
import contextvars
from collections.abc import Callable, Iterator
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp

from mbrax.exploration import with_bonus
from mbrax.models.base import Model, n_members
from mbrax.rollout_returns import alive_reward, check_value, close_return
from mbrax.rollout_returns import oracle_objective as oracle_objective  # re-exported
from mbrax.types import Array, Objective, PRNGKey, PyTree, RewardFn, TerminationFn

Method = Literal["ts1", "tsinf", "mean", "all"]
METHODS = ("ts1", "tsinf", "mean", "all")
Assignment = Literal["random", "stratified"]
ASSIGNMENTS = ("random", "stratified")

NOISE_UP_FRONT_MAX_BYTES = 64 * 2**20
"""The most bytes of aleatoric noise :func:`propagate` draws for the whole horizon before its
loop (the noise as the loop reads it: ``H * N * P * D`` floats for ``tsinf``/``all``, ``H * P *
D`` for ``ts1``); more is drawn step by step inside the loop, bit-identically. 64 MiB keeps the
faster draw up front at the ``make run`` default (0.4 MB) and at PETS's paper size (20 MB)."""

_NOISE_BATCH = contextvars.ContextVar("noise_batch", default=1)


@contextlib.contextmanager
def noise_batch(size: int) -> Iterator[None]:
    """Inside: every :func:`propagate` traced stands for ``size`` calls (a ``vmap`` over
    ``size`` starts), so its noise counts ``size`` times against ``NOISE_UP_FRONT_MAX_BYTES``.
    Nested batches multiply. Only tracing reads it (a cached trace keeps its choice)."""
    token = _NOISE_BATCH.set(_NOISE_BATCH.get() * int(size))
    try:
        yield
    finally:
        _NOISE_BATCH.reset(token)


class Rollout(NamedTuple):
    returns: Array  # [N]
    violations: Array  # [N]
    obs: Array | None  # [N, P, H + 1, D] predicted observations, when asked for
    actions: Array | None = None  # [N, P, H, A] the actions taken, when asked for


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
    terminal_value: Callable | None = None,
    value_params: PyTree = None,
    value_kind: Literal["v", "q"] = "v",
    discount: float = 1.0,
    policy: Callable | None = None,
    policy_params: PyTree = None,
    noise_max_bytes: float | None = None,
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
    ``terminal_value``, ``value_params``, ``value_kind``, ``discount``, ``policy`` and
    ``policy_params``: see the module docstring. With ``return_obs`` the rollout also holds
    the actions taken, ``Rollout.actions[N, P, H, A]``. ``noise_max_bytes``: the most bytes of
    noise drawn before the loop, more is drawn step by step (None:
    :data:`NOISE_UP_FRONT_MAX_BYTES`; ``float('inf')`` always up front, 0 always in the loop).
    """
    if method not in METHODS:
        raise ValueError(f"unknown propagation '{method}'; choose one of: {', '.join(METHODS)}")
    if assignment not in ASSIGNMENTS:
        raise ValueError(f"unknown assignment '{assignment}'; choose random or stratified")
    check_value(value_kind, discount)
    n, h, _ = actions.shape
    if members is None:
        members = jnp.arange(n_members(params))
    k = members.shape[0]
    sample = model.probabilistic if sample is None else sample
    sample = sample and method not in ("mean", "all")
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

    heads_at = getattr(model, "heads_at", None)  # a model whose heads read the next state

    def member_step(p, o, a, z):
        out = model.predict(p, o, a)
        mean, reward, term_logit = out.mean, out.reward, out.term_logit
        if sample:
            mean = mean + jnp.sqrt(out.var) * z
            if heads_at is not None:  # heads of the next state: read at the draw
                reward, term_logit = heads_at(p, mean)
        return mean, reward, term_logit

    def groups_step(o_g, a_g, z_g):
        """All groups' next states for [K, M, ...] inputs. On a CPU a loop over the members,
        each member's whole network in turn (its activations stay in cache): 9-12% faster
        than one batched matmul per layer over the members, and as quick to compile as it
        (the members unrolled took 40% longer); elsewhere the batched matmuls."""
        f = lambda p, oo, aa, zz: jax.vmap(lambda o1, a1, z1: member_step(p, o1, a1, z1))(
            oo, aa, zz
        )
        if jax.default_backend() == "cpu":
            return jax.lax.map(lambda x: f(*x), (group_params, o_g, a_g, z_g))
        return jax.vmap(f)(group_params, o_g, a_g, z_g)

    # Trajectory sampling works on S = N * P slots, slot i = (candidate i // P, particle i % P).
    # An assignment is a permutation ``perm[S]``: group g (member members[g]) computes the
    # slots perm[g * M : (g + 1) * M], M = S / K, so every member computes the same number of
    # states and a step stays one batched matmul per layer. With an assignment fixed for the
    # horizon (tsinf, all) the scan keeps its rows in group order (row r is slot perm[r]) and
    # only the returns go back to slot order at the end: nothing is gathered inside the loop.
    s = n * particles
    m = s // k
    d = obs.shape[-1]
    group = lambda x: x.reshape(k, m, *x.shape[1:])
    fixed_perm = None  # the assignment kept for the whole horizon (tsinf, all)
    if method in ("tsinf", "all"):
        if assignment == "random":
            key, k_assign = jax.random.split(key)
            fixed_perm = jax.random.permutation(k_assign, s)
        else:  # particle p of every candidate goes to group p % K
            slots = jnp.arange(s).reshape(n, particles // k, k)
            fixed_perm = jnp.moveaxis(slots, 2, 0).reshape(-1)

    def ts_step(o, a_s, z, k_perm):
        """One step of every row: o [S, D], a_s [S, A], the step's noise z (rows [S, D] for a
        fixed assignment, else per particle [P, D]) -> next obs, reward head, term head."""
        if fixed_perm is not None:
            outs = groups_step(group(o), group(a_s), group(z))
            return jax.tree.map(lambda x: x.reshape(s, *x.shape[2:]), outs)  # row order
        perm = jax.random.permutation(k_perm, s)  # ts1: a new assignment every step
        outs = groups_step(group(o[perm]), group(a_s[perm]), group(z[perm % particles]))
        inv = jnp.argsort(perm)
        return jax.tree.map(lambda x: x.reshape(s, *x.shape[2:])[inv], outs)  # slot order

    def scan_step(carry, xs):
        o, alive, ret, viol, disc, _ = carry  # o [S, D] (or [N, D] for mean)
        a_t, z_t, k_perm = xs  # a_t [N, A] (mean, ts1) or [S, A] in row order (tsinf, all)
        if not noise_up_front:  # z_t is the step's noise key: the draw of the up-front path
            z_t = noise_rows(draw_noise(z_t))
        a_use = a_t if method == "mean" or fixed_perm is not None else jnp.repeat(a_t, particles, 0)
        if policy is not None:  # a_t is noise; every row acts on its own state
            a_use = jax.vmap(policy, (None, 0, 0))(policy_params, o, a_use)
        if method == "mean":
            outs = jax.vmap(lambda p: jax.vmap(lambda oo, aa: model.predict(p, oo, aa))(o, a_use))(
                group_params
            )
            o_next = outs.mean.mean(0)
            rew_head, term_head = outs.reward.mean(0), outs.term_logit.mean(0)
        else:
            o_next, rew_head, term_head = ts_step(o, a_use, z_t, k_perm)
        r, done, v = jax.vmap(step_terms)(o, a_use, o_next, rew_head, term_head)
        r, alive_next = alive_reward(r, done, alive)
        last = (o, a_use, alive, ret, disc)  # what a Q at the last step needs
        carry = (o_next, alive_next, ret + disc * r, viol + v * alive, disc * discount, last)
        return carry, (o_next, a_use)

    rows = n if method == "mean" else s
    o0 = jnp.broadcast_to(obs, (rows, d))
    a0 = jnp.zeros((rows, actions.shape[-1]), actions.dtype)
    if policy is not None:
        a0 = jax.vmap(policy, (None, 0, 0))(policy_params, o0, a0)
    last0 = (o0, a0, jnp.ones(rows), jnp.zeros(rows), jnp.ones(rows))
    init = (o0, jnp.ones(rows), jnp.zeros(rows), jnp.zeros(rows), jnp.ones(rows), last0)
    # Every step's keys drawn before the loop, one split chain as a step would split them, and
    # all the aleatoric noise in one draw: random numbers inside the loop body cost more than
    # the rest of a small model's step (the normal's inverse error function was fused into the
    # noise's gather, once per row instead of once per particle).
    # Where the horizon's noise would be large (NOISE_UP_FRONT_MAX_BYTES) the loop draws each
    # step's from that step's key instead, in the same shape [P, D] and gathered the same way:
    # the same numbers, one step of them held at a time.
    k_noise, k_perm = _step_keys(key, h)
    draw_noise = lambda kk: jax.random.normal(kk, (particles, d), o0.dtype)  # [P, D]
    noise_rows = (
        (lambda z: z) if fixed_perm is None else (lambda z: z[..., fixed_perm % particles, :])
    )
    z_rows = particles if fixed_perm is None else s  # rows of a step's noise as the loop reads it
    z_bytes = h * z_rows * d * jnp.dtype(o0.dtype).itemsize * _NOISE_BATCH.get()
    limit = NOISE_UP_FRONT_MAX_BYTES if noise_max_bytes is None else noise_max_bytes
    noise_up_front = not sample or z_bytes <= limit
    xs_a = jnp.swapaxes(actions, 0, 1)  # [H, N, A]
    if fixed_perm is not None:  # every row's own actions, once for the horizon
        xs_a = xs_a[:, fixed_perm // particles]  # [H, S, A]
    if not sample:
        xs_z = jnp.zeros((h, z_rows, 0), o0.dtype)
    elif noise_up_front:  # [H, S, D] (tsinf, all; every row's own noise) or [H, P, D] (ts1)
        xs_z = noise_rows(jax.vmap(draw_noise)(k_noise))
    else:
        xs_z = k_noise  # [H] keys, drawn in the loop
    xs = (xs_a, xs_z, k_perm)
    (o_h, alive_h, ret, viol, disc_h, last), (traj, acts) = jax.lax.scan(scan_step, init, xs)
    if terminal_value is not None:
        ret = ret + close_return(
            terminal_value, value_params, value_kind, (o_h, alive_h, ret, disc_h), last
        )
    if fixed_perm is not None:  # rows back to slot order
        inv = jnp.zeros_like(fixed_perm).at[fixed_perm].set(jnp.arange(s, dtype=fixed_perm.dtype))
        ret, viol = ret[inv], viol[inv]
        if return_obs:
            o0, traj, acts = o0[inv], traj[:, inv], acts[:, inv]
    p_out = 1 if method == "mean" else particles
    returns = ret.reshape(n, p_out).mean(1)
    violations = viol.reshape(n, p_out).mean(1)
    traj_obs = None
    if return_obs:
        traj_obs = jnp.concatenate([o0[None], traj], 0)  # [H+1, rows, D]
        traj_obs = jnp.moveaxis(traj_obs.reshape(h + 1, n, p_out, -1), 0, 2)  # [N, P, H+1, D]
        acts = jnp.moveaxis(acts.reshape(h, n, p_out, -1), 0, 2)  # [N, P, H, A]
    return Rollout(returns, violations, traj_obs, acts if return_obs else None)


def _step_keys(key: PRNGKey, horizon: int) -> tuple[Array, Array]:
    """The keys of every step of a rollout, ``(noise[H], assignment[H])``: step t splits the
    running key into the next running key and its own, and its own into the two."""

    def body(key, _):
        key, k_step = jax.random.split(key)
        k_noise, k_perm = jax.random.split(k_step)
        return key, (k_noise, k_perm)

    return jax.lax.scan(body, key, None, length=horizon)[1]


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


def model_objective(model: Model, params: PyTree, obs: Array, *, bonus=None,
                    bonus_kind: str = "variance", **kwargs) -> Objective:  # fmt: skip
    """The planner's objective for a learned model: ``objective(key, actions[N, H, A])``.

    Build it inside the jitted call, from ``params`` (and ``value_params``, ``policy_params``)
    passed as arguments. The keyword arguments are those of :func:`propagate` (``reward_fn``
    is required; ``None`` means the learned reward head), ``return_obs`` excepted. ``bonus``,
    a weight (an argument of the jitted call), adds the members' disagreement of ``bonus_kind``
    to the returns (:func:`mbrax.exploration.with_bonus`); None: none.
    """
    if "reward_fn" not in kwargs:
        raise TypeError("model_objective needs reward_fn (None: the model's reward head)")

    def objective(key, actions):
        r = propagate(model, params, key, obs, actions, **kwargs)
        return r.returns, r.violations

    if bonus is not None and kwargs.get("policy") is not None:
        raise ValueError("the disagreement bonus scores open-loop candidates, not a policy's")
    terms = {k: kwargs[k] for k in ("members", "terminated_fn", "discount") if k in kwargs}
    return with_bonus(objective, bonus, model, params, obs, kind=bonus_kind, **terms)


def policy_objective(model, params, obs, policy, policy_params, **kwargs) -> Objective:
    """The objective of closed-loop candidates: ``objective(key, noise[N, H, A'])``, each
    noise sequence turned into actions by ``policy(policy_params, obs, noise_t)`` along its
    own particles' rollout (:func:`propagate`'s other keyword arguments)."""
    return model_objective(model, params, obs, policy=policy, policy_params=policy_params,
                           **kwargs)  # fmt: skip
