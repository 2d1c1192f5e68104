"""Ensembles of MLP dynamics models: deterministic (MSE) or heteroskedastic Gaussian (NLL).

An ensemble is one params pytree whose leaves carry a leading member axis ``E``; the model
functions are written for one member and one example, and callers batch with ``jax.vmap``
(over members, XLA turns each layer into one batched matmul for the whole ensemble).

The network maps the normalised input ``z = (concat(obs, action) - mu_in) / sigma_in`` to the
normalised state difference ``(obs' - obs - mu_out) / sigma_out`` (and, optionally, the reward
and a termination logit). The Gaussian head bounds its log-variance softly between learned
limits, as in Chua et al. 2018 (PETS, appendix A.1):

    logvar = max_lv - softplus(max_lv - raw);  logvar = min_lv + softplus(logvar - min_lv)

Normalisation statistics live in the params, so a saved model predicts on its own.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import Literal, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from mbrax.data.normalizer import Normalizer
from mbrax.models import calibration
from mbrax.models.base import Prediction, member, member_predictions, sample  # noqa: F401
from mbrax.models.calibration import Calibration
from mbrax.models.nn import ACTIVATIONS, MLP, mlp_ensemble
from mbrax.types import Array, PRNGKey


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of a dynamics-model ensemble."""

    kind: Literal["gaussian", "deterministic"] = "gaussian"
    """gaussian: each member learns its variance (NLL); deterministic: MSE, with the holdout
    MSE as a fixed variance"""
    members: int = 5
    """networks in the ensemble, each trained on its own bootstrap of the data"""
    hidden: tuple[int, ...] = (200, 200, 200)
    """widths of the hidden layers"""
    activation: Literal["silu", "relu", "tanh", "elu"] = "silu"
    """activation of the hidden layers"""
    learn_reward: bool = False
    """a reward head, for tasks whose reward is not given"""
    learn_termination: bool = False
    """a termination head (a logit, trained with cross-entropy)"""
    dropout: float = 0.0
    """above 0: an MC-dropout model (Gal and Ghahramani 2016) instead of independent members:
    one network trained with this dropout rate on its hidden units, the members its fixed
    dropout masks (a particle keeps its member's mask over the horizon)"""
    recalibrate: Literal["none", "temperature", "isotonic"] = "none"
    """post-hoc recalibration of the predictive variance, fitted after each fit on the last episode
    (``models.calibration``): a variance scale per dimension, or that and an isotonic map of
    the predictive CDF; used in trajectory sampling and the safety margins"""

    def __post_init__(self):
        if self.kind not in ("gaussian", "deterministic"):
            raise ValueError(f"unknown model kind '{self.kind}'; choose gaussian or deterministic")
        if self.members <= 0:
            raise ValueError(f"ensemble members must be positive, got {self.members}")
        if any(h <= 0 for h in self.hidden):
            raise ValueError(f"hidden sizes must be positive, got {self.hidden}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(
                f"unknown activation '{self.activation}'; choose one of {sorted(ACTIVATIONS)}"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must lie in [0, 1), got {self.dropout}")
        if self.recalibrate not in calibration.MODES:
            raise ValueError(f"unknown recalibration '{self.recalibrate}'; choose one of "
                             f"{', '.join(calibration.MODES)}")  # fmt: skip


class EnsembleParams(eqx.Module):
    """An Equinox module whose every leaf has a leading member axis [E, ...];
    ``G = obs_dim + learn_reward``. Checkpoints name its leaves by key path
    (``.net.layers[0].weight``, ``.max_logvar``, ...)."""

    net: MLP  # layers[i].weight [E, out, in], layers[i].bias [E, out]
    max_logvar: Array  # [E, G] (Gaussian head)
    min_logvar: Array  # [E, G]
    noise_logvar: Array  # [E, G] fixed log-variance of a deterministic model (holdout MSE)
    in_norm: Normalizer  # [E, obs_dim + act_dim]
    out_norm: Normalizer  # [E, G]
    cal: Calibration | None = None  # [E, D, ...] the recalibration (ModelConfig.recalibrate)
    mask: Array | None = None  # [E, sum(hidden)] MC dropout: each member's mask, 0 or 1 / keep

    def replace(self, **fields) -> EnsembleParams:
        """A copy with ``fields`` replaced."""
        return dataclasses.replace(self, **fields)


class ModelOutput(NamedTuple):
    """One member's prediction for one example."""

    mean: Array  # [D] mean of the next observation
    var: Array  # [D] its variance (aleatoric)
    reward: Array  # [] predicted reward (0 without a reward head)
    reward_var: Array  # []
    term_logit: Array  # [] termination logit (-inf without a termination head)
    mu_norm: Array  # [G] normalised predicted difference (for losses)
    logvar_norm: Array  # [G] its normalised log-variance


class DynamicsModel(NamedTuple):
    """Functions of one model family; build with :func:`make_model`. Satisfies the model
    contract (:mod:`mbrax.models.base`).

    init(key) -> EnsembleParams
    forward(member_params, obs[D], action[A]) -> ModelOutput (what the losses need)
    predict(member_params, obs[D], action[A], *, key=None) -> Prediction; with a key,
        ``mean`` is a sample of the next observation instead (aleatoric noise drawn).
    """

    config: ModelConfig
    obs_dim: int
    act_dim: int
    init: object
    forward: object
    predict: object

    @property
    def probabilistic(self) -> bool:
        return self.config.kind == "gaussian"

    @property
    def has_reward(self) -> bool:
        return self.config.learn_reward

    @property
    def has_termination(self) -> bool:
        return self.config.learn_termination


@functools.cache
def make_model(config: ModelConfig, obs_dim: int, act_dim: int) -> DynamicsModel:
    """Build the model functions for ``config``. Cached: the same arguments give the same
    function objects, so jitted callers compile once."""
    g = obs_dim + int(config.learn_reward)
    gaussian = config.kind == "gaussian"
    recal = config.recalibrate != "none"
    n_out = g * (2 if gaussian else 1) + int(config.learn_termination)
    sizes = (obs_dim + act_dim, *config.hidden, n_out)

    def init(key: PRNGKey) -> EnsembleParams:
        e = config.members
        net = mlp_ensemble(key, sizes, e, config.activation)
        mask = None
        if config.dropout > 0:  # one network (member 0's weights), E fixed masks
            net = jax.tree.map(lambda w: jnp.broadcast_to(w[:1], w.shape), net)
            mask = dropout_masks(jax.random.fold_in(key, 1), config, (e,))
        return EnsembleParams(
            net=net,
            max_logvar=jnp.full((e, g), 0.5, jnp.float32),
            min_logvar=jnp.full((e, g), -10.0, jnp.float32),
            noise_logvar=jnp.zeros((e, g), jnp.float32),
            in_norm=Normalizer(
                jnp.zeros((e, obs_dim + act_dim), jnp.float32),
                jnp.ones((e, obs_dim + act_dim), jnp.float32),
            ),
            out_norm=Normalizer(jnp.zeros((e, g), jnp.float32), jnp.ones((e, g), jnp.float32)),
            cal=calibration.member_axis(calibration.identity(obs_dim), e) if recal else None,
            mask=mask,
        )

    def forward(p: EnsembleParams, obs: Array, action: Array) -> ModelOutput:
        in_norm = jax.lax.stop_gradient(p.in_norm)
        out_norm = jax.lax.stop_gradient(p.out_norm)
        raw = p.net((jnp.concatenate([obs, action]) - in_norm.mean) / in_norm.std, p.mask)
        mu = raw[:g]
        if gaussian:
            lv = p.max_logvar - jax.nn.softplus(p.max_logvar - raw[g : 2 * g])
            lv = p.min_logvar + jax.nn.softplus(lv - p.min_logvar)
            # exp(lv) in closed form, without the two softplus (each an exp and a log1p, which
            # cost a small model's rollout more than a hidden layer): exp(min + softplus(u))
            # = e^min + e^u and exp(max - softplus(max - raw)) = e^max sigmoid(raw - max).
            # The losses read lv; sampling reads var, so each computes only its own.
            var_norm = jnp.exp(p.min_logvar) + jnp.exp(p.max_logvar) * jax.nn.sigmoid(
                raw[g : 2 * g] - p.max_logvar
            )
        else:
            lv = jax.lax.stop_gradient(p.noise_logvar)
            var_norm = jnp.exp(lv)
        delta = out_norm.mean + out_norm.std * mu
        var = out_norm.std**2 * var_norm
        if config.learn_reward:
            reward, reward_var = delta[obs_dim], var[obs_dim]
        else:
            reward, reward_var = jnp.zeros(()), jnp.zeros(())
        term_logit = raw[-1] if config.learn_termination else jnp.full((), -jnp.inf)
        return ModelOutput(
            mean=obs + delta[:obs_dim],
            var=var[:obs_dim],
            reward=reward,
            reward_var=reward_var,
            term_logit=term_logit,
            mu_norm=mu,
            logvar_norm=lv,
        )

    def predict(p: EnsembleParams, obs: Array, action: Array, *, key: PRNGKey | None = None):
        out = forward(p, obs, action)
        pred = Prediction(out.mean, out.var, out.reward, out.reward_var, out.term_logit)
        return calibration.apply(p.cal, pred, key) if recal else sample(pred, key)

    return DynamicsModel(config, obs_dim, act_dim, init, forward, predict)


def dropout_masks(key: PRNGKey, config: ModelConfig, shape: tuple[int, ...]) -> Array:
    """Dropout masks ``shape + [sum(hidden)]``: each unit kept with probability ``1 - dropout``
    and then scaled by ``1 / (1 - dropout)``, so a unit's expected output is unchanged."""
    keep = 1.0 - config.dropout
    kept = jax.random.bernoulli(key, keep, (*shape, sum(config.hidden)))
    return kept.astype(jnp.float32) / keep


def ensemble_predict(model: DynamicsModel, params: EnsembleParams, obs: Array, action: Array):
    """Every member's (mean[E, D], var[E, D]) for one example."""
    pred = member_predictions(model, params, obs, action)
    return pred.mean, pred.var


def predictive(model: DynamicsModel, params: EnsembleParams, members, obs, act, *,
               calibrated: bool = True):  # fmt: skip
    """The members' moment-matched prediction for a batch ``obs[T, D]``, ``act[T, A]``:
    ``(mean[T, D], var[T, D], member_means[K, T, D])`` over ``members``, the mean of the means
    and the mean of the variances plus the variance of the means. ``calibrated=False`` leaves
    out the params' recalibration (the raw networks)."""
    sub = jax.tree.map(lambda x: x[jnp.asarray(members)], params)
    means, vars_ = _members_batch(model, calibrated, sub, jnp.asarray(obs), jnp.asarray(act))
    return means.mean(0), vars_.mean(0) + means.var(0), means


@functools.partial(jax.jit, static_argnums=(0, 1))
def _members_batch(model, calibrated, sub, obs, act):
    one = model.predict if calibrated else model.forward
    return jax.vmap(lambda p: jax.vmap(lambda o, a: one(p, o, a)[:2])(obs, act))(sub)


def fit_recalibration(model: DynamicsModel, params: EnsembleParams, members, batch,
                      mode: str | None = None) -> Calibration:  # fmt: skip
    """The recalibration ``mode`` (default ``model.config.recalibrate``) of ``params``'s raw
    predictive, fitted on the held-out transitions ``batch`` (fields ``[T, ...]``), with the
    member axis."""
    mean, var, _ = predictive(model, params, members, batch.obs, batch.action, calibrated=False)
    cal = calibration.fit_calibration(mean, np.sqrt(np.asarray(var)), batch.next_obs,
                                      mode or model.config.recalibrate)  # fmt: skip
    return calibration.member_axis(cal, model.config.members)


def uncalibrated(model: DynamicsModel, params: EnsembleParams):
    """``(model, params)`` of the same networks without a recalibration."""
    if model.config.recalibrate == "none":
        return model, params
    config = dataclasses.replace(model.config, recalibrate="none")
    return make_model(config, model.obs_dim, model.act_dim), params.replace(cal=None)


def with_calibration(model: DynamicsModel, params: EnsembleParams, cal: Calibration, mode: str):
    """``(model, params)`` of the same networks with the recalibration ``cal`` (member axis)."""
    config = dataclasses.replace(model.config, recalibrate=mode)
    return make_model(config, model.obs_dim, model.act_dim), params.replace(cal=cal)
