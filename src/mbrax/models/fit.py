"""Fitting an ensemble on a replay buffer: bootstrap, holdout, early stopping, elites.

Every member trains on its own bootstrap resample of the training windows; a random
holdout share of the data scores the members after each epoch, and each member keeps the
params of its best holdout epoch. Training stops when no member has improved its holdout
error by more than ``min_improvement`` (relative) for ``patience`` epochs.

One epoch is one compiled call (a ``fori_loop`` over minibatches whose count follows the data
size), and the buffer has a fixed capacity, so a fit compiles once for the whole run. Its
shuffle sorts only the first ``window_width`` positions (the training windows and some room): a
buffer of millions of slots holding a few thousand transitions shuffles thousands, at the cost
of one compile for each power of two the data grows through beyond 65536 windows.

The multi-step loss (``horizon > 1``) rolls each member out on its own mean predictions for
``horizon`` steps along real trajectories and scores every step against the real states, with
gradients through the whole rollout: the remedy for compounding error of Venkatraman et al. 2015
("Improving multi-step prediction of learned time series models") and the lecture's horizon
losses. With ``horizon = 1`` it is the usual one-step loss.

Non-finite numbers are never fitted silently. A transition with a NaN or infinite observation,
action or reward (a diverging simulator, a damaged data set) is left out of the normalisers and
of every window, and counted (``FitResult.dropped``). An epoch whose training loss, or whose
holdout score of a member, is not finite ends the fit: the params returned are the best ones of
the epochs before it, all finite (``FitResult.diverged``). Both are reported through ``warn``.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mbrax.data.buffer import ReplayBuffer, sequence_starts, valid_mask
from mbrax.data.normalizer import fit_normalizer
from mbrax.models.ensemble import (
    DynamicsModel,
    EnsembleParams,
    ModelConfig,
    dropout_masks,
    make_model,
)
from mbrax.models.nn import weight_l2
from mbrax.types import Array, PRNGKey


@dataclass(frozen=True)
class FitConfig:
    """How to fit an ensemble."""

    learning_rate: float = 1e-3
    """Adam's step size"""
    batch_size: int = 256
    """training windows per minibatch"""
    max_epochs: int = 100
    """the most passes over the training data"""
    patience: int = 5
    """stop after this many epochs without a member improving its holdout error"""
    min_improvement: float = 0.01
    """relative holdout improvement that resets the patience"""
    holdout: float = 0.2
    """share of the data held out for early stopping and scoring, in [0, 1)"""
    weight_decay: float = 5e-5
    """L2 penalty on the weights, added to the loss"""
    logvar_bound_weight: float = 0.01
    """pulls the learned log-variance bounds of a Gaussian ensemble together"""
    elites: int | None = None
    """members the planner propagates, the best by holdout error (None: all)"""
    horizon: int = 1
    """steps of the multi-step loss along real trajectories (1: the one-step loss)"""
    bootstrap: bool = True
    """every member trains on its own bootstrap resample of the training windows"""

    def __post_init__(self):
        for name in ("learning_rate", "batch_size", "max_epochs", "horizon"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not 0.0 <= self.holdout < 1.0:
            raise ValueError(f"holdout must be in [0, 1), got {self.holdout}")
        if self.patience < 1:
            raise ValueError(f"patience must be at least 1, got {self.patience}")


class FitData(NamedTuple):
    obs: Array  # [C, k + 1, D] real observations along each window
    action: Array  # [C, k, A]
    reward: Array  # [C, k]
    terminated: Array  # [C, k]
    order: Array  # [C] window indices, training windows first
    n_train: Array  # int32
    holdout: Array  # [C] bool
    boot: Array  # [E, C] per-member bootstrap resample (indices into the window axis)
    dropped: Array  # int: valid transitions left out for a non-finite number
    hold_order: Array  # [C + B] window indices, holdout windows first (B the batch size)


class FitResult(NamedTuple):
    holdout_mse: np.ndarray  # [E] best holdout score of each member (see ``score``)
    elites: np.ndarray  # [K] member indices, best first
    epochs: int
    train_loss: float
    diverged: bool  # a non-finite loss stopped training (the best finite params are kept)
    dropped: int = 0  # transitions left out for a non-finite number

    @property
    def elite_mse(self) -> float:
        return float(np.mean(self.holdout_mse[self.elites]))


def _window_loss(model: DynamicsModel, cfg: FitConfig, p: EnsembleParams, obs, act, rew, term):
    """Loss of one member on one window (obs[k+1, D], act[k, A], rew[k], term[k])."""
    gaussian = model.config.kind == "gaussian"
    d = model.obs_dim

    def step(o, xs):
        a, o_next, r, t = xs
        out = model.forward(p, o, a)
        target = o_next - o
        if model.config.learn_reward:
            target = jnp.concatenate([target, r[None]])
        target = (target - p.out_norm.mean) / p.out_norm.std
        err2 = (out.mu_norm - target) ** 2
        if gaussian:
            nll = jnp.mean(err2 * jnp.exp(-out.logvar_norm) + out.logvar_norm)
        else:
            nll = jnp.mean(err2)
        if model.config.learn_termination:
            nll = nll + optax.sigmoid_binary_cross_entropy(out.term_logit, t.astype(jnp.float32))
        mse = jnp.mean(err2[:d])
        return out.mean, (nll, mse)

    _, (nll, mse) = jax.lax.scan(step, obs[0], (act, obs[1:], rew, term))
    return jnp.mean(nll), mse[0]


def _member_loss(model, cfg, p, batch, weight, masks=None):
    if masks is None:
        losses, _ = jax.vmap(lambda *xs: _window_loss(model, cfg, p, *xs))(*batch)
    else:  # MC dropout: a fresh mask per window, kept along it
        loss_fn = lambda m, *xs: _window_loss(model, cfg, p.replace(mask=m), *xs)  # noqa: E731
        losses, _ = jax.vmap(loss_fn)(masks, *batch)
    loss = jnp.sum(losses * weight) / jnp.maximum(weight.sum(), 1.0)
    loss = loss + cfg.weight_decay * weight_l2(p.net)
    if model.config.kind == "gaussian":
        loss = loss + cfg.logvar_bound_weight * (jnp.sum(p.max_logvar) - jnp.sum(p.min_logvar))
    return loss


@functools.cache
def _fitter(config: ModelConfig, obs_dim: int, act_dim: int, cfg: FitConfig):
    """Jitted (prepare, epoch, score) for one model and fit config; cached so a run compiles
    them once."""
    model = make_model(config, obs_dim, act_dim)
    opt = optax.adam(cfg.learning_rate)
    k = cfg.horizon
    bsz = cfg.batch_size
    n_members = config.members

    @jax.jit
    def prepare(params: EnsembleParams, buf: ReplayBuffer, key: PRNGKey):
        c = buf.capacity
        # transitions with a non-finite number are left out, their numbers zeroed (a zero
        # weight does not mask a NaN)
        finite = jnp.ones((c,), bool)
        for x in (buf.data.obs, buf.data.action, buf.data.next_obs, buf.data.reward):
            finite &= jnp.all(jnp.isfinite(x.reshape(c, -1)), axis=1)
        d = jax.tree.map(lambda x: jnp.where(jnp.isfinite(x), x, 0) if
                         jnp.issubdtype(x.dtype, jnp.floating) else x, buf.data)  # fmt: skip
        dropped = jnp.sum(valid_mask(buf) & ~finite)
        valid = valid_mask(buf) & finite
        idx = (jnp.arange(c)[:, None] + jnp.arange(k)[None, :]) % c  # [C, k]
        starts = sequence_starts(buf, k) & jnp.all(finite[idx], axis=1)
        obs = jnp.concatenate([d.obs[idx], d.next_obs[idx[:, -1:]]], axis=1)
        # normalisers from every valid transition
        in_norm = fit_normalizer(jnp.concatenate([d.obs, d.action], axis=1), valid)
        delta = d.next_obs - d.obs
        if config.learn_reward:
            delta = jnp.concatenate([delta, d.reward[:, None]], axis=1)
        out_norm = fit_normalizer(delta, valid)
        tile = lambda x: jnp.broadcast_to(x, (n_members, *x.shape))
        params = params.replace(
            in_norm=jax.tree.map(tile, in_norm), out_norm=jax.tree.map(tile, out_norm)
        )
        k_hold, k_boot = jax.random.split(key)
        u = jax.random.uniform(k_hold, (c,))
        holdout = starts & (u < cfg.holdout)
        train = starts & ~holdout
        # too little data for a holdout: score on the training windows instead
        holdout = jnp.where(holdout.sum() == 0, train, holdout)
        order = jnp.argsort(jnp.where(train, 0, 1), stable=True)
        n_train = train.sum().astype(jnp.int32)
        if cfg.bootstrap:
            pos = jax.random.randint(k_boot, (n_members, c), 0, jnp.maximum(n_train, 1))
        else:
            pos = jnp.broadcast_to(jnp.arange(c), (n_members, c))
        boot = order[pos]
        hold_order = jnp.argsort(jnp.where(holdout, 0, 1), stable=True)
        hold_order = jnp.concatenate([hold_order, jnp.zeros((bsz,), hold_order.dtype)])
        data = FitData(obs, d.action[idx], d.reward[idx], d.terminated[idx], order, n_train,
                       holdout, boot, dropped, hold_order)  # fmt: skip
        return params, data

    tied = config.dropout > 0  # MC dropout: the members share one network

    def total_loss(params, batch, weight, masks):
        if not tied:
            member = lambda p, *b: _member_loss(model, cfg, p, b, weight)  # noqa: E731
            return jnp.sum(jax.vmap(member)(params, *batch))
        member = lambda p, m, *b: _member_loss(model, cfg, p, b, weight, m)  # noqa: E731
        return jnp.sum(jax.vmap(member)(params, masks, *batch))

    @functools.partial(jax.jit, static_argnames="width")
    def epoch(params, opt_state, data: FitData, key: PRNGKey, width: int | None = None):
        # ``width`` >= n_train (default: the capacity): only that many positions are sorted;
        # the draws are the capacity's whatever the width, and the training positions come
        # first in the same order, so the epoch is the same for every width
        c = data.order.shape[0]
        u = jax.random.uniform(key, (n_members, c))[:, : c if width is None else width]
        u = jnp.where(jnp.arange(u.shape[1])[None, :] < data.n_train, u, 2.0)
        perm = jnp.argsort(u, axis=1)
        # room for the last (masked) slice, even when the capacity is below one batch
        perm = jnp.concatenate([perm, jnp.zeros((n_members, bsz), perm.dtype)], axis=1)
        n_batches = (data.n_train + bsz - 1) // bsz

        def body(b, carry):
            params, opt_state, total = carry
            pos = jax.lax.dynamic_slice_in_dim(perm, b * bsz, bsz, axis=1)  # [E, B]
            weight = (b * bsz + jnp.arange(bsz) < data.n_train).astype(jnp.float32)
            idx = jnp.take_along_axis(data.boot, pos, axis=1)
            batch = (data.obs[idx], data.action[idx], data.reward[idx], data.terminated[idx])
            masks = None
            if tied:
                k_mask = jax.random.fold_in(jax.random.fold_in(key, 1), b)
                masks = dropout_masks(k_mask, config, (n_members, bsz))
            loss, grads = jax.value_and_grad(total_loss)(params, batch, weight, masks)
            if tied:  # one network: every member steps by the gradient over all of them
                grads = jax.tree.map(lambda g: jnp.broadcast_to(g.mean(0), g.shape), grads)
            updates, opt_state = opt.update(grads, opt_state, params)
            return optax.apply_updates(params, updates), opt_state, total + loss

        params, opt_state, total = jax.lax.fori_loop(
            0, n_batches, body, (params, opt_state, jnp.zeros(()))
        )
        return params, opt_state, total / jnp.maximum(n_batches, 1) / n_members

    g_dim = obs_dim + int(config.learn_reward)

    @jax.jit
    def score(params, data: FitData):
        """Holdout score of each member, [E], and its squared errors per output, [E, G].

        The score is the one-step mean squared error in normalised units over the state (and
        reward) outputs, plus the termination head's cross-entropy. It loops over the holdout
        windows only: their count varies, the compiled shapes do not.
        """
        hold_order = data.hold_order  # sorted once, in prepare
        n_hold = data.holdout.sum()

        def member_err(p, obs, act, rew, term):
            out = model.forward(p, obs[0], act[0])
            target = obs[1] - obs[0]
            if config.learn_reward:
                target = jnp.concatenate([target, rew[:1]])
            target = (target - p.out_norm.mean) / p.out_norm.std
            err = (out.mu_norm - target) ** 2
            bce = (
                optax.sigmoid_binary_cross_entropy(out.term_logit, term[0].astype(jnp.float32))
                if config.learn_termination
                else jnp.zeros(())
            )
            return err, bce

        def body(b, carry):
            tot_err, tot_bce = carry
            idx = jax.lax.dynamic_slice_in_dim(hold_order, b * bsz, bsz)
            w = (b * bsz + jnp.arange(bsz) < n_hold).astype(jnp.float32)
            batch = (data.obs[idx], data.action[idx], data.reward[idx], data.terminated[idx])
            err, bce = jax.vmap(lambda p: jax.vmap(lambda *x: member_err(p, *x))(*batch))(params)
            return tot_err + jnp.einsum("ebd,b->ed", err, w), tot_bce + bce @ w

        zeros = (jnp.zeros((n_members, g_dim)), jnp.zeros((n_members,)))
        tot_err, tot_bce = jax.lax.fori_loop(0, (n_hold + bsz - 1) // bsz, body, zeros)
        per_dim = tot_err / jnp.maximum(n_hold, 1)
        return per_dim.mean(-1) + tot_bce / jnp.maximum(n_hold, 1), per_dim

    @jax.jit
    def keep_best(best, new, improved):
        return jax.tree.map(
            lambda b, n: jnp.where(improved.reshape((-1,) + (1,) * (b.ndim - 1)), n, b), best, new
        )

    return model, opt, prepare, epoch, score, keep_best


def window_width(n_train: int, capacity: int, floor: int = 1 << 16) -> int:
    """How many window positions an epoch shuffles: the capacity up to ``floor`` (every run of
    at most that many slots compiles one epoch), else the power of two at or above ``n_train``
    (at least ``floor``, at most the capacity)."""
    if capacity <= floor:
        return capacity
    return min(capacity, max(floor, 1 << max(n_train - 1, 0).bit_length()))


def fit(
    model: DynamicsModel,
    params: EnsembleParams,
    buf: ReplayBuffer,
    key: PRNGKey,
    cfg: FitConfig = FitConfig(),
    *,
    progress=None,
    warn: Callable[[str], None] | None = None,
) -> tuple[EnsembleParams, FitResult]:
    """Fit ``params`` (warm start) on the valid data of ``buf``.

    Returns the best-on-holdout params of each member (with the normalisers fitted on the data,
    and for a deterministic model the per-dimension holdout MSE as its fixed variance) and a
    :class:`FitResult`. ``progress(epoch, train_loss, holdout_mse)`` is called after each epoch.
    ``warn(line)`` (default: one line on stderr) reports left-out transitions and a rollback.
    """
    if warn is None:
        warn = lambda line: print(line, file=sys.stderr)  # noqa: E731
    if int(buf.size) == 0:
        raise ValueError("cannot fit a model on an empty buffer")
    _, opt, prepare, epoch, score, keep_best = _fitter(
        model.config, model.obs_dim, model.act_dim, cfg
    )
    k_prep, key = jax.random.split(key)
    params, data = prepare(params, buf, k_prep)
    dropped = int(data.dropped)
    if dropped == int(buf.size):
        raise ValueError(f"cannot fit a model: all {dropped} transitions in the buffer hold a "
                         "NaN or an infinite number")  # fmt: skip
    if dropped:
        warn(f"mbrax: warning: {dropped} of {int(buf.size)} transitions hold a NaN or an "
             "infinite number; the model fit leaves them out")  # fmt: skip
    if int(data.n_train) == 0:
        raise ValueError(
            f"no training windows of length {cfg.horizon} in the buffer (episodes too short?)"
        )
    opt_state = opt.init(params)
    width = window_width(int(data.n_train), int(data.order.shape[0]))
    best_mse, best_dim = score(params, data)
    best_mse, best = np.asarray(best_mse), params
    best_dim = np.asarray(best_dim)
    since, epochs, train_loss, diverged = 0, 0, float("nan"), False
    for ep in range(cfg.max_epochs):
        key, k_ep = jax.random.split(key)
        new, new_opt, loss = epoch(params, opt_state, data, k_ep, width)
        loss = float(loss)
        if not np.isfinite(loss):
            diverged = True
            break
        mse, per_dim = score(new, data)
        mse, per_dim = np.asarray(mse), np.asarray(per_dim)
        if not np.all(np.isfinite(mse)):  # the last step of the epoch left a member non-finite
            diverged = True
            break
        params, opt_state, train_loss, epochs = new, new_opt, loss, ep + 1
        improved = mse < best_mse
        if model.config.dropout > 0:  # one network: its epoch is better on average, or not
            improved = np.full_like(improved, mse.mean() < best_mse.mean())
        significant = np.any((best_mse - mse) / np.maximum(best_mse, 1e-12) > cfg.min_improvement)
        if improved.any():
            best = keep_best(best, params, jnp.asarray(improved))
            best_mse = np.where(improved, mse, best_mse)
            best_dim = np.where(improved[:, None], per_dim, best_dim)
        since = 0 if significant else since + 1
        if progress is not None:
            progress(epochs, train_loss, best_mse)
        if since >= cfg.patience:
            break
    if model.config.kind == "deterministic":
        lv = np.log(np.maximum(best_dim, 1e-8))
        best = best.replace(noise_logvar=jnp.asarray(lv, jnp.float32))
    n_elite = model.config.members if cfg.elites is None else min(cfg.elites, model.config.members)
    elites = np.argsort(best_mse)[:n_elite]
    if diverged:
        back = {0: "those it started from (refitted normalisers)",
                1: "those of the finite epoch before it"}.get(
            epochs, f"the best of the {epochs} finite epochs before it")  # fmt: skip
        warn(
            f"mbrax: warning: the model fit turned non-finite in epoch {epochs + 1}; its params "
            f"were rolled back to {back}"
        )
    return best, FitResult(best_mse, elites, epochs, train_loss, diverged, dropped)
